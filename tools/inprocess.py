"""Run a scenario with the controller and the plant in one process (direct calls, no bus).

The reference run the bus runs are compared with. Per control tick k (t = k dt):
sensors sample the plant at t, the controller steps, its torques act over [t, t + dt].
"""

from __future__ import annotations

import math
from collections import deque

from firmware_py.controller import Controller
from firmware_py.params import ControllerParams, RobotParams
from sim_bus.devices import IMU_ACCEL_DECIMATION
from sim_bus.scenarios import Scenario
from sim_bus.sensors import SensorParams
from sim_bus.world import make_world, payload_of

from .record import Record


def run(
    sc: Scenario,
    mode: str,
    params: ControllerParams | None = None,
    robot: RobotParams | None = None,
    physics_rate_hz: float = 2000.0,
    sensor_params: SensorParams | None = None,
    stop_on_fall: bool = True,
    plant_params=None,
    world: str = "analytic",
    delay_ticks: int = 0,
) -> Record:
    """Run ``sc`` with the controller in ``mode``; returns the Record of every tick. ``robot``: the
    controller's model, ``plant_params``: the true robot (a robot file's, ``tools.robotfile``);
    ``world``: "analytic" (the plant) or "mujoco" (the contact world, ``sim_bus.world.make_world``).
    In the mujoco world the record also carries each wheel's slip (``rec.slip_r_mps``, ``rec.slip_l_mps``,
    in m/s, ``sim_bus.mujoco_world``), which the slip metrics read. With the slip hold on
    (``params.slip_threshold_mps``) it carries ``rec.slip_events`` and ``rec.slip_declared_s`` (the
    controller's slip detector, ``firmware_py/slip.py``); the accelerometer reaches the controller every
    ``IMU_ACCEL_DECIMATION``-th tick, as ImuAccel on the bus. ``delay_ticks``: the torques reach the
    plant that many ticks late (zero torque until the first arrives), a control delay (``tools.campaign``)."""
    from dataclasses import replace

    params = replace(params or ControllerParams(), mode=mode)
    ctrl = Controller(params, robot or RobotParams())
    plant, sensors = make_world(sc, physics_rate_hz, sensor_params, plant_params=plant_params, world=world)
    dt = params.dt_s
    n = int(round(sc.duration_s / dt))
    rec = Record(n)
    events = sorted(sc.payload_events, key=lambda e: e.t_s)
    ev_i = 0
    cmds = sc.commands
    cmd_i = 0
    tip = params.tip_over_rad
    queue = deque([(0.0, 0.0)] * delay_ticks) if delay_ticks > 0 else None
    slip = hasattr(plant, "slip_r_mps")
    if slip:
        import numpy as np

        slip_r, slip_l = np.zeros(n), np.zeros(n)
    for k in range(n):
        t = k * dt
        while ev_i < len(events) and events[ev_i].t_s <= t + 1e-9:
            plant.set_payload(payload_of(events[ev_i]))
            ev_i += 1
        while cmd_i + 1 < len(cmds) and cmds[cmd_i + 1].t_s <= t + 1e-9:
            cmd_i += 1
        cmd = cmds[cmd_i]
        m = sensors.sample(plant)
        if k % IMU_ACCEL_DECIMATION == 0:  # the accelerometer's rate on the bus (ImuAccel)
            ctrl.accel_sample(m.imu_acc_x_mps2)
        ctrl.step(
            m.imu_pitch_rad,
            m.imu_pitch_rate_rps,
            m.imu_yaw_rate_rps,
            m.enc_r_rad,
            m.enc_l_rad,
            cmd.v_ref_mps,
            cmd.yaw_rate_ref_rps,
        )
        rec.append(
            t,
            plant.s_m,
            plant.x_m,
            plant.v_mps,
            plant.theta_rad,
            plant.psi_rad,
            plant.alpha_rad,
            cmd.v_ref_mps,
            ctrl.theta_ref_rad,
            ctrl.d1,
            ctrl.d2,
            ctrl.d3,
            ctrl.torque_r_nm,
            ctrl.torque_l_nm,
            ctrl.comp_r_nm,
            ctrl.comp_l_nm,
        )
        if slip:
            slip_r[k] = plant.slip_r_mps
            slip_l[k] = plant.slip_l_mps
        if abs(plant.theta_rad) > tip:
            rec.fell = True
            if stop_on_fall:
                break
        if queue is not None:
            queue.append((ctrl.torque_r_nm, ctrl.torque_l_nm))
            plant.command_torque(*queue.popleft())
        else:
            plant.command_torque(ctrl.torque_r_nm, ctrl.torque_l_nm)
        plant.advance(dt)
        if not math.isfinite(plant.theta_rad):
            rec.fell = True
            break
    sd = ctrl.slip
    if sd is not None:  # the slip hold (ControllerParams.slip_threshold_mps): episodes and time declared
        rec.slip_events = sd.events
        rec.slip_declared_s = sd.ticks * dt
    if slip:
        rec.slip_r_mps = slip_r[: rec.n]
        rec.slip_l_mps = slip_l[: rec.n]
    return rec
