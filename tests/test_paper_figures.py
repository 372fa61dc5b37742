"""The seed's last figures: Fig. 4 (flat-accel, two gain sets), Fig. 13 (the paper's yaw loop),
Fig. 16-17 (climb-stop: the standstill bleed of the velocity integral)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_py.controller import Controller
from firmware_py.params import MODES, ControllerParams, ParamError
from sim_bus.scenarios import build
from tools import inprocess, metrics

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _metrics(name: str, mode: str, params: ControllerParams | None = None, **kw) -> dict:
    sc = build(name)
    return metrics.compute(inprocess.run(sc, mode, params=params, **kw), sc)


# -- the standstill bleed, unit level --


def test_bleed_decays_the_velocity_integral_while_standing_in_pitchref_only():
    tau = 0.5
    p = ControllerParams(standstill_bleed_tau_s=tau)
    n = 250  # 0.5 s at 500 Hz
    for mode in MODES:
        c = Controller(replace(p, mode=mode))
        c.pid_vel.integral = 1.0
        for _ in range(n):
            # upright, at rest, commanded zero: the velocity error is zero, the integral only bleeds
            c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        expect = math.exp(-n * p.dt_s / tau) if mode == "ndob-pitchref" else 1.0
        assert c.pid_vel.integral == pytest.approx(expect, rel=1e-9), mode


def test_no_bleed_while_moving_or_when_off():
    p = ControllerParams()
    c = Controller(p)
    c.pid_vel.integral = 1.0
    c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0)  # a motion command: integrated as before, not bled
    e_v = 0.0 - c.v_ref_mps
    assert c.pid_vel.integral == pytest.approx(1.0 + p.ki_vel_nm_per_m * e_v * p.dt_s, rel=1e-12)
    off = Controller(replace(p, standstill_bleed_tau_s=0.0))
    off.pid_vel.integral = 1.0
    for _ in range(100):
        off.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert off.pid_vel.integral == 1.0


def test_bleed_time_constant_is_range_checked():
    with pytest.raises(ParamError, match="standstill_bleed_tau_s"):
        ControllerParams(standstill_bleed_tau_s=-1.0)


# -- Fig. 16-17: stop in the middle of the climb --


@pytest.mark.slow
def test_climb_stop_drift_below_5cm_and_below_the_conventional_ndob():
    prop = _metrics("climb-stop", "ndob-pitchref")
    ndob = _metrics("climb-stop", "ndob")
    assert not prop["fell"] and not ndob["fell"]
    assert prop["standstill_drift_m"] < 0.05
    assert prop["standstill_drift_m"] < ndob["standstill_drift_m"]
    # without the bleed the integral walks the robot back (0.28 m when this was written)
    before = _metrics("climb-stop", "ndob-pitchref", ControllerParams(standstill_bleed_tau_s=0.0))
    assert before["standstill_drift_m"] > 0.15


@pytest.mark.slow
def test_bleed_leaves_the_climb_and_the_baselines_unchanged():
    off = ControllerParams(standstill_bleed_tau_s=0.0)
    # the climb never commands zero: identical to the digit
    for mode in MODES:
        assert _metrics("ramp-climb", mode) == _metrics("ramp-climb", mode, off), mode
    # pid and ndob never bleed
    for mode in ("pid", "ndob"):
        assert _metrics("climb-stop", mode) == _metrics("climb-stop", mode, off), mode
    # the 10 deg standstill of the proposed controller: no worse than before
    on = _metrics("ramp-standstill", "ndob-pitchref")
    assert on["standstill_drift_m"] <= _metrics("ramp-standstill", "ndob-pitchref", off)["standstill_drift_m"]
    assert on["standstill_drift_m"] < 0.01


# -- Fig. 4: two gain sets on flat ground --


@pytest.mark.slow
def test_flat_accel_velocity_weighted_gains_track_better_and_swing_more():
    pytest.importorskip("control")
    from tools.robotfile import check

    res = {}
    for name in ("fig4-case1-pitch", "fig4-case2-velocity"):
        fw = check(EXAMPLES / f"{name}.toml").fw
        res[name] = _metrics("flat-accel", "pid", fw.controller, robot=fw.robot)
    c1, c2 = res["fig4-case1-pitch"], res["fig4-case2-velocity"]
    assert not c1["fell"] and not c2["fell"]
    # Case 2 (velocity-weighted) tracks better, at the cost of a larger pitch swing (seed Fig. 4)
    assert c2["tracking_rmse_mps"] < 0.9 * c1["tracking_rmse_mps"]
    assert c2["peak_pitch_deg"] > 1.3 * c1["peak_pitch_deg"]


# -- Fig. 13: a lateral weight while driving --


@pytest.mark.slow
def test_payload_lateral_with_the_papers_yaw_loop_file():
    from tools.robotfile import check

    fw = check(EXAMPLES / "table2-paper-yaw.toml").fw
    assert fw.controller.ki_yaw_nm_per_rad == 0.0
    pid = _metrics("payload-lateral", "pid", fw.controller, robot=fw.robot)
    prop = _metrics("payload-lateral", "ndob-pitchref", fw.controller, robot=fw.robot)
    # PID drifts off the line, the proposed controller holds it
    assert pid["heading_drift_deg"] > 10.0 and pid["line_offset_m"] > 1.0
    assert prop["heading_drift_deg"] < 2.0 and prop["line_offset_m"] < 0.2
    # the product's default PI yaw loop holds PID's heading too (why the default differs)
    assert _metrics("payload-lateral", "pid")["heading_drift_deg"] < 1.0


def test_compare_table_of_several_robot_files():
    from tools.compare import format_table

    m = {"tracking_rmse_mps": 0.4, "peak_pitch_deg": 12.0, "peak_torque_nm": 2.0, "fell": False}
    res = {
        "scenario": "flat-accel",
        "slope_deg": 0.0,
        "speed_mps": 1.0,
        "friction": True,
        "seed": 0,
        "sets": [{"label": "case-a", "results": {"pid": m}}, {"label": "case-b", "results": {"pid": m}}],
    }
    lines = format_table(res).splitlines()
    # one row per robot file and controller (the controller's printed name), then the legend
    assert [ln.split()[:2] for ln in lines[3:5]] == [["case-a", "PID"], ["case-b", "PID"]]
    assert lines[5].startswith("legend"), lines[5:]
    assert "track RMSE m/s" in lines[1] and "peak pitch deg" in lines[1]
    assert "heading deg" not in lines[1]  # a column empty in every row is left out
