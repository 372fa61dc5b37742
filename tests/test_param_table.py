"""Live tuning's parameter table has one source (firmware_py/tuning.py with the parameter classes'
ranges): the generated hal/param_table.py and the DBC's value tables are what it gives, and the
classes, the robot file's schema and the DBC agree on every parameter."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest

from firmware_py import param_gen as G
from firmware_py.config import firmware_config
from firmware_py.params import CONTROLLER_RANGES, SAFETY_RANGES, ControllerParams, SafetyParams
from firmware_py.tuning import CHANGE_CLASSES, TUNABLE
from hal import param_table as T
from hal.dbc import load_database
from hal.robotfile import RobotFileError


def test_the_checked_in_table_and_dbc_are_what_the_generator_gives():
    assert G.TARGET.read_text() == G.render(), "run: python -m firmware_py.param_gen"
    assert G.DBC.read_text() == G.render_dbc(G.DBC.read_text()), "run: python -m firmware_py.param_gen"
    assert G.main(["--check"]) == 0


def test_a_stale_table_is_seen(tmp_path, monkeypatch, capsys):
    stale = tmp_path / "param_table.py"
    stale.write_text(G.TARGET.read_text().replace('"kp_vel_nms_per_m"', '"kp_vel_old"', 1))
    monkeypatch.setattr(G, "TARGET", stale)
    assert G.main(["--check"]) == 1
    assert "param_table.py" in capsys.readouterr().err


def test_the_first_ids_are_pinned():
    """Ids are positions: appended, never renumbered (a host's saved id keeps meaning the same)."""
    first = [p.name for p in T.PARAMS[:8]]
    assert first == [
        "kp_vel_nms_per_m",
        "ki_vel_nm_per_m",
        "kd_vel_nms2_per_m",
        "kp_pitch_nm_per_rad",
        "kd_pitch_nms_per_rad",
        "ki_pitch_nm_per_rads",
        "kp_yaw_nms_per_rad",
        "ki_yaw_nm_per_rad",
    ]
    assert T.by_name("torque_limit_nm").id == 16 and T.by_name("RATE_HZ").id == 39
    assert [p.id for p in T.PARAMS] == list(range(len(T.PARAMS)))


def test_the_classes_and_the_table_agree():
    ctl, safe = ControllerParams(), SafetyParams()
    types = {f.name: str(f.type) for c in (ControllerParams, SafetyParams) for f in fields(c)}
    for t, p in zip(TUNABLE, T.PARAMS, strict=True):
        ranges, obj = (CONTROLLER_RANGES, ctl) if t.table == "controller" else (SAFETY_RANGES, safe)
        lo, hi, unit = ranges[p.name]
        assert (p.lo, p.hi, p.unit) == (lo, hi, unit), p.name
        assert p.default == getattr(obj, p.name), p.name
        assert p.integer == (types[p.name] == "int"), p.name
        assert p.change in CHANGE_CLASSES and p.key == t.key_path
        assert p.step_floor > 0.0 or p.change in ("safety", "restart") or p.default == 0.0, p.name
    # every tunable field of SafetyParams is in the table (a new safety limit must be added)
    assert set(SAFETY_RANGES) <= {p.name for p in T.PARAMS}
    assert T.table_crc() == T.TABLE_CRC
    # and a changed range changes the CRC the firmware sends (a host then refuses to tune)
    changed = (T.PARAMS[0]._replace(hi=999.0), *T.PARAMS[1:])
    assert T.table_crc(changed) != T.TABLE_CRC


def test_the_dbc_names_every_parameter():
    db = load_database()
    want = {p.id: p.name.upper() for p in T.PARAMS}
    for msg, sig in (("ParamReq", "ParamReq_Id"), ("ParamAns", "ParamAns_Id")):
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices
        assert {int(k): str(v) for k, v in choices.items()} == want, sig


def _robot_file(tmp_path, key: str, value: float, integer: bool):
    table, name = key.split(".")
    text = f"[{table}]\n{name} = {int(value) if integer else repr(float(value))}\n"
    p = tmp_path / f"{table}-{name}.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("p", T.PARAMS, ids=lambda p: p.name)
def test_the_robot_file_takes_each_key_path_and_refuses_outside_the_range(tmp_path, p):
    cfg = firmware_config(_robot_file(tmp_path, p.key, p.default, p.integer))
    obj = cfg.controller if p.key.startswith("controller.") else cfg.safety
    assert getattr(obj, p.name) == p.default
    for bad in (None if p.lo is None else p.lo - max(1.0, abs(p.lo)), None if p.hi is None else p.hi * 2 + 1):
        if bad is None:
            continue
        with pytest.raises(RobotFileError) as ei:
            firmware_config(_robot_file(tmp_path, p.key, bad, p.integer))
        # the controller's torque limit is also the drives' default one, which hal checks first
        where = ("controller.torque_limit_nm:", "drives.right:") if p.name == "torque_limit_nm" else (f"{p.key}:",)
        assert any(w in str(ei.value) for w in where), str(ei.value)
    assert math.isfinite(p.default)
