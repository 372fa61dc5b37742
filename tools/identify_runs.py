"""The identification's manoeuvres and their recording in simulation (docs/identify.md).

- :func:`plan` builds the excitation as a command plan (``hal.plan``): ``stand`` (balancing in
  place: quick small speed reversals) and ``floor`` (driving with accelerations: speed steps forward
  and back), inside the robot file's ``[host]`` limits.
- :data:`SPIN_SCRIPT` is the wheels-up excitation: open-loop torque steps per wheel, with coasting
  stretches (friction alone decelerates the wheel), what ``twip bringup --identify`` sends.
- :func:`record_ground` and :func:`record_wheels` run them in one process (the plant, its sensors and
  the controller, as ``tools.inprocess``) and return :class:`tools.identify.Samples` of what the
  sensors read, the same signals a bus log carries.
"""

from __future__ import annotations

import math

import numpy as np

from hal.plan import Plan, PlanStep

from .identify import Samples

__all__ = ["PLANS", "plan", "SPIN_SCRIPT", "spin_torque", "record_ground", "record_wheels"]

PLANS = ("stand", "floor")

#: wheels up, per wheel: (duration s, torque N m) steps; the right wheel first, then the left
SPIN_SCRIPT: tuple[tuple[float, float], ...] = (
    (0.5, 0.0),
    (1.0, 0.25),
    (1.5, 0.0),
    (1.0, -0.4),
    (1.0, 0.1),
    (1.5, 0.0),
    (0.6, 0.6),
    (2.0, 0.0),
    (1.2, -0.15),
    (1.5, 0.0),
)


def spin_duration_s() -> float:
    return sum(d for d, _ in SPIN_SCRIPT)


def spin_torque(t_s: float) -> tuple[float, float]:
    """The wheels-up torques (right, left) at ``t_s`` from the start: the script on the right wheel,
    then on the left."""
    one = spin_duration_s()
    side = 0 if t_s < one else 1
    tt = t_s - side * one
    if tt >= one or tt < 0:
        return 0.0, 0.0
    acc = 0.0
    for d, tq in SPIN_SCRIPT:
        if tt < acc + d:
            return (tq, 0.0) if side == 0 else (0.0, tq)
        acc += d
    return 0.0, 0.0


def plan(kind: str, max_speed_mps: float = 2.0, max_yaw_rate_rps: float = 2.0) -> Plan:
    """The excitation plan ``kind`` ("stand" or "floor"), its speeds within ``max_speed_mps``."""
    if kind not in PLANS:
        raise ValueError(f"plan: must be one of {', '.join(PLANS)}, got {kind!r}")
    steps = [PlanStep(0.0, 0.0)]
    t = 3.0
    if kind == "stand":
        # in place: +-0.15 m/s reversals of 0.8 s and 1.5 s, the robot rocks back and forth
        a = min(0.15, 0.5 * max_speed_mps)
        for hold, sign in ((0.8, 1), (0.8, -1), (1.5, 1), (1.5, -1), (0.8, 1), (0.8, -1), (1.2, 1), (1.2, -1)):
            steps.append(PlanStep(t, sign * a))
            t += hold
        for _ in range(2):
            for hold, sign in ((0.6, 1), (0.6, -1)):
                steps.append(PlanStep(t, sign * a))
                t += hold
        steps.append(PlanStep(t, 0.0))
        t += 3.0
        return Plan(tuple(steps), t, "identify-stand", "balancing in place: small quick speed reversals")
    v1 = min(0.4, 0.5 * max_speed_mps)
    v2 = min(0.8, 0.8 * max_speed_mps)
    for hold, v in (
        (3.0, v1),
        (2.0, 0.0),
        (3.0, -v1),
        (2.0, 0.0),
        (3.0, v2),
        (1.5, v1),
        (2.0, 0.0),
        (3.0, -v2),
        (1.5, -v1),
        (2.0, 0.0),
        (2.0, v1),
        (2.0, -v1),
    ):
        steps.append(PlanStep(t, v))
        t += hold
    steps.append(PlanStep(t, 0.0))
    t += 3.0
    return Plan(tuple(steps), t, "identify-floor", "driving with accelerations: speed steps forward and back")


def _samples(n: int, dt: float) -> dict:
    return {k: np.zeros(n) for k in ("t", "pitch", "rate", "yaw", "er", "el", "tr", "tl")}


def record_ground(
    plant_params,
    robot_params,
    the_plan: Plan,
    seed: int = 0,
    mode: str = "pid",
    sensor_params=None,
    controller_params=None,
) -> Samples:
    """Run ``the_plan`` on flat ground in one process (the controller in ``mode`` with the model
    ``robot_params``, the true robot ``plant_params``) and return what the sensors read."""
    from dataclasses import replace

    from firmware_py.controller import Controller
    from firmware_py.params import ControllerParams
    from sim_bus.devices import IMU_ACCEL_DECIMATION
    from sim_bus.scenarios import build, with_plan
    from sim_bus.world import make_world

    sc = with_plan(build("flat-accel", seed=seed), the_plan)
    params = replace(controller_params or ControllerParams(), mode=mode)
    ctrl = Controller(params, robot_params)
    plant, sensors = make_world(sc, 2000.0, sensor_params, plant_params=plant_params)
    dt = params.dt_s
    n = int(round(sc.duration_s / dt))
    d = _samples(n, dt)
    acc_k, acc_x = [], []
    cmds = sc.commands
    ci = 0
    k = 0
    for k in range(n):
        t = k * dt
        while ci + 1 < len(cmds) and cmds[ci + 1].t_s <= t + 1e-9:
            ci += 1
        m = sensors.sample(plant)
        if k % IMU_ACCEL_DECIMATION == 0:
            ctrl.accel_sample(m.imu_acc_x_mps2)
            acc_k.append(k)
            acc_x.append(m.imu_acc_x_mps2)
        ctrl.step(
            m.imu_pitch_rad,
            m.imu_pitch_rate_rps,
            m.imu_yaw_rate_rps,
            m.enc_r_rad,
            m.enc_l_rad,
            cmds[ci].v_ref_mps,
            cmds[ci].yaw_rate_ref_rps,
        )
        d["t"][k] = t
        d["pitch"][k] = m.imu_pitch_rad
        d["rate"][k] = m.imu_pitch_rate_rps
        d["yaw"][k] = m.imu_yaw_rate_rps
        d["er"][k] = m.enc_r_rad
        d["el"][k] = m.enc_l_rad
        d["tr"][k] = ctrl.torque_r_nm
        d["tl"][k] = ctrl.torque_l_nm
        if abs(plant.theta_rad) > params.tip_over_rad or not math.isfinite(plant.theta_rad):
            raise RuntimeError(f"record_ground: the robot fell at {t:.2f} s of plan {the_plan.name!r}")
        plant.command_torque(ctrl.torque_r_nm, ctrl.torque_l_nm)
        plant.advance(dt)
    return Samples(
        dt,
        d["t"],
        d["pitch"],
        d["rate"],
        d["er"],
        d["el"],
        d["tr"],
        d["tl"],
        np.asarray(acc_k, dtype=int),
        np.asarray(acc_x),
        False,
        d["yaw"],
        f"in-process {the_plan.name}",
    )


def record_wheels(plant_params, seed: int = 0, sensor_params=None, rate_hz: float = 500.0) -> Samples:
    """The wheels-up spins (:data:`SPIN_SCRIPT`) on the stand, in one process."""

    from sim_bus.devices import IMU_ACCEL_DECIMATION
    from sim_bus.scenarios import build
    from sim_bus.stand import StandScript
    from sim_bus.world import make_world

    # the operator neither tilts the stand nor turns a wheel meanwhile
    script = StandScript(tilt_at_s=1e6, turn_at_s=1e6)
    sc = build("flat-accel", seed=seed)
    plant, sensors = make_world(
        sc, 2000.0, sensor_params, plant_params=plant_params, wheels_up=True, stand_script=script
    )
    dt = 1.0 / rate_hz
    total = 2.0 * spin_duration_s() + 1.0
    n = int(round(total / dt))
    d = _samples(n, dt)
    acc_k, acc_x = [], []
    for k in range(n):
        t = k * dt
        m = sensors.sample(plant)
        if k % IMU_ACCEL_DECIMATION == 0:
            acc_k.append(k)
            acc_x.append(m.imu_acc_x_mps2)
        tr, tl = spin_torque(t)
        d["t"][k] = t
        d["pitch"][k] = m.imu_pitch_rad
        d["rate"][k] = m.imu_pitch_rate_rps
        d["yaw"][k] = m.imu_yaw_rate_rps
        d["er"][k] = m.enc_r_rad
        d["el"][k] = m.enc_l_rad
        d["tr"][k] = tr
        d["tl"][k] = tl
        plant.command_torque(tr, tl)
        plant.advance(dt)
    return Samples(
        dt,
        d["t"],
        d["pitch"],
        d["rate"],
        d["er"],
        d["el"],
        d["tr"],
        d["tl"],
        np.asarray(acc_k, dtype=int),
        np.asarray(acc_x),
        True,
        d["yaw"],
        "in-process wheels-up",
    )


#: the quantities the seeded-robots table compares (Identification estimate name -> truth from PlantParams)
def truth_of(pp) -> dict:
    """The true values of the estimates :func:`tools.identify.identify` reports, from a PlantParams."""
    mbl = pp.m_body_kg * pp.l_com_m
    return {
        "wheel radius r": pp.r_wheel_m,
        "mB l": mbl,
        "COM height l": pp.l_com_m,
        "pitch inertia about the axle I2 + mB l^2": pp.i2_kgm2 + mbl * pp.l_com_m,
        "pitch inertia about the COM I2": pp.i2_kgm2,
        "torque scale k_R": pp.torque_scale_r,
        "torque scale k_L": pp.torque_scale_l,
        "wheel spin inertia J": pp.j_wheel_kgm2,
        "axle viscous b_R": pp.axle_viscous_nms_per_rad,
        "axle viscous b_L": pp.axle_viscous_nms_per_rad,
        "axle Coulomb Tc_R": pp.axle_coulomb_nm,
        "axle Coulomb Tc_L": pp.axle_coulomb_nm,
        "rolling resistance Crr": pp.rolling_resistance,
    }


#: the goal per estimate: within this fraction of the truth (docs/identify.md)
GOAL = {"pitch inertia about the axle I2 + mB l^2": 0.05, "pitch inertia about the COM I2": 0.05}


def seeded_robot(seed: int, spread: float = 0.2):
    """A true robot whose every varied parameter differs from the defaults (the file) by up to
    +-``spread``: body mass, COM height, pitch inertia, wheel radius (the campaign's), the axle
    friction, the rolling resistance and each drive's torque scale."""
    from dataclasses import replace

    from sim_bus.plant import PlantParams

    rng = np.random.default_rng(seed)
    f = lambda: float(1.0 + rng.uniform(-spread, spread))  # noqa: E731
    pp = PlantParams()
    return replace(
        pp,
        m_body_kg=pp.m_body_kg * f(),
        l_com_m=pp.l_com_m * f(),
        i2_kgm2=pp.i2_kgm2 * f(),
        r_wheel_m=pp.r_wheel_m * f(),
        axle_viscous_nms_per_rad=pp.axle_viscous_nms_per_rad * f(),
        axle_coulomb_nm=pp.axle_coulomb_nm * f(),
        rolling_resistance=pp.rolling_resistance * f(),
        torque_scale_r=f(),
        torque_scale_l=f(),
    )


def identify_simulated(truth, robot_params=None, seed: int = 0, mode: str = "pid", sensor_params=None):
    """Record the three manoeuvres on ``truth`` (in one process) and identify with the file
    ``robot_params`` (default: the defaults) and the scale's true total mass. Returns the
    :class:`tools.identify.Identification` and the runs."""
    from firmware_py.params import RobotParams
    from hal.robotfile import ROBOT_KEYS

    from .identify import identify

    rp = robot_params or RobotParams()
    wheels = record_wheels(truth, seed=seed * 3 + 1, sensor_params=sensor_params)
    ground = [
        record_ground(truth, rp, plan("stand"), seed=seed * 3 + 2, mode=mode, sensor_params=sensor_params),
        record_ground(truth, rp, plan("floor"), seed=seed * 3 + 3, mode=mode, sensor_params=sensor_params),
    ]
    robot = {k: getattr(rp, k) for k in ROBOT_KEYS}
    res = identify(ground, [wheels], robot, mass_kg=truth.m_body_kg + 2.0 * truth.m_wheel_kg)
    return res, ground, [wheels]


def seeded_table(n: int = 10, seed: int = 2026) -> tuple[list[str], dict]:
    """The seeded-robots table: per robot and estimate, truth, file, fitted, interval, error; and the
    summary (per estimate: robots within the goal, truth inside the interval)."""
    lines = [
        f"{'robot':>5} {'parameter':44} {'truth':>10} {'file':>10} {'fitted':>10} {'95 % interval':>23} {'err %':>7} in"
    ]
    summary: dict = {}
    for i in range(n):
        truth = seeded_robot(seed + i)
        res, _, _ = identify_simulated(truth, seed=seed + i)
        tv = truth_of(truth)
        for e in res.estimates:
            t = tv.get(e.name)
            if t is None:
                continue
            err = e.value / t - 1.0
            inside = e.low <= t <= e.high
            s = summary.setdefault(
                e.name,
                {"within_goal": 0, "inside": 0, "n": 0, "worst_pct": 0.0, "goal_pct": 100 * GOAL.get(e.name, 0.03)},
            )
            s["n"] += 1
            s["within_goal"] += abs(err) <= GOAL.get(e.name, 0.03)
            s["inside"] += inside
            s["worst_pct"] = max(s["worst_pct"], 100 * abs(err))
            fv = "" if e.file_value is None else f"{e.file_value:10.5g}"
            lines.append(
                f"{i:>5} {e.name:44} {t:10.5g} {fv:>10} {e.value:10.5g} [{e.low:10.5g}, {e.high:10.5g}] "
                f"{100 * err:7.2f} {'y' if inside else 'N'}"
            )
    return lines, summary


def record_logs(config, out_dir, seed: int = 0, mode: str = "pid") -> list:
    """Record the three manoeuvres on the true robot of the robot file ``config`` (its [sim] over its
    [robot]) in one process, the controller with the file's model, and write them as bus logs in
    ``out_dir`` (wheels-up.log, stand.log, floor.log). Returns the paths."""
    from pathlib import Path

    from hal.plan import check_limits

    from .identify_log import write_log
    from .robotfile import check

    c = check(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vmax = float(c.rf.host.get("max_speed_mps", 2.0))
    wmax = float(c.rf.host.get("max_yaw_rate_rps", 2.0))
    paths = [write_log(record_wheels(c.plant, seed=seed * 3 + 1, rate_hz=c.rf.rate_hz), out / "wheels-up.log")]
    for i, kind in enumerate(PLANS):
        pl = plan(kind, vmax, wmax)
        check_limits(pl, vmax, wmax)
        s = record_ground(c.plant, c.fw.robot, pl, seed=seed * 3 + 2 + i, mode=mode, controller_params=c.fw.controller)
        paths.append(write_log(s, out / f"{kind}.log"))
    return paths


def bus_and_inprocess(config, out_dir, seed: int = 7, mode: str = "pid"):
    """The ground manoeuvres of the robot file ``config`` recorded twice with the same sensor seed: over
    the bus (``tools.busrun.run_over_bus``, udp_multicast, lockstep: what ``twip run --plan`` does) and in
    one process; both fitted with the same in-process wheels-up log. Returns (bus Identification,
    in-process Identification, the bus logs)."""
    from pathlib import Path

    from hal.robotfile import ROBOT_KEYS

    from .busrun import run_over_bus
    from .identify import identify
    from .identify_log import read_log, write_log
    from .robotfile import check

    c = check(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vmax = float(c.rf.host.get("max_speed_mps", 2.0))
    wmax = float(c.rf.host.get("max_yaw_rate_rps", 2.0))
    wheels = read_log(write_log(record_wheels(c.plant, seed=seed, rate_hz=c.rf.rate_hz), out / "wheels-up.log"))
    bus_logs, local = [], []
    for kind in PLANS:
        pl = plan(kind, vmax, wmax)
        _, info = run_over_bus(
            "flat-accel",
            mode,
            bus="udp",
            out_dir=out / f"bus-{kind}",
            config=config,
            plan=pl,
            sim_args=["--seed", str(seed)],
        )
        bus_logs.append(Path(info["log"]["candump"]))
        s = record_ground(c.plant, c.fw.robot, pl, seed=seed, mode=mode, controller_params=c.fw.controller)
        local.append(read_log(write_log(s, out / f"inprocess-{kind}.log")))
    robot = {k: getattr(c.fw.robot, k) for k in ROBOT_KEYS}
    kw = dict(imu_height_m=c.fw.controller.slip_imu_height_m)
    over_bus = identify([read_log(p) for p in bus_logs], [wheels], robot, **kw)
    in_process = identify(local, [wheels], robot, **kw)
    return over_bus, in_process, bus_logs


def _main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m tools.identify_runs", description="identification in simulation")
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("table", help="the seeded-robots table (truth, file, fitted, interval)")
    t.add_argument("--robots", type=int, default=10, help="how many seeded robots (default 10)")
    t.add_argument("--seed", type=int, default=2026, help="the first robot's seed (default 2026)")
    lg = sub.add_parser("logs", help="record the manoeuvres of a robot file's [sim] robot as bus logs")
    lg.add_argument("--config", required=True, help="robot file ([sim]: the true robot)")
    lg.add_argument("--out", required=True, help="directory for the logs")
    lg.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    b = sub.add_parser("bus", help="the ground manoeuvres over the bus (twip run, udp lockstep) against in process")
    b.add_argument("--config", required=True, help="robot file ([sim]: the true robot)")
    b.add_argument("--out", required=True, help="directory for the runs and logs")
    b.add_argument("--seed", type=int, default=7, help="sensor noise seed of both (default 7)")
    a = p.parse_args(argv)
    if a.what == "bus":
        over_bus, in_process, _ = bus_and_inprocess(a.config, a.out, a.seed)
        print(f"{'parameter':44} {'over the bus':>12} {'in process':>12} {'95 % half-width':>16}  within")
        worst = 0.0
        for e in in_process.estimates:
            if e.half95 == 0:
                continue
            eb = over_bus.get(e.name)
            d = abs(eb.value - e.value) / e.half95
            worst = max(worst, d)
            print(f"{e.name:44} {eb.value:12.5g} {e.value:12.5g} {e.half95:16.3g}  {'y' if d <= 1 else 'N'} ({d:.2f})")
        print(f"largest difference: {worst:.2f} of the in-process interval's half-width")
        return 0
    if a.what == "table":
        lines, summary = seeded_table(a.robots, a.seed)
        print("\n".join(lines))
        print()
        for k, v in summary.items():
            print(
                f"{k:44} within {v['goal_pct']:.0f} %: {v['within_goal']}/{v['n']}   truth inside the interval: "
                f"{v['inside']}/{v['n']}   worst error {v['worst_pct']:.2f} %"
            )
        return 0
    for path in record_logs(a.config, a.out, a.seed):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
