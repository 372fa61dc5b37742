"""The defaults the docs and the help state are the code's: each is read from the code here and
looked for in the text that states it (twip-fw --help, docs/robot-file.md, docs/devices/*.md,
docs/deploy.md), so a changed default that the text does not follow fails."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_py.main import DEFAULTS, build_parser
from firmware_py.params import ControllerParams, SafetyParams
from hal.cubemars import master_id_for
from hal.drives import PROFILES, get_profile
from hal.robotfile import IMU_DEFAULT_RATE_HZ

DOCS = Path(__file__).resolve().parents[1] / "docs"
#: every profile's default node IDs and node ID range, as the profiles give them
DEFAULT_NODES = {p: get_profile(p).default_nodes for p in PROFILES}
NODE_RANGE = {p: get_profile(p).node_range for p in PROFILES}


def _help() -> dict[str, str]:
    """option dest -> its help text, one line"""
    return {a.dest: " ".join((a.help or "").split()) for a in build_parser()._actions}


def _g(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@pytest.mark.parametrize(
    "dest, value",
    [
        ("rate", DEFAULTS["rate"]),
        ("status_every", DEFAULTS["status_every"]),
        ("bus_limit", DEFAULTS["bus_limit"]),
        ("lockstep_timeout", DEFAULTS["lockstep_timeout"]),
        ("device_timeout", DEFAULTS["device_timeout"]),
        ("max_missed", SafetyParams().max_missed_ticks),
        ("observer", ControllerParams().observer),
    ],
)
def test_twip_fw_help_states_the_codes_default(dest, value):
    text = _help()[dest]
    m = re.search(r"default:? ([^\s;,)]+)", text)
    assert m, text
    got = m.group(1)
    assert got == _g(value) or (isinstance(value, float) and float(got) == value), (dest, got, value, text)


def test_twip_fw_help_states_the_drives_default_node_ids_and_imu_rates():
    nodes = _help()["drive_nodes"]
    for profile, (r, l) in DEFAULT_NODES.items():
        if r is not None:
            assert f"{profile} {r},{l}" in nodes, nodes
    rate = _help()["imu_rate"]
    for profile, hz in IMU_DEFAULT_RATE_HZ.items():
        if hz is not None:
            assert f"{profile} {hz:g}" in rate, rate
    assert "(proposed; default)" in _help()["controller"] and DEFAULTS["controller"] == "ndob-pitchref"


def test_the_robot_file_doc_states_the_node_ranges_and_defaults():
    row = next(x for x in (DOCS / "robot-file.md").read_text().splitlines() if x.startswith("| `node_id` |"))
    lo, hi = NODE_RANGE["odrive-0.6"]
    r, l = DEFAULT_NODES["odrive-0.6"]
    assert f"ODrive {lo}..{hi} (defaults {r}, {l})" in row, row
    lo, hi = NODE_RANGE["cubemars-mit"]
    r, l = DEFAULT_NODES["cubemars-mit"]
    assert f"CubeMars {lo}..{hi} (defaults {r}, {l})" in row, row
    assert DEFAULT_NODES["odrive-0.5"] == DEFAULT_NODES["odrive-0.6"]  # the row states one pair for both
    rates = next(x for x in (DOCS / "robot-file.md").read_text().splitlines() if x.startswith("| `rate_hz` |"))
    assert f"witmotion {IMU_DEFAULT_RATE_HZ['witmotion']:g}, bno08x-rvc {IMU_DEFAULT_RATE_HZ['bno08x-rvc']:g}" in rates


def test_the_device_docs_state_the_default_ids():
    r, l = DEFAULT_NODES["odrive-0.6"]
    assert f"`axis.config.can.node_id`: {r} and {l} by default here" in (DOCS / "devices" / "odrive.md").read_text()
    text = (DOCS / "devices" / "cubemars.md").read_text()
    r, l = DEFAULT_NODES["cubemars-mit"]
    assert f"| right | {r} | {master_id_for(r)} |" in text and f"| left | {l} | {master_id_for(l)} |" in text
    assert f"motors {r} and {l}" in text
    assert f"Prefer motor IDs {r} and {l}" in (DOCS / "deploy.md").read_text()


def test_robot_file_doc_states_the_host_limits_defaults():
    from tools.host.logic import LIMIT_KEYS, HostLimits

    text = (DOCS / "robot-file.md").read_text().splitlines()
    for key, default in LIMIT_KEYS.items():
        assert getattr(HostLimits(), key) == default, key
        row = next(x for x in text if x.startswith(f"| `{key}` |"))
        assert float(row.rstrip(" |").rsplit("|", 1)[1].strip()) == default, (key, row)


def test_the_robot_file_doc_states_the_lean_reference_filters_default_and_range():
    text = " ".join((DOCS / "robot-file.md").read_text().split())
    tau = ControllerParams().theta_ref_pitch_row_tau_s
    assert f"`theta_ref_pitch_row_tau_s` (s, default {_g(tau)}, 0 .. 60," in text
    with pytest.raises(ValueError, match="theta_ref_pitch_row_tau_s"):
        ControllerParams(theta_ref_pitch_row_tau_s=61.0)
    ControllerParams(theta_ref_pitch_row_tau_s=60.0)
