"""The MuJoCo world (sim_bus/mujoco_world.py, docs/worlds.md): the cross-check against the analytic plant
on high-friction ground, the static pitch against Eq. 3, determinism, the contact scenarios, and the
error where mujoco is missing. The functions are twip worlds' (tools/worlds.py)."""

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
from tools import inprocess  # noqa: E402
from tools import metrics as M  # noqa: E402
from tools import worlds as W  # noqa: E402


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


def _lag_errors(w, commands, dt_s):
    """Per advance of one MuJoCo step: |MuJoCo's actuator torque on each axle - the plant's exact mean of
    the lagged torque over that step| and |the applied (lagged) torque - the plant's lag state|, in N m."""
    p = w.params
    lim = p.motor_torque_limit_nm
    e = math.exp(-dt_s / p.motor_lag_s)
    mf = (p.motor_lag_s / dt_s) * (1.0 - e)
    a = [0.0, 0.0]
    mean_err = state_err = 0.0
    for cr, cl in commands:
        w.command_torque(cr, cl)
        w.advance(dt_s)
        got = (w.data.qfrc_actuator[w._dof_r], w.data.qfrc_actuator[w._dof_l])
        for i, c in enumerate((cr, cl)):
            c = max(-lim, min(lim, c))
            mean_err = max(mean_err, abs(got[i] - (c + (a[i] - c) * mf)))
            a[i] = c + (a[i] - c) * e
        state_err = max(state_err, abs(w.tau_r_applied_nm - a[0]), abs(w.tau_l_applied_nm - a[1]))
    return mean_err, state_err


def test_the_lag_in_mujoco_is_the_plants_exact_mean_per_step():
    """The two actuators per wheel (sim_bus.mujoco_world.lag_gains) apply, in each MuJoCo step, the exact
    mean of the first-order lagged torque over it, as the plant's substeps do; also at another step length
    (an advance of 0.3 ms: one step of 0.3 ms, the gains recomputed) and through the saturation."""
    from sim_bus.mujoco_world import MujocoWorld

    rng = np.random.default_rng(4)
    commands = [tuple(v) for v in rng.uniform(-15.0, 15.0, (40, 2))]  # beyond the 12 N m limit too
    for dt in (0.0005, 0.0003):
        w = MujocoWorld()
        mean_err, state_err = _lag_errors(w, commands, dt)
        assert mean_err < 1e-9 and state_err < 1e-9, (dt, mean_err, state_err)
    # the same check sees MuJoCo's plain filterexact (force from the activation at the step's start, no
    # actearly): the 0.5 ms delay that gave 0.31 rad of open-loop difference
    w = MujocoWorld()
    w.model.actuator_actearly[:] = 0
    mean_err, _ = _lag_errors(w, commands, 0.0005)
    assert mean_err > 0.1, mean_err


def test_an_advance_is_n_steps_of_dt_over_n():
    """MuJoCo's time follows the advances whatever their length (the real-time bus server's are of any
    length): n = ceil(dt / timestep_s) steps of dt / n, never longer than timestep_s (before, n = round(dt
    / timestep) steps of the timestep: an advance of 0.3 ms ran 0.5 ms of physics)."""
    from sim_bus.mujoco_world import MujocoWorld

    w = MujocoWorld()
    assert w.timestep_s == pytest.approx(0.0005)  # the plant's substep
    t = 0.0
    for dt in (0.002, 0.0003, 0.0007, 0.0025, 0.002, 0.00001):
        w.command_torque(1.0, 1.0)
        w.advance(dt)
        t += dt
        n = math.ceil(dt / w.timestep_s - 1e-9)
        assert w.model.opt.timestep == pytest.approx(dt / n, rel=1e-12) and w.model.opt.timestep <= w.timestep_s
        assert w.data.time == pytest.approx(t, abs=1e-12) and w.t_s == pytest.approx(t, abs=1e-12)
    assert MujocoWorld(replace(PlantParams(), physics_rate_hz=4000.0)).timestep_s == pytest.approx(0.00025)


def test_the_truth_round_trips_a_reset_state():
    """reset() writes MuJoCo's state from the plant's quantities; the truth read back (_update_outputs, the
    frames of the module docstring) gives them again, on a slope, heading across it, moving and turning."""
    from sim_bus.mujoco_world import MujocoWorld
    from sim_bus.terrain import Terrain

    w = MujocoWorld(None, Terrain.from_segments(((0.0, 10.0),)), s_range_m=(-10.0, 10.0))
    state = dict(s_m=0.5, v_mps=0.3, theta_rad=0.1, psi_rad=0.7, theta_rate_rps=0.2, yaw_rate_rps=0.4)
    w.reset(**state)
    assert w.alpha_rad == pytest.approx(math.radians(10.0), abs=1e-12)
    for k, v in state.items():
        assert getattr(w, k) == pytest.approx(v, abs=2e-6), k  # s_m: the tyres start 1 um into the ground
    r, hd = w.params.r_wheel_m, 0.5 * w.params.d_track_m
    assert w.wheel_rate_rel_r_rps == pytest.approx((0.3 + hd * 0.4) / r - 0.2, abs=1e-12)
    assert w.wheel_rate_rel_l_rps == pytest.approx((0.3 - hd * 0.4) / r - 0.2, abs=1e-12)


def test_slip_is_the_contact_points_velocity():
    """_slip against MuJoCo's own velocity of each wheel at its contact (mj_objectVelocity of the wheel
    body, shifted to the contact point), along the heading in the contact's tangent plane: spinning
    wheels on ice, turning."""
    import mujoco

    from sim_bus.mujoco_world import MujocoWorld

    w = MujocoWorld(None, None, (FrictionPatch(-5.0, 5.0, 0.05),), s_range_m=(-6.0, 6.0))
    w.reset(v_mps=0.2, yaw_rate_rps=0.5)
    m, d = w.model, w.data
    checked = 0
    for _ in range(60):
        w.command_torque(4.0, 2.0)
        w.advance(0.002)
        mujoco.mj_forward(m, d)  # contacts and body velocities at this state
        w._update_outputs()
        hx = np.asarray(w._hx)
        want = {}
        for i in range(d.ncon):
            g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
            for gid, side in ((w._gid_r, "r"), (w._gid_l, "l")):
                if gid in (g1, g2):
                    v6 = np.zeros(6)
                    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[gid], v6, 0)  # ang, lin
                    n = d.contact.frame[i, :3] * (-1.0 if g1 == gid else 1.0)  # from the ground to the tyre
                    vc = v6[3:] + np.cross(v6[:3], -w.params.r_wheel_m * n)  # the hub is the wheel's centre
                    want[side] = float((vc - (vc @ n) * n) @ hx)
        if set(want) != {"r", "l"}:  # a spinning tyre on ice leaves the ground now and then (docs/worlds.md)
            assert w.slip_r_mps == want.get("r", 0.0) or w.slip_l_mps == want.get("l", 0.0) == 0.0
            continue
        if abs(want["r"]) > 0.1 and abs(want["l"]) > 0.05:  # both slip
            checked += 1
        assert w.slip_r_mps == pytest.approx(want["r"], abs=1e-9)
        assert w.slip_l_mps == pytest.approx(want["l"], abs=1e-9)
    assert checked >= 5


def test_profile_s_of_is_np_interp():
    from sim_bus.mujoco_world import MujocoWorld
    from sim_bus.terrain import Terrain

    w = MujocoWorld(None, Terrain.from_segments(build("ramp-climb").terrain), s_range_m=(-2.0, 30.0))
    p = w._profile
    xs = np.concatenate([np.random.default_rng(0).uniform(p.x[0] - 1.0, p.x[-1] + 1.0, 2000), p.x[:20], p.x[-2:]])
    assert [p.s_of(float(x)) for x in xs] == np.interp(xs, p.x, p.s).tolist()


def test_friction_held_over_saturated_advances_changes_nothing():
    """Where every tanh of the friction is saturated over an advance (MujocoWorld._saturated), one
    evaluation and one MuJoCo call of n steps replace the per-step evaluation: the same run to the last bit
    (ramp-climb, 2 s: the start from rest and the slope blend are not saturated). With the saturation
    threshold at 2 instead of 20 (tanh 0.96), the held forces differ and the check sees it."""
    import sim_bus.mujoco_world as MW

    sc = replace(build("ramp-climb"), duration_s=2.0)

    def run(hold):
        orig = MW.MujocoWorld.__init__

        def init(self, *a, **k):
            orig(self, *a, **k)
            self.hold_saturated_friction = hold
            worlds.append(self)

        worlds = []
        MW.MujocoWorld.__init__ = init
        try:
            rec = inprocess.run(sc, "pid", world="mujoco")
        finally:
            MW.MujocoWorld.__init__ = orig
        return rec, worlds[0].held_advances

    (a, held_a), (b, held_b) = run(False), run(True)
    assert held_a == 0 and 0.3 * b.n < held_b < b.n
    for k in ("theta_rad", "v_mps", "x_m", "s_m", "psi_rad"):
        assert np.array_equal(a[k], b[k]), k
    old = MW.HOLD_TANH_ARG
    MW.HOLD_TANH_ARG = 2.0
    try:
        c, _ = run(True)
    finally:
        MW.HOLD_TANH_ARG = old
    assert not np.array_equal(a["theta_rad"], c["theta_rad"])


def test_a_mujoco_blow_up_reads_as_a_fall_not_a_teleport():
    """MuJoCo resets its data to the initial pose when its integration blows up (its BADQVEL /
    BADQACC warning): the world's truth then reads NaN, which a run takes for a fall, until reset()."""
    from sim_bus.world import make_world

    w, _sensors = make_world(build("ramp-climb"), world="mujoco")
    w.command_torque(0.0, 0.0)
    w.advance(0.002)
    assert not w.unstable and math.isfinite(w.theta_rad)
    w.data.qvel[0] = 1e12  # a blow-up
    w.advance(0.002)
    assert w.unstable and math.isnan(w.theta_rad) and math.isnan(w.v_mps)
    w.advance(0.002)
    assert math.isnan(w.theta_rad)
    w.reset()
    w.advance(0.002)
    assert not w.unstable and math.isfinite(w.theta_rad)


@pytest.mark.parametrize(("name", "duration_s"), [("kerb", 8.5), ("split-friction", 12.0)])
def test_the_compiled_per_tick_python_gives_the_same_runs_to_the_last_bit(name, duration_s, monkeypatch):
    """The world's per-tick Python (truth, slip, the friction per step and its hold test) compiled
    (sim_bus/mujoco_truth.py) against the same arithmetic as plain Python (jit off): whole runs identical,
    record and slip, over a kerb's impact (two contacts at its edge) and one wheel slipping on ice."""
    from sim_bus import mujoco_truth

    if not mujoco_truth.JIT:
        pytest.skip(f"numba does not compile here: nothing to compare ({mujoco_truth.__name__} runs as Python)")
    sc = replace(build(name), duration_s=duration_s)
    fast = inprocess.run(sc, "ndob", world="mujoco")
    monkeypatch.setattr(mujoco_truth, "JIT", False)  # the worlds built from here on take the Python path
    slow = inprocess.run(sc, "ndob", world="mujoco")
    assert fast.n == slow.n == int(round(duration_s / 0.002))
    for k in fast.cols:
        assert np.array_equal(fast[k], slow[k]), k
    assert np.array_equal(fast.slip_r_mps, slow.slip_r_mps) and np.array_equal(fast.slip_l_mps, slow.slip_l_mps)
    assert max(np.max(np.abs(fast.slip_r_mps)), np.max(np.abs(fast.slip_l_mps))) > 0.05  # it did slip


def test_rtf_repeat_reports_the_best_run_of_each_world():
    """twip worlds --rtf --repeat N: each world's best of N alternating runs, the CPU-time figure beside
    (timing is printed, never asserted: only how the figures are made)."""
    r = W.rtf(repeat=2)
    for world in ("analytic", "mujoco"):
        w = r[world]
        assert len(w["rtf_runs"]) == len(w["rtf_cpu_runs"]) == 2 and w["rtf"] == max(w["rtf_runs"])
        assert w["sim_s"] == pytest.approx(22.0) and w["wall_s"] == pytest.approx(w["sim_s"] / w["rtf"])
    assert r["ratio"] == pytest.approx(r["mujoco"]["rtf"] / r["analytic"]["rtf"])
    print(f"\nrtf: analytic {r['analytic']['rtf']:.1f}x, mujoco {r['mujoco']['rtf']:.1f}x, ratio {r['ratio']:.2f}")
