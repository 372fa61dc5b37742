"""``plant``: :meth:`Plant.advance` (RK4 substeps at 2 kHz) inside a closed loop, substeps per s,
compiled and as plain Python."""

from __future__ import annotations

from firmware_py.controller import Controller
from firmware_py.params import ControllerParams

from .common import MODE, SCENARIO, _pc


def _plant_loop(control_ticks: int, physics_rate_hz: float, jit: bool) -> dict:
    from sim_bus.scenarios import build
    from sim_bus.world import make_world

    sc = build(SCENARIO)
    params = ControllerParams(mode=MODE)
    ctrl = Controller(params)
    plant, sensors = make_world(sc, physics_rate_hz, jit=jit)
    dt = params.dt_s
    v = sc.commands[0].v_ref_mps
    sub = max(1, int(round(dt * physics_rate_hz)))
    pc = _pc
    spent = 0
    n = 0
    for _ in range(control_ticks):
        m = sensors.sample(plant)
        ctrl.step(m.imu_pitch_rad, m.imu_pitch_rate_rps, m.imu_yaw_rate_rps, m.enc_r_rad, m.enc_l_rad, v, 0.0)
        plant.command_torque(ctrl.torque_r_nm, ctrl.torque_l_nm)
        t0 = pc()
        plant.advance(dt)
        spent += pc() - t0
        n += 1
        if abs(plant.theta_rad) > params.tip_over_rad:
            break
    steps = n * sub
    return {
        "substeps": steps,
        "substep_hz": physics_rate_hz,
        "wall_s": round(spent / 1e9, 4),
        "plant_steps_per_s": round(steps / (spent / 1e9)) if spent else None,
        "advance_us_per_control_period": round(spent / n / 1000.0, 2) if n else None,
        "fell": abs(plant.theta_rad) > params.tip_over_rad,
    }


def bench_plant(control_ticks: int = 11_000, physics_rate_hz: float = 2000.0) -> dict:
    """Plant.advance substeps per second inside the closed loop of ``ramp-climb`` (only the
    advance calls are timed), with the compiled kernel and, in the same run, with the same kernel
    as plain Python (``Plant(jit=False)``)."""
    from sim_bus import kernel

    out = _plant_loop(control_ticks, physics_rate_hz, jit=kernel.JIT)
    out["kernel"] = kernel.JIT_STATUS
    plain = _plant_loop(control_ticks, physics_rate_hz, jit=False)
    out["plain_python"] = plain
    if kernel.JIT and out["plant_steps_per_s"] and plain["plant_steps_per_s"]:
        out["jit_speedup"] = round(out["plant_steps_per_s"] / plain["plant_steps_per_s"], 1)
    else:
        out["jit_speedup"] = None
    return out
