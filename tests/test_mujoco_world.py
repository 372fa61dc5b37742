"""The MuJoCo world (sim_bus/mujoco_world.py, docs/worlds.md): the cross-check against the analytic plant
on high-friction ground, the static pitch against Eq. 3, determinism, the contact scenarios, and the
error where mujoco is missing. The functions are twip worlds' (tools/cmd_worlds.py)."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="the MuJoCo world needs the mujoco package (the sim extra)")

from sim_bus.plant import Plant, PlantParams  # noqa: E402
from sim_bus.scenarios import CONTACT_SCENARIOS, FrictionPatch, Kerb, Rough, build  # noqa: E402
from tools import cmd_worlds as W  # noqa: E402
from tools import inprocess  # noqa: E402
from tools import metrics as M  # noqa: E402


def test_open_loop_crosscheck_within_tolerances():
    rows = W.open_loop_crosscheck()
    print("\n" + W.format_open_loop(rows))
    assert [r["case"] for r in rows] == ["flat", "10 deg", "across 10 deg"]
    for r in rows:
        for k, d in r["diff"].items():
            assert d <= W.OPEN_LOOP_TOL[k], (r["case"], k, d)
        # the replay moved the robot: the differences are small against what the states swept
        assert r["swept"]["v_mps"] > 0.2 and r["swept"]["theta_rad"] > 0.05, r
        # high friction: the tyres roll (the soft contact's creep only)
        assert r["peak_slip_mps"] < 0.005, r


def test_open_loop_crosscheck_can_fail():
    # a 5 % heavier body in the MuJoCo world only: the same check must see it
    heavier = replace(PlantParams(), m_body_kg=PlantParams().m_body_kg * 1.05)
    rows = W.open_loop_crosscheck(cases=W.OPEN_LOOP_CASES[1:2], mujoco_params=heavier)
    assert not rows[0]["ok"], rows[0]["diff"]


def test_closed_loop_crosscheck_within_10_percent():
    rows = W.closed_loop_crosscheck()
    print("\n" + W.format_closed_loop(rows))
    keys = {(r["scenario"], r["metric"]) for r in rows}
    assert ("ramp-climb", "velocity_rmse_mps") in keys and ("ramp-standstill", "standstill_drift_m") in keys
    bad = [r for r in rows if not r["ok"]]
    assert not bad, bad


def test_static_pitch_on_10_deg_is_eq3():
    s = W.static_pitch_deg(10.0)
    print("\n" + W.format_static(s))
    assert s["eq3_deg"] == pytest.approx(10.59, abs=0.005)
    assert s["mujoco_v_max_mps"] < 0.02  # at rest: the mean pitch is the static one
    assert abs(s["diff_deg"]) <= W.STATIC_PITCH_TOL_DEG


def test_one_seed_twice_gives_identical_metrics():
    d = W.determinism()
    assert d["identical"], (d["first"], d["second"])
    assert d["first"]["peak_slip_mps"] is not None


def test_rough_ground_follows_the_seed():
    from sim_bus.mujoco_world import MujocoWorld

    def mjcf(seed):
        sc = build("rough", seed=seed)
        (r,) = [g for g in sc.ground if isinstance(g, Rough)]
        assert r.seed == seed
        return MujocoWorld(None, None, sc.ground, s_range_m=(-2.0, 30.0)).mjcf()

    assert mjcf(1) == mjcf(1)
    assert mjcf(1) != mjcf(2)


@pytest.mark.parametrize("name", CONTACT_SCENARIOS)
def test_contact_scenario_smoke(name):
    sc = replace(build(name), duration_s=1.0)
    assert sc.needs_contact
    rec = inprocess.run(sc, "ndob-pitchref", world="mujoco")
    # ice-start: every controller falls within 0.5 s (docs/worlds.md); the others run the second through
    assert rec.n > 100 and (rec.fell or rec.n == 500)
    assert name == "ice-start" or not rec.fell
    m = M.compute(rec, sc)
    assert m["peak_slip_mps"] is not None and m["slip_time_s"] is not None
    with pytest.raises(ValueError, match="--world mujoco"):
        inprocess.run(sc, "pid")  # the analytic plant cannot have this ground


def test_ice_makes_the_wheels_slip_and_dry_ground_does_not():
    # the ground's friction reaches the tyres (MuJoCo mixes friction by max: the ground has the priority)
    from sim_bus.scenarios import Command, Scenario

    def peak_slip(mu):
        sc = Scenario(
            name="t",
            figure="",
            description="",
            duration_s=1.0,
            terrain=((0.0, 0.0),),
            commands=(Command(0.0, 0.0),),
            ground=(FrictionPatch(-5.0, 5.0, mu),),
        )
        from sim_bus.world import make_world

        w, _ = make_world(sc, world="mujoco")
        peak = 0.0
        for _ in range(50):  # 0.1 s of 3 N m on each wheel: more than mu = 0.05 can carry
            w.command_torque(3.0, 3.0)
            w.advance(0.002)
            peak = max(peak, abs(w.slip_r_mps), abs(w.slip_l_mps))
        return peak

    assert peak_slip(0.05) > 0.5
    assert peak_slip(1.0) < 0.01


def test_split_patch_and_kerb_geometry():
    from sim_bus.mujoco_world import MujocoWorld

    w = MujocoWorld(None, None, (FrictionPatch(1.0, 2.0, 0.1, side="left"), Kerb(3.0, 0.03)), s_range_m=(-1.0, 5.0))
    xml = w.mjcf()
    assert 'friction="0.1 0 0"' in xml
    assert w._profile.friction(1.5, "left") == 0.1 and w._profile.friction(1.5, "right") == 1.0
    assert w._profile.z(3.5) == pytest.approx(0.03)


def test_the_worlds_share_the_interface():
    from sim_bus.mujoco_world import MujocoWorld

    p = Plant(PlantParams(), None, jit=False)
    w = MujocoWorld()
    for name in (
        "t_s s_m x_m y_m v_mps theta_rad theta_rate_rps psi_rad yaw_rate_rps alpha_rad phi_rel_r_rad phi_rel_l_rad "
        "wheel_rate_rel_r_rps wheel_rate_rel_l_rps tau_r_applied_nm tau_l_applied_nm xdd_mps2 thetadd_rps2 "
        "psidd_rps2 params terrain"
    ).split():
        assert hasattr(p, name) and hasattr(w, name), name
    for meth in ("reset", "command_torque", "advance", "set_terrain", "set_payload", "equilibrium_theta_rad"):
        assert callable(getattr(w, meth)), meth
    assert w.equilibrium_theta_rad() == p.equilibrium_theta_rad()
    with pytest.raises(ValueError):
        w.command_torque(math.nan, 0.0)


def test_payload_changes_the_body():
    from sim_bus.mujoco_world import MujocoWorld
    from sim_bus.plant import Payload

    w = MujocoWorld()
    m0 = float(w.model.body_mass[w._bid])
    w.set_payload(Payload(mass_kg=3.0, forward_m=0.12, height_m=0.25))
    assert float(w.model.body_mass[w._bid]) == pytest.approx(m0 + 3.0)
    w.set_payload(None)
    assert float(w.model.body_mass[w._bid]) == pytest.approx(m0)


def test_a_payload_put_on_mid_run_keeps_the_state():
    """mj_setConst (after the body's mass, COM and inertia change) leaves MuJoCo's data at qpos0:
    without putting the state back, a payload put on mid-run teleported the robot to its start pose
    (pid and ndob-pitchref fell on payload-longitudinal)."""
    from sim_bus.mujoco_world import MujocoWorld
    from sim_bus.plant import Payload

    w = MujocoWorld()
    w.reset(theta_rad=0.1)
    for _ in range(20):
        w.command_torque(0.5, 0.4)
        w.advance(0.002)
    q, v = w.data.qpos.copy(), w.data.qvel.copy()
    theta, x = w.theta_rad, w.x_m
    w.set_payload(Payload(mass_kg=3.0, forward_m=0.12, height_m=0.25))
    assert np.array_equal(w.data.qpos, q) and np.array_equal(w.data.qvel, v)
    assert w.theta_rad == pytest.approx(theta, abs=1e-12) and w.x_m == x


@pytest.mark.parametrize("controller", ["pid", "ndob-pitchref"])
def test_payload_longitudinal_agrees_between_the_worlds(controller):
    """The payload scenario closed loop (a 3 kg box put on at 2 s, standing still): neither world falls,
    the standstill drift and the steady pitch agree (10 %, 0.2 deg: the cross-check's tolerances for
    the metrics, wider on the pitch since the box lands mid-run)."""
    sc = build("payload-longitudinal")
    got = {}
    for world in ("analytic", "mujoco"):
        rec = inprocess.run(sc, controller, world=world)
        got[world] = M.compute(rec, sc)
    a, m = got["analytic"], got["mujoco"]
    assert not a["fell"] and not m["fell"]
    assert m["standstill_drift_m"] == pytest.approx(a["standstill_drift_m"], rel=0.1, abs=0.005)
    assert m["steady_pitch_deg"] == pytest.approx(a["steady_pitch_deg"], abs=0.2)


def test_slip_metrics_only_where_the_record_has_slip():
    sc = build("ramp-climb")
    rec = inprocess.run(replace(sc, duration_s=0.2), "pid")
    m = M.compute(rec, sc)
    assert m["peak_slip_mps"] is None and m["slip_time_s"] is None
    rec.slip_r_mps = np.zeros(rec.n)
    rec.slip_l_mps = np.zeros(rec.n)
    rec.slip_l_mps[10:30] = -0.2  # 20 ticks beyond SLIP_MPS
    m = M.compute(rec, sc)
    assert m["peak_slip_mps"] == pytest.approx(0.2)
    assert m["slip_time_s"] == pytest.approx(20 * 0.002)


def test_twip_compare_world_mujoco_inprocess(capsys):
    import json

    from tools.cli import main

    assert main(["compare", "kerb", "--world", "mujoco", "--bus", "inprocess", "--controllers", "pid", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["world"] == "mujoco"
    assert res["results"]["pid"]["peak_slip_mps"] is not None
    # contact ground on the analytic plant: a usage error (exit 2) naming the flag
    assert main(["compare", "kerb", "--bus", "inprocess", "--controllers", "pid"]) == 2
    assert "--world mujoco" in capsys.readouterr().err


_NO_MUJOCO = "import sys; sys.modules['mujoco'] = None\n"


def test_missing_mujoco_is_a_clear_error():
    code = _NO_MUJOCO + (
        "from sim_bus.mujoco_world import mujoco_available, MujocoWorld\n"
        "ok, why = mujoco_available(); assert not ok; print(why)\n"
        "try:\n    MujocoWorld()\nexcept RuntimeError as e:\n    print('RuntimeError', e)\n"
        "from sim_bus.main import main\n"
        "print('twip-sim exit', main(['ramp-climb', '--world', 'mujoco']))\n"
        "from tools.cli import main as twip\n"
        "print('twip exit', twip(['compare', 'ramp-climb', '--world', 'mujoco', '--bus', 'inprocess']))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "pip install 'twip[sim]'" in r.stdout
    assert "RuntimeError the mujoco world needs the MuJoCo engine" in r.stdout
    assert "twip-sim exit 2" in r.stdout and "twip exit 2" in r.stdout
    assert "--world mujoco" in r.stderr


def test_the_firmware_never_loads_mujoco():
    code = (
        "import sys, firmware_py.main, firmware_py.loop, firmware_py.controller, hal.bus; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'sim_bus')))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_twip_sim_refuses_contact_ground_on_the_analytic_world(capsys):
    from sim_bus.main import main

    assert main(["kerb"]) == 2  # before any bus is opened
    assert "--world mujoco" in capsys.readouterr().err
