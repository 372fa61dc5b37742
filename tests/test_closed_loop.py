"""Closed loop, one process: the seed's claims on the plant, with the shared flat-ground PID.

Runs whole scenarios (a few seconds each). Thresholds are the issue's; the margins our runs show
are in the README's results table.
"""

import math

import pytest

from firmware_py.params import MODES, ControllerParams, RobotParams
from sim_bus.scenarios import BUILDERS, build
from tools import inprocess, metrics

pytestmark = pytest.mark.slow


def run_all(sc):
    return {m: metrics.compute(inprocess.run(sc, m), sc) for m in MODES}


@pytest.fixture(scope="module")
def climb():
    return run_all(build("ramp-climb"))


@pytest.fixture(scope="module")
def climb_point_contact():
    return run_all(build("ramp-climb", friction=False))


def test_eq3_pitch_and_theta_ref_point_contact(climb_point_contact):
    # friction and rolling resistance off: the seed's point contact
    m = climb_point_contact["ndob-pitchref"]
    theta_eq = math.degrees(RobotParams().theta_eq_rad(math.radians(10)))
    assert m["theta_eq_deg"] == pytest.approx(10.59, abs=0.005)
    assert abs(m["steady_pitch_deg"] - theta_eq) < 0.5
    assert abs(m["steady_theta_ref_deg"] - theta_eq) < 0.5


def test_friction_moves_the_equilibrium_forward(climb, climb_point_contact):
    # rolling resistance is an unmatched wheel disturbance like extra slope: pitch and theta_ref
    # both lean further forward (by about asin(r Crr N / (mB g l)) ~ 0.9 deg)
    on, off = climb["ndob-pitchref"], climb_point_contact["ndob-pitchref"]
    assert 0.3 < on["steady_theta_ref_deg"] - off["steady_theta_ref_deg"] < 2.0
    assert 0.3 < on["steady_pitch_deg"] - off["steady_pitch_deg"] < 2.0


@pytest.mark.parametrize("which", ["climb", "climb_point_contact"])
def test_seed_ordering_on_the_10deg_climb(which, request):
    r = request.getfixturevalue(which)
    pid, ndob, prop = r["pid"], r["ndob"], r["ndob-pitchref"]
    assert not any(m["fell"] for m in r.values())
    # the proposed controller: smallest RMSE and drop
    assert prop["velocity_rmse_mps"] < pid["velocity_rmse_mps"]
    assert prop["velocity_rmse_mps"] < ndob["velocity_rmse_mps"]
    assert prop["max_velocity_drop_mps"] < pid["max_velocity_drop_mps"]
    assert prop["max_velocity_drop_mps"] < ndob["max_velocity_drop_mps"]
    # PID alone recovers slowly: several times slower than the proposed one
    assert pid["recovered"] and pid["recovery_time_s"] > 3 * prop["recovery_time_s"]
    assert pid["recovery_time_s"] > 4.0
    # conventional NDOB is not better than PID (Eq. 7's residual on the unmatched ramp)
    assert ndob["velocity_rmse_mps"] >= pid["velocity_rmse_mps"]


def test_standstill_on_ramp():
    r = run_all(build("ramp-standstill"))
    prop, pid = r["ndob-pitchref"]["standstill_drift_m"], r["pid"]["standstill_drift_m"]
    assert prop < 0.05
    assert pid >= 10 * prop


def test_longitudinal_payload_drift():
    # Fig. 12: PID drifts until the pitch reaches the new equilibrium; the proposed one leans at once
    r = run_all(build("payload-longitudinal"))
    assert r["ndob-pitchref"]["standstill_drift_m"] < 0.2
    assert r["pid"]["standstill_drift_m"] > 5 * r["ndob-pitchref"]["standstill_drift_m"]
    # the weight ahead of the axle moves the equilibrium back: theta_ref goes negative
    assert r["ndob-pitchref"]["steady_theta_ref_deg"] < -2.0


def test_lateral_payload_heading_drift_without_a_yaw_integral():
    # Fig. 13 with the seed's yaw-rate loop (no integral): the yaw disturbance of the lateral
    # weight is compensated through d3, PID alone drifts off the line
    from dataclasses import replace

    sc = build("payload-lateral")
    p = replace(ControllerParams(), ki_yaw_nm_per_rad=0.0)
    r = {m: metrics.compute(inprocess.run(sc, m, params=p), sc) for m in MODES}
    assert r["pid"]["heading_drift_deg"] > 5 * r["ndob-pitchref"]["heading_drift_deg"]


def test_heading_held_on_a_steep_ramp():
    # the default yaw-rate integral holds the heading of every mode on 15 deg (fig3-slopes)
    from sim_bus.scenarios import variant

    sc = variant(build("fig3-slopes"), 15.0)
    for m in MODES:
        rec = inprocess.run(sc, m)
        assert abs(math.degrees(rec["psi_rad"][-1])) < 5.0, m


@pytest.mark.parametrize("name", [n for n in BUILDERS if n != "fig3-slopes"])
def test_no_controller_falls(name):
    sc = build(name)
    for m in MODES:
        rec = inprocess.run(sc, m)
        assert not rec.fell, (name, m)
        peak = max(abs(rec["tau_r_nm"]).max(), abs(rec["tau_l_nm"]).max())
        assert peak <= ControllerParams().torque_limit_nm + 1e-9


def test_filtered_observer_form_gives_the_same_steady_estimate():
    # docs/model.md: both observer forms give the same steady d1 on a ramp, -Mt g sin(alpha)
    from dataclasses import replace

    sc = build("ramp-climb", friction=False)
    p = RobotParams()
    expect = -(p.m_body_kg + 2 * p.m_wheel_kg) * p.g_mps2 * math.sin(math.radians(10))
    for form in ("aux", "filtered"):
        rec = inprocess.run(sc, "ndob-pitchref", params=replace(ControllerParams(), observer=form))
        d1 = rec["d1_n"][-500:].mean()
        assert d1 == pytest.approx(expect, rel=0.02), form


def test_downhill_slope_gives_negative_theta_ref():
    sc = build("ramp-climb", slope_deg=-10.0, friction=False)
    m = metrics.compute(inprocess.run(sc, "ndob-pitchref"), sc)
    assert m["steady_theta_ref_deg"] == pytest.approx(-10.59, abs=0.5)
    assert not m["fell"]
