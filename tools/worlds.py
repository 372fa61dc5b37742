"""The analytic plant against the MuJoCo world, from runs made there and then in one process
(``tools.inprocess``): the open- and closed-loop cross-check, MuJoCo's static pitch, the contact
scenarios, the real-time factor, determinism, the friction and kerb sweep and the slip hold, with
their tables. ``twip worlds`` (tools/cli/worlds.py) prints them; docs/worlds.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

from firmware_py.params import MODES

# numpy, the plant and MuJoCo are imported in the functions that use them: twip's parser imports this module

#: open-loop cases: (name, slope in deg, heading in rad, v_ref in m/s, yaw_rate_ref in rad/s of the
#: recording controller)
OPEN_LOOP_CASES = (
    ("flat", 0.0, 0.0, 1.0, 0.5),
    ("10 deg", 10.0, 0.0, 1.0, 0.5),
    ("across 10 deg", 10.0, math.pi / 2, 0.5, 0.0),
)
OPEN_LOOP_S = 1.0
#: largest allowed |analytic - mujoco| over the 1 s replay, per state (docs/worlds.md says why)
OPEN_LOOP_TOL = {
    "theta_rad": 0.01,
    "theta_rate_rps": 0.08,
    "v_mps": 0.01,
    "x_m": 0.002,
    "psi_rad": 0.003,
    "yaw_rate_rps": 0.006,
}
#: closed loop: the metrics compared and the relative tolerance (with an absolute floor in the metric's unit)
CLOSED_LOOP_SCENARIOS = ("ramp-climb", "ramp-standstill")
#: metric: (relative tolerance, absolute floor in the metric's unit); the tolerance is the larger of the two
CLOSED_LOOP_METRICS = {
    "velocity_rmse_mps": (0.10, 0.005),
    "max_velocity_drop_mps": (0.10, 0.01),
    "steady_pitch_deg": (0.0, 0.05),  # tighter than 10 % (1.1 deg): the steady climb is quasi-static
    "standstill_drift_m": (0.10, 0.005),
}
CLOSED_LOOP_REL_TOL = 0.10
#: stated exceptions (scenario-independent): ndob-pitchref's ramp-entry velocity drop differs by 16 % (0.157 m/s
#: analytic, 0.183 m/s mujoco on ramp-climb); the transient through the 0.3 m slope blend, where the analytic plant
#: neglects the ground's curvature and MuJoCo's chorded ground and soft contact feed the accelerometer
#: (docs/worlds.md); 20 % stated for it
CLOSED_LOOP_STATED = {("ndob-pitchref", "max_velocity_drop_mps"): 0.20}
STATIC_PITCH_TOL_DEG = 0.01  # MuJoCo's static pitch on 10 deg against Eq. 3 (10.59 deg)


def _terrain(slope_deg: float):
    from sim_bus.terrain import Terrain

    return Terrain.from_segments(((0.0, slope_deg),))


def record_torques(slope_deg: float, psi_rad: float, v_ref: float, yaw_ref: float, mode: str = "ndob"):
    """The torques (per tick, right and left, in N m) of ``mode`` driving the analytic plant for
    ``OPEN_LOOP_S`` from rest at its static pitch on ``slope_deg`` heading ``psi_rad``."""
    import numpy as np

    from firmware_py.controller import Controller
    from firmware_py.params import ControllerParams, RobotParams
    from sim_bus.plant import Plant, PlantParams
    from sim_bus.sensors import SensorParams, Sensors

    params = replace(ControllerParams(), mode=mode)
    ctrl = Controller(params, RobotParams())
    plant = Plant(PlantParams(), _terrain(slope_deg), jit=False)
    plant.reset(0.0, psi_rad=psi_rad)
    sensors = Sensors(SensorParams(), seed=0)
    n = int(round(OPEN_LOOP_S / params.dt_s))
    out = np.zeros((n, 2))
    for k in range(n):
        m = sensors.sample(plant)
        ctrl.step(m.imu_pitch_rad, m.imu_pitch_rate_rps, m.imu_yaw_rate_rps, m.enc_r_rad, m.enc_l_rad, v_ref, yaw_ref)
        out[k] = ctrl.torque_r_nm, ctrl.torque_l_nm
        plant.command_torque(ctrl.torque_r_nm, ctrl.torque_l_nm)
        plant.advance(params.dt_s)
    return out, params.dt_s


def replay(world: str, slope_deg: float, psi_rad: float, torques, dt_s: float, params=None) -> dict:
    """The truth of ``world`` ("analytic" or "mujoco") under ``torques`` from rest at the static pitch;
    ``params``: the PlantParams of that world (default the nominal ones)."""
    import numpy as np

    from sim_bus.plant import Plant, PlantParams

    pp = params or PlantParams()
    if world == "analytic":
        w = Plant(pp, _terrain(slope_deg), jit=False)
    else:
        from sim_bus.mujoco_world import MujocoWorld

        w = MujocoWorld(pp, _terrain(slope_deg), s_range_m=(-10.0, 10.0))
    w.reset(0.0, psi_rad=psi_rad)
    keys = tuple(OPEN_LOOP_TOL) + ("slip_r_mps", "slip_l_mps")
    out = {k: np.zeros(len(torques)) for k in keys}
    for i, (tr, tl) in enumerate(torques):
        w.command_torque(float(tr), float(tl))
        w.advance(dt_s)
        for k in keys:
            out[k][i] = getattr(w, k, 0.0)
    return out


def open_loop_crosscheck(cases=OPEN_LOOP_CASES, mujoco_params=None) -> list[dict]:
    """One row per case: the largest |analytic - mujoco| of each state over the replay, the tolerance,
    the range the state swept in the analytic world, and ``ok``. ``mujoco_params``: another robot in the
    MuJoCo world (the tests' check that the cross-check can fail)."""
    import numpy as np

    rows = []
    for name, slope, psi, v_ref, yaw_ref in cases:
        tq, dt = record_torques(slope, psi, v_ref, yaw_ref)
        a = replay("analytic", slope, psi, tq, dt)
        m = replay("mujoco", slope, psi, tq, dt, mujoco_params)
        diff = {k: float(np.max(np.abs(a[k] - m[k]))) for k in OPEN_LOOP_TOL}
        swept = {k: float(np.ptp(a[k])) for k in OPEN_LOOP_TOL}
        slip = float(max(np.max(np.abs(m["slip_r_mps"])), np.max(np.abs(m["slip_l_mps"]))))
        rows.append(
            {
                "case": name,
                "diff": diff,
                "swept": swept,
                "tol": dict(OPEN_LOOP_TOL),
                "peak_slip_mps": slip,
                "ok": all(diff[k] <= OPEN_LOOP_TOL[k] for k in OPEN_LOOP_TOL),
            }
        )
    return rows


def closed_loop_crosscheck(modes=MODES) -> list[dict]:
    """ramp-climb and ramp-standstill in both worlds: one row per (scenario, controller, metric)."""
    from sim_bus.scenarios import build

    from . import inprocess
    from . import metrics as M

    rows = []
    for name in CLOSED_LOOP_SCENARIOS:
        sc = build(name)
        for mode in modes:
            ma = M.compute(inprocess.run(sc, mode), sc)
            mm = M.compute(inprocess.run(sc, mode, world="mujoco"), sc)
            for key, (rel, floor) in CLOSED_LOOP_METRICS.items():
                va, vm = ma.get(key), mm.get(key)
                if va is None or vm is None:
                    continue
                rel = CLOSED_LOOP_STATED.get((mode, key), rel)
                tol = max(rel * abs(va), floor)
                rows.append(
                    {
                        "scenario": name,
                        "controller": mode,
                        "metric": key,
                        "analytic": va,
                        "mujoco": vm,
                        "rel_diff": abs(vm - va) / abs(va) if va else None,
                        "tol": tol,
                        "ok": abs(vm - va) <= tol and ma["fell"] == mm["fell"],
                    }
                )
    return rows


def static_pitch_deg(slope_deg: float = 10.0, mode: str = "ndob-pitchref", duration_s: float = 20.0) -> dict:
    """MuJoCo's static pitch on ``slope_deg``: ``mode`` holds the robot (v_ref = 0) on a constant slope,
    ideal sensors, axle friction and rolling resistance off (Eq. 3 is the frictionless statics); the mean
    true pitch over the last 2 s, when the robot is at rest (``v_max_mps``: its largest |v| there), is the
    static pitch. Beside it Eq. 3 and the same run in the analytic world."""
    import numpy as np

    from sim_bus.scenarios import Command, Scenario
    from sim_bus.sensors import SensorParams
    from sim_bus.world import make_world

    from . import inprocess

    sc = Scenario(
        name=f"stand-{slope_deg:g}deg",
        figure="",
        description="stand still on a constant slope",
        duration_s=duration_s,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, 0.0),),
        slope_deg=slope_deg,
        friction=False,
    )
    out = {"slope_deg": slope_deg, "controller": mode}
    for world in ("analytic", "mujoco"):
        rec = inprocess.run(sc, mode, world=world, sensor_params=SensorParams(enabled=False))
        n = int(round(2.0 / 0.002))
        out[f"{world}_deg"] = math.degrees(float(np.mean(rec["theta_rad"][-n:])))
        out[f"{world}_v_max_mps"] = float(np.max(np.abs(rec["v_mps"][-n:])))
    plant, _ = make_world(sc)
    out["eq3_deg"] = math.degrees(plant.equilibrium_theta_rad(0.0))
    out["diff_deg"] = out["mujoco_deg"] - out["eq3_deg"]
    out["tol_deg"] = STATIC_PITCH_TOL_DEG
    out["ok"] = abs(out["diff_deg"]) <= STATIC_PITCH_TOL_DEG
    return out


def scenario_table(names=None, modes=MODES, seed: int | None = None, plot_dir=None) -> list[dict]:
    """The contact scenarios in the MuJoCo world, three controllers: one row per (scenario, controller)."""
    from sim_bus.scenarios import CONTACT_SCENARIOS, build

    from . import inprocess
    from . import metrics as M

    rows = []
    for name in names or CONTACT_SCENARIOS:
        sc = build(name, seed=seed)
        recs = {}
        for mode in modes:
            rec = inprocess.run(sc, mode, world="mujoco")
            recs[mode] = rec
            m = M.compute(rec, sc)
            rows.append({"scenario": name, "controller": mode, **m})
        if plot_dir is not None:
            slip_figure(sc, recs, plot_dir)
    return rows


def slip_figure(sc, records: dict, out_dir):
    """docs/img/worlds-SCENARIO.png: v and v_cmd, pitch and theta_ref, the observer's d1 and d2, wheel slip."""
    from pathlib import Path

    import matplotlib.pyplot as plt
    import numpy as np

    from . import plots  # noqa: F401 - selects the Agg backend
    from .plots import COLORS, LABELS

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    deg = 180.0 / math.pi
    for mode, rec in records.items():
        c, lab = COLORS.get(mode), LABELS.get(mode, mode)
        t = rec["t_s"]
        ax[0].plot(t, rec["v_mps"], color=c, label=lab)
        ax[1].plot(t, rec["theta_rad"] * deg, color=c, label=f"{lab}: pitch")
        if np.any(rec["theta_ref_rad"] != 0.0):
            ax[1].plot(t, rec["theta_ref_rad"] * deg, color=c, ls=":", label=f"{lab}: theta_ref")
        ax[2].plot(t, rec["d1_n"], color=c, label=f"{lab}: d1 [N]")
        ax[2].plot(t, rec["d2_nm"], color=c, ls="--", label=f"{lab}: d2 [N m]")
        sr, sl = getattr(rec, "slip_r_mps", None), getattr(rec, "slip_l_mps", None)
        if sr is not None:
            ax[3].plot(t, sr, color=c, label=f"{lab}: right")
            ax[3].plot(t, sl, color=c, ls="--", label=f"{lab}: left")
        if rec.fell and len(t):
            for a in ax:
                a.axvline(t[-1], color=c, lw=0.8, ls="-.")
    t0 = next(iter(records.values()))["t_s"]
    if len(t0):
        ax[0].plot(t0, next(iter(records.values()))["v_cmd_mps"], color="k", ls=":", label="v_cmd")
    ax[0].set_ylabel("v [m/s]")
    ax[1].set_ylabel("pitch, theta_ref [deg]")
    ax[1].set_ylim(-40, 40)
    ax[2].set_ylabel("observer estimates")
    ax[3].set_ylabel("wheel slip [m/s]")
    ax[3].set_xlabel("t [s] (a dash-dot line: that controller fell)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="best")
    fig.suptitle(f"{sc.name} (MuJoCo world): {sc.description}", fontsize=10)
    fig.tight_layout()
    path = out / f"worlds-{sc.name}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def rtf(name: str = "ramp-climb", mode: str = "ndob", repeat: int = 1) -> dict:
    """Simulated s per wall s of ``name`` with ``mode`` in one process, each world (same run, one after
    the other; the controller's, sensors' and record's cost included). ``repeat``: the pair that many
    times, alternating; each world's best (highest) run is reported, with all of them (``rtf_runs``) and
    its CPU time's real-time factor (``rtf_cpu``: on a shared machine the process's own time); ``ratio``:
    mujoco's best against analytic's."""
    from sim_bus.scenarios import build

    from . import inprocess

    sc = build(name)
    out: dict = {"scenario": name, "controller": mode, "repeat": repeat}
    for _ in range(max(1, repeat)):
        for world in ("analytic", "mujoco"):
            t0, c0 = time.perf_counter(), time.process_time()
            rec = inprocess.run(sc, mode, world=world)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            sim = float(rec.n * 0.002)
            w = out.setdefault(world, {"sim_s": sim, "rtf_runs": [], "rtf_cpu_runs": []})
            w["rtf_runs"].append(sim / wall)
            w["rtf_cpu_runs"].append(sim / cpu if cpu > 0 else math.inf)
    for world in ("analytic", "mujoco"):
        w = out[world]
        w["rtf"] = max(w["rtf_runs"])
        w["wall_s"] = w["sim_s"] / w["rtf"]
        w["rtf_cpu"] = max(w["rtf_cpu_runs"])
    out["ratio"] = out["mujoco"]["rtf"] / out["analytic"]["rtf"]
    out["ratio_cpu"] = out["mujoco"]["rtf_cpu"] / out["analytic"]["rtf_cpu"]
    return out


def determinism(name: str = "rough", mode: str = "ndob-pitchref", seed: int = 3) -> dict:
    """Two runs of ``name`` with one seed in the MuJoCo world: their metrics, and whether they are identical."""
    from sim_bus.scenarios import build

    from . import inprocess
    from . import metrics as M

    sc = build(name, seed=seed)
    a = M.compute(inprocess.run(sc, mode, world="mujoco"), sc)
    b = M.compute(inprocess.run(sc, mode, world="mujoco"), sc)
    return {"scenario": name, "controller": mode, "seed": seed, "first": a, "second": b, "identical": a == b}


#: --sweep: the contact scenarios' severity stepped, to find where each controller falls
SWEEPS = (
    ("ice-patch", "mu", (0.3, 0.25, 0.2, 0.18, 0.15)),
    ("split-friction", "mu", (0.5, 0.3, 0.2, 0.1)),
    ("ice-start", "mu", (0.3, 0.25, 0.2)),
    ("kerb", "height_m", (0.03, 0.05, 0.07)),
)


def sweep(modes=MODES) -> list[dict]:
    """Each of ``SWEEPS``: the scenario rebuilt with the swept argument, each controller, in the MuJoCo world."""
    from sim_bus.scenarios import CONTACT_BUILDERS

    from . import inprocess
    from . import metrics as M

    rows = []
    for name, arg, values in SWEEPS:
        for val in values:
            sc = CONTACT_BUILDERS[name](**{arg: val})
            for mode in modes:
                rec = inprocess.run(sc, mode, world="mujoco")
                m = M.compute(rec, sc)
                t_fall = float(rec["t_s"][-1]) if rec.fell and rec.n else None
                rows.append(
                    {
                        "scenario": name,
                        arg: val,
                        "arg": arg,
                        "value": val,
                        "controller": mode,
                        "fell": m["fell"],
                        "t_fall_s": t_fall,
                        "peak_slip_mps": m["peak_slip_mps"],
                        "slip_time_s": m["slip_time_s"],
                        "max_velocity_drop_mps": m["max_velocity_drop_mps"],
                    }
                )
    return rows


#: the slip hold's threshold (ControllerParams.slip_threshold_mps) that did best in the MuJoCo world: of 0.1,
#: 0.2 and 0.3 m/s, 0.1 kept the most robots up (docs/worlds.md "Slip hold"); the largest |s| of a run
#: without slip there is 0.02 m/s
SLIP_HOLD_THRESHOLD_MPS = 0.1
#: the slip hold's cases: the sweep's, rough ground, and two of the paper's scenarios (no slip: unchanged)
SLIP_HOLD_EXTRA = (("rough", None, (None,)), ("ramp-climb", None, (None,)), ("ramp-standstill", None, (None,)))


def slip_hold(modes=MODES, threshold_mps: float = SLIP_HOLD_THRESHOLD_MPS, cases=None) -> list[dict]:
    """Each case with the slip hold off and on (``firmware_py/slip.py``), each controller, MuJoCo world."""
    from firmware_py.params import ControllerParams
    from sim_bus.scenarios import CONTACT_BUILDERS, build

    from . import inprocess
    from . import metrics as M

    rows = []
    for name, arg, values in cases or (SWEEPS + SLIP_HOLD_EXTRA):
        for val in values:
            sc = CONTACT_BUILDERS[name](**{arg: val}) if arg else build(name)
            for mode in modes:
                row = {"scenario": name, "arg": arg, "value": val, "controller": mode}
                for key, th in (("off", 0.0), ("on", threshold_mps)):
                    rec = inprocess.run(sc, mode, params=ControllerParams(slip_threshold_mps=th), world="mujoco")
                    m = M.compute(rec, sc)
                    row[key] = {
                        "fell": m["fell"],
                        "t_fall_s": float(rec["t_s"][-1]) if rec.fell and rec.n else None,
                        "max_velocity_drop_mps": m["max_velocity_drop_mps"],
                        "velocity_rmse_mps": m["velocity_rmse_mps"],
                        "peak_slip_mps": m["peak_slip_mps"],
                        "slip_time_s": m["slip_time_s"],
                        "slip_events": getattr(rec, "slip_events", 0),
                        "slip_declared_s": getattr(rec, "slip_declared_s", 0.0),
                    }
                rows.append(row)
    return rows


def format_slip_hold(rows, threshold_mps: float = SLIP_HOLD_THRESHOLD_MPS) -> str:
    def cell(c):
        fell = f"FELL {c['t_fall_s']:.1f}" if c["fell"] else "ok"
        drop = c["max_velocity_drop_mps"]
        return f"{fell:>9} {'-' if drop is None else f'{drop:.2f}':>5} {c['peak_slip_mps'] or 0.0:6.2f}"

    lines = [
        f"slip hold (slip_threshold_mps {threshold_mps:g}), mujoco world: fell (at t s), v drop m/s, slip peak m/s;"
        " 'on' adds the slip episodes declared and their time in s",
        f"{'scenario':<16}{'value':<14}{'controller':<15}{'off':>22}   {'on':>22} {'episodes':>9} {'declared s':>10}",
    ]
    for r in rows:
        v = "" if r["arg"] is None else f"{r['arg']} {r['value']:g}"
        on = r["on"]
        lines.append(
            f"{r['scenario']:<16}{v:<14}{r['controller']:<15}{cell(r['off']):>22}   {cell(on):>22} "
            f"{on['slip_events']:>9} {on['slip_declared_s']:>10.2f}"
        )
    n_off = sum(r["off"]["fell"] for r in rows)
    n_on = sum(r["on"]["fell"] for r in rows)
    saved = sum(r["off"]["fell"] and not r["on"]["fell"] for r in rows)
    lost = sum(r["on"]["fell"] and not r["off"]["fell"] for r in rows)
    lines.append(f"falls: {n_off} of {len(rows)} off, {n_on} on ({saved} saved, {lost} caused)")
    return "\n".join(lines)


def format_sweep(rows) -> str:
    lines = ["severity sweep, mujoco world: fell (at t s) / slip peak m/s, slipping s"]
    lines.append(f"{'scenario':<16}{'value':<14}" + "".join(f"{m:>30}" for m in MODES))
    keys = []
    for r in rows:
        k = (r["scenario"], r["arg"], r["value"])
        if k not in keys:
            keys.append(k)
    for k in keys:
        cells = []
        for m in MODES:
            r = next((r for r in rows if (r["scenario"], r["arg"], r["value"]) == k and r["controller"] == m), None)
            if r is None:
                cells.append("-")
                continue
            fell = f"FELL {r['t_fall_s']:.2f}" if r["fell"] else "ok"
            cells.append(f"{fell} / {r['peak_slip_mps']:.2f}, {r['slip_time_s']:.2f}")
        lines.append(f"{k[0]:<16}{f'{k[1]} {k[2]:g}':<14}" + "".join(f"{c:>30}" for c in cells))
    return "\n".join(lines)


# -- printing ---------------------------------------------------------------------------------------
def format_open_loop(rows) -> str:
    keys = tuple(OPEN_LOOP_TOL)
    head = f"{'case':<14}" + "".join(f"{k:>22}" for k in keys) + "  ok"
    lines = ["open loop, 1 s, one torque sequence (ndob's on the plant), |analytic - mujoco| max (tolerance)", head]
    for r in rows:
        cells = "".join(f"{r['diff'][k]:>13.5f} ({r['tol'][k]:<6g})" for k in keys)
        lines.append(f"{r['case']:<14}{cells}  {r['ok']}")
    lines.append(
        "  swept (analytic): "
        + "; ".join(f"{r['case']}: " + ", ".join(f"{k} {r['swept'][k]:.3g}" for k in keys) for r in rows)
    )
    return "\n".join(lines)


def format_closed_loop(rows) -> str:
    lines = [
        f"closed loop, analytic vs mujoco (tolerance {CLOSED_LOOP_REL_TOL:.0%} of the analytic value or the floor "
        "where larger; pitch 0.05 deg; ndob-pitchref's v drop 20 %, stated)",
        f"{'scenario':<16}{'controller':<15}{'metric':<24}{'analytic':>10}{'mujoco':>10}{'rel':>8}{'tol':>9}  ok",
    ]
    for r in rows:
        rel = "-" if r["rel_diff"] is None else f"{r['rel_diff']:.1%}"
        lines.append(
            f"{r['scenario']:<16}{r['controller']:<15}{r['metric']:<24}{r['analytic']:>10.4f}{r['mujoco']:>10.4f}"
            f"{rel:>8}{r['tol']:>9.4f}  {r['ok']}"
        )
    return "\n".join(lines)


def format_static(s) -> str:
    return (
        f"static pitch on {s['slope_deg']:g} deg ({s['controller']} holding, ideal sensors, friction off, mean of "
        f"the last 2 s): mujoco {s['mujoco_deg']:.4f} deg (|v| <= {s['mujoco_v_max_mps']:.4f} m/s), Eq. 3 "
        f"{s['eq3_deg']:.4f} deg, difference {s['diff_deg']:+.4f} deg (tolerance {s['tol_deg']:g}) ok {s['ok']}; "
        f"analytic world {s['analytic_deg']:.4f} deg"
    )


def format_scenarios(rows) -> str:
    cols = (
        ("velocity_rmse_mps", "v RMSE m/s", "{:.3f}"),
        ("max_velocity_drop_mps", "v drop m/s", "{:.3f}"),
        ("peak_slip_mps", "slip peak m/s", "{:.3f}"),
        ("slip_time_s", "slipping s", "{:.2f}"),
        ("peak_torque_nm", "peak T Nm", "{:.2f}"),
        ("fell", "fell", "{}"),
    )
    head = f"{'scenario':<16}{'controller':<15}" + "".join(f"{h:>15}" for _, h, _ in cols)
    lines = ["contact scenarios, mujoco world", head]
    for r in rows:
        cells = "".join(f"{('-' if r.get(k) is None else f.format(r[k])):>15}" for k, _, f in cols)
        lines.append(f"{r['scenario']:<16}{r['controller']:<15}{cells}")
    return "\n".join(lines)
