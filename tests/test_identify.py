"""twip identify: the fit against a known simulated truth, the command, the plans and the bad data it refuses
(docs/identify.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from hal.plan import Plan, PlanStep, check_limits, loads
from sim_bus.plant import PlantParams
from tools import identify as ident
from tools import identify_runs as runs

ROOT = Path(__file__).resolve().parents[1]

TRUTH = replace(
    PlantParams(),
    l_com_m=0.17,
    i2_kgm2=0.36,
    r_wheel_m=0.118,
    axle_viscous_nms_per_rad=0.012,
    torque_scale_r=0.93,
    torque_scale_l=1.05,
)
ROBOT_TOML = """[robot]
m_body_kg = 17.6
l_com_m = 0.15

[host]
max_speed_mps = 1.0

[sim]
l_com_m = 0.17
i2_kgm2 = 0.36
r_wheel_m = 0.118
axle_viscous_nms_per_rad = 0.012
torque_scale_r = 0.93
torque_scale_l = 1.05
"""


def _twip(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        timeout=300,
    )


def test_wheels_up_fit_recovers_inertia_over_torque_scale():
    s = runs.record_wheels(TRUTH, seed=4)
    f = ident.fit_wheels([s])
    for side, k in ((0, TRUTH.torque_scale_r), (1, TRUTH.torque_scale_l)):
        truth = TRUTH.j_wheel_kgm2 / k
        half = ident.Z95 * f.cov[side][0, 0] ** 0.5
        assert abs(f.j_over_k[side] / truth - 1) < 0.01
        assert abs(f.j_over_k[side] - truth) <= half
        # the axle friction within 1 % (its regressor tanh(w / eps) formed before the filter: formed
        # after it, the sign change at each reversal was smeared and b came out 1.5-2.5 % high, Tc low)
        for i, est, true in (
            (1, f.b_over_k[side], TRUTH.axle_viscous_nms_per_rad / k),
            (2, f.tc_over_k[side], TRUTH.axle_coulomb_nm / k),
        ):
            assert abs(est / true - 1) < 0.01, (side, i, est, true)
            assert abs(est - true) <= ident.Z95 * f.cov[side][i, i] ** 0.5, (side, i, est, true)


def test_one_robot_within_goal_and_interval():
    res, _, _ = runs.identify_simulated(TRUTH, seed=5)
    tv = runs.truth_of(TRUTH)
    for name in (
        "wheel radius r",
        "mB l",
        "pitch inertia about the axle I2 + mB l^2",
        "torque scale k_R",
        "torque scale k_L",
    ):
        e = res.get(name)
        assert abs(e.value / tv[name] - 1) < runs.GOAL.get(name, 0.03), (name, e.value, tv[name])
        # the interval is a 95 % one: whether it holds the truth is counted over ten robots (full tier)
        assert 0 < e.half95 < 0.05 * abs(e.value), (name, e.half95)
    # the [robot] table to write carries the fitted values
    assert res.robot["r_wheel_m"] == pytest.approx(TRUTH.r_wheel_m, rel=0.01)
    assert res.robot["l_com_m"] == pytest.approx(TRUTH.l_com_m, rel=0.03)


def test_standing_still_is_no_excitation():
    from firmware_py.params import RobotParams
    from hal.robotfile import ROBOT_KEYS

    still = Plan((PlanStep(0.0, 0.0),), 8.0, "still")
    s = runs.record_ground(TRUTH, RobotParams(), still, seed=1)
    robot = {k: getattr(RobotParams(), k) for k in ROBOT_KEYS}
    with pytest.raises(ident.IdentifyError, match="no excitation"):
        ident.identify([s], [], robot)


@pytest.mark.parametrize("kind", runs.PLANS)
def test_plan_is_a_plan_within_the_host_limits(tmp_path, kind):
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[host]\nmax_speed_mps = 0.5\n")
    r = _twip("identify", "--config", cfg, "--plan", kind)
    assert r.returncode == 0, r.stderr
    pl = loads(r.stdout)
    check_limits(pl, 0.5, 2.0)
    assert max(abs(s.speed_mps) for s in pl.steps) > 0.05  # it moves


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    cfg = d / "robot.toml"
    cfg.write_text(ROBOT_TOML)
    paths = runs.record_logs(cfg, d / "logs", seed=3)
    return cfg, paths


def test_command_fits_logs_and_writes_a_valid_file(logs, tmp_path):
    cfg, paths = logs
    out = tmp_path / "fitted.toml"
    r = _twip("identify", "--config", cfg, *paths, "--write", out, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    est = {e["name"]: e for e in doc["estimates"]}
    assert est["wheel radius r"]["value"] == pytest.approx(TRUTH.r_wheel_m, rel=0.015)
    assert est["COM height l"]["value"] == pytest.approx(TRUTH.l_com_m, rel=0.03)
    assert any("torque scale k_R" in f for f in doc["flags"])  # 0.93: named
    chk = _twip("check", "--config", out)
    assert chk.returncode == 0, chk.stderr
    assert "[sim]" in out.read_text()  # the rest of the file is kept


def _bad(tmp_path, cfg, log, *, match):
    out = tmp_path / "never.toml"
    r = _twip("identify", "--config", cfg, log, "--write", out)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], r.stderr
    assert not out.exists()


def test_bad_data_another_robots_ids(logs, tmp_path):
    cfg, paths = logs
    bad = tmp_path / "other.log"
    text = Path(paths[1]).read_text()
    bad.write_text(text.replace(" 030#", " 169#").replace(" 031#", " 189#"))
    _bad(tmp_path, cfg, bad, match="no MotorFb_R, MotorFb_L frames")


def test_bad_data_truncated_log(logs, tmp_path):
    cfg, paths = logs
    text = Path(paths[1]).read_bytes()
    bad = tmp_path / "cut.log"
    bad.write_bytes(text[: len(text) // 3])
    _bad(tmp_path, cfg, bad, match="truncated")


def test_bad_data_incomplete_record(logs, tmp_path):
    cfg, paths = logs
    run = tmp_path / "run"
    run.mkdir()
    (run / "bus.log").write_bytes(Path(paths[2]).read_bytes())
    (run / "info.json").write_text(json.dumps({"record": {"complete": False, "message": "12 of 9000 frames lost"}}))
    _bad(tmp_path, cfg, run / "bus.log", match="record is incomplete")


def test_bad_data_wheels_up_without_spins(logs, tmp_path):
    cfg, paths = logs
    from tools.identify_log import read_log, write_log

    s = read_log(paths[0])
    s.tau_r_nm[:] = 0.0
    s.tau_l_nm[:] = 0.0
    s.enc_r_rad[:] = 0.0
    s.enc_l_rad[:] = 0.0
    bad = write_log(s, tmp_path / "still.log")
    _bad(tmp_path, cfg, bad, match="no excitation")


@pytest.mark.full
def test_ten_seeded_robots():
    """docs/identify.md's table: every determinable parameter within its goal, the truth inside the
    interval in at least 9 of 10."""
    _, summary = runs.seeded_table(10, 2026)
    for name in (
        "wheel radius r",
        "mB l",
        "COM height l",
        "pitch inertia about the axle I2 + mB l^2",
        "pitch inertia about the COM I2",
        "torque scale k_R",
        "torque scale k_L",
        "wheel spin inertia J",
        "axle viscous b_R",
        "axle Coulomb Tc_R",
        "axle viscous b_L",
        "axle Coulomb Tc_L",
        "rolling resistance Crr",
    ):
        s = summary[name]
        assert s["within_goal"] == 10, (name, s)
        assert s["inside"] >= 9, (name, s)


@pytest.mark.full
def test_over_the_bus_same_fit_as_in_process(tmp_path):
    """The ground manoeuvres through twip run's machinery (udp_multicast, lockstep, the plan played by
    twip-sim's host) fit as in process, same seed: every estimate within its in-process interval."""
    cfg = tmp_path / "robot.toml"
    cfg.write_text(ROBOT_TOML)
    over_bus, in_process, _ = runs.bus_and_inprocess(cfg, tmp_path / "runs", seed=7)
    for e in in_process.estimates:
        if e.half95 > 0:
            assert abs(over_bus.get(e.name).value - e.value) <= e.half95, e.name


def test_twip_run_takes_a_plan(tmp_path):
    """twip run --plan: a plan beyond the robot file's [host] limits is refused before anything starts."""
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[host]\nmax_speed_mps = 0.1\n")
    pl = tmp_path / "floor.toml"
    from hal.plan import dumps

    pl.write_text(dumps(runs.plan("floor")))
    r = _twip("run", "flat-accel", "--controller", "pid", "--config", cfg, "--plan", pl)
    assert r.returncode == 2 and "above the [host] limit" in r.stderr, r.stderr


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.full
def test_bringup_identify_records_the_wheels_up_part(tmp_path):
    """twip bringup --identify against twip-sim --wheels-up (udp, lockstep): the log it writes gives each
    wheel's J / k within 1 % of the [sim] truth."""
    from conftest import bus_config

    from tools.identify_log import read_log
    from tools.procs import ProcessGroup

    cfg = bus_config("udp")
    robot = tmp_path / "robot.toml"
    robot.write_text(
        f'[bus]\ninterface = "udp_multicast"\nchannel = "{cfg.channel}"\nport = {cfg.kwargs["port"]}\n\n' + ROBOT_TOML
    )
    log = tmp_path / "wheels-up.log"
    py = sys.executable
    with ProcessGroup(grace_s=2.0) as pg:
        pg.start(
            "sim",
            [py, "-m", "sim_bus.main", "flat-accel", "--wheels-up", "--config", str(robot), "--seed", "3"]
            + ["--idle-timeout", "5", "--max-wall", "240"],
        )
        assert pg.wait_line("sim", '{"ready"', 300.0)
        bu = pg.start(
            "bringup", [py, "-m", "tools.cli", "bringup", "--config", str(robot), "--yes", "--identify", str(log)]
        )
        pg.wait("bringup", 200.0)
        pg.wait("sim", 20.0)
    assert bu.returncode == 0, bu.stdout + bu.stderr
    assert "ok    identify:" in bu.stdout
    s = read_log(log)
    assert s.wheels_up
    f = ident.fit_wheels([s])
    for side, k in ((0, TRUTH.torque_scale_r), (1, TRUTH.torque_scale_l)):
        assert f.j_over_k[side] == pytest.approx(TRUTH.j_wheel_kgm2 / k, rel=0.01)


def test_campaign_model_identified_replaces_the_cases_model():
    """[campaign] model = "identified": the case's controller model is fitted from the case's own
    manoeuvres (its radius within 1 % of the case's true one, where the nominal is up to 20 % off)."""
    from tools import campaign as C

    text = (ROOT / "campaigns" / "frontier-identified.toml").read_text()
    spec = C.parse_spec(text, "frontier-identified.toml")
    assert spec.model == "identified"
    case = C.draw_case(spec, 7)  # wheel radius 11.7 % below the nominal
    truth = C.case_plant(case)
    robot = C.identified_robot(spec, case)
    assert robot.r_wheel_m == pytest.approx(truth.r_wheel_m, rel=0.01)
    assert robot.l_com_m == pytest.approx(truth.l_com_m, rel=0.03)
    assert abs(truth.r_wheel_m / 0.127 - 1) > 0.05  # the nominal model is far off here
    with pytest.raises(C.SpecError, match="model"):
        C.parse_spec(text.replace('model = "identified"', 'model = "guessed"'), "x.toml")
