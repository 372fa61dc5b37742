"""Metrics of one run, computed from its Record and its Scenario alone.

Definitions (times in s, distances in m):
- climbing window: from ramp entry (the first tick with s >= ramp_start_m) until the robot is
  0.5 m from the ramp's end (before the crest's transition), the host's command changes, or the
  run ends;
- ``velocity_rmse_mps``: RMS of v - v_cmd over the climbing window;
- ``max_velocity_drop_mps``: largest v_cmd - v over the climbing window;
- ``recovery_time_s``: from ramp entry until v is back within 5 % of v_cmd and stays there to the
  end of the window (``recovered`` false and null when it never does);
- ``standstill_drift_m``: for each window in which the host commands v = 0 after motion (or a
  weight is put on a standing robot): the largest distance from where the robot first came to rest
  (|v| < 0.02 m/s, or v crossing zero) to the end of the window; the largest over the windows;
- ``steady_pitch_deg`` / ``steady_theta_ref_deg``: mean true pitch / theta_ref over the last 1 s of
  the climbing window (of the run, where there is no ramp);
- ``theta_eq_deg``: Eq. 3 for the scenario's slope, nominal parameters;
- ``heading_drift_deg``: |psi(end) - psi(weight put on)| where a lateral weight is put on;
- ``line_offset_m``: how far the robot ends off the straight line it drove when a lateral weight
  was put on: |y(end) - y(weight put on)|, y = integral of v sin(psi - psi(weight put on)) dt;
- ``tracking_rmse_mps`` / ``peak_pitch_deg``: on flat ground with a changing command (no ramp,
  more than one command: ``flat-accel``), RMS of v - v_cmd over the whole run and the largest
  |pitch| (the pitch swing the tracking costs, seed Fig. 4);
- ``peak_torque_nm``: largest |commanded wheel torque|;
- ``fell``: |pitch| beyond the tip-over limit at any time;
- ``peak_slip_mps`` / ``slip_time_s``: the contact world only (``sim_bus.mujoco_world``; None on the
  analytic plant, whose wheels never slip, and over a bus, whose log has no slip): the largest |slip| of
  either wheel (hub ground speed minus rolling speed) over the run, and the time either wheel's |slip|
  exceeds ``SLIP_MPS`` (0.05 m/s).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_py.params import ControllerParams, RobotParams
from sim_bus.mujoco_world import SLIP_MPS
from sim_bus.scenarios import Scenario

from .record import Record

METRIC_KEYS = (
    "velocity_rmse_mps",
    "max_velocity_drop_mps",
    "recovery_time_s",
    "standstill_drift_m",
    "steady_pitch_deg",
    "steady_theta_ref_deg",
    "theta_eq_deg",
    "heading_drift_deg",
    "line_offset_m",
    "tracking_rmse_mps",
    "peak_pitch_deg",
    "peak_torque_nm",
    "fell",
    "peak_slip_mps",
    "slip_time_s",
)

REST_SPEED_MPS = 0.02
STEADY_SPAN_S = 1.0
BAND = 0.05
CREST_MARGIN_M = 0.5  # the climbing window ends this far before the ramp's end


def _f(x):
    return None if x is None else float(round(float(x), 6))


def climbing_window(rec: Record, sc: Scenario) -> tuple[int, int] | None:
    if sc.ramp_start_m is None or sc.speed_mps == 0.0:
        return None
    s = rec["s_m"]
    t = rec["t_s"]
    on = np.nonzero(s >= sc.ramp_start_m)[0]
    if len(on) == 0:
        return None
    i0 = int(on[0])
    i1 = rec.n
    if sc.ramp_end_m is not None:
        off = np.nonzero(s >= sc.ramp_end_m - CREST_MARGIN_M)[0]
        if len(off):
            i1 = min(i1, int(off[0]))
    t_entry = t[i0]
    for c in sc.commands:
        if c.t_s > t_entry:
            i1 = min(i1, int(np.searchsorted(t, c.t_s)))
            break
    return (i0, i1) if i1 - i0 > 1 else None


def compute(rec: Record, sc: Scenario, robot: RobotParams | None = None, tip_over_rad: float | None = None) -> dict:
    robot = robot or RobotParams()
    tip = ControllerParams().tip_over_rad if tip_over_rad is None else tip_over_rad
    t, v, th, x = rec["t_s"], rec["v_mps"], rec["theta_rad"], rec["x_m"]
    out = {k: None for k in METRIC_KEYS}
    out["fell"] = bool(rec.fell or (len(th) and np.max(np.abs(th)) > tip))
    tau = np.maximum(np.abs(rec["tau_r_nm"]), np.abs(rec["tau_l_nm"]))
    out["peak_torque_nm"] = _f(tau.max()) if len(tau) else None
    try:
        out["theta_eq_deg"] = _f(math.degrees(robot.theta_eq_rad(math.radians(sc.slope_deg))))
    except ValueError:
        out["theta_eq_deg"] = None
    out["ramp_entry_s"] = None
    out["recovered"] = None

    win = climbing_window(rec, sc)
    dt = t[1] - t[0] if len(t) > 1 else 0.002
    nsteady = max(1, int(round(STEADY_SPAN_S / dt)))
    if win is not None:
        i0, i1 = win
        vref = rec["v_cmd_mps"][i0:i1]
        err = v[i0:i1] - vref
        out["ramp_entry_s"] = _f(t[i0])
        out["velocity_rmse_mps"] = _f(np.sqrt(np.mean(err * err)))
        out["max_velocity_drop_mps"] = _f(max(0.0, float(np.max(-err))))
        outside = np.nonzero(np.abs(err) > BAND * np.abs(vref))[0]
        if len(outside) == 0:
            out["recovery_time_s"], out["recovered"] = 0.0, True
        elif outside[-1] >= (i1 - i0) - 1:
            out["recovered"] = False
        else:
            out["recovery_time_s"] = _f(t[i0 + outside[-1] + 1] - t[i0])
            out["recovered"] = True
        j0 = max(i0, i1 - nsteady)
        out["steady_pitch_deg"] = _f(math.degrees(float(np.mean(th[j0:i1]))))
        out["steady_theta_ref_deg"] = _f(math.degrees(float(np.mean(rec["theta_ref_rad"][j0:i1]))))
    elif sc.ramp_start_m is None and rec.n > nsteady:
        out["steady_pitch_deg"] = _f(math.degrees(float(np.mean(th[-nsteady:]))))
        out["steady_theta_ref_deg"] = _f(math.degrees(float(np.mean(rec["theta_ref_rad"][-nsteady:]))))

    drifts = []
    for t0, t1 in sc.standstill_windows():
        a = int(np.searchsorted(t, t0))
        b = int(np.searchsorted(t, t1))
        if b - a < 2:
            continue
        seg = v[a:b]
        rest = np.nonzero((np.abs(seg) < REST_SPEED_MPS) | (np.sign(seg) != np.sign(seg[0])))[0]
        r = a + (int(rest[0]) if len(rest) else int(np.argmin(np.abs(seg))))
        drifts.append(float(np.max(np.abs(x[r:b] - x[r]))))
    if drifts:
        out["standstill_drift_m"] = _f(max(drifts))

    lateral = [ev for ev in sc.payload_events if ev.lateral_m != 0.0 and ev.mass_kg > 0]
    if lateral and rec.n:
        a = int(np.searchsorted(t, lateral[0].t_s))
        if a < rec.n:
            psi = rec["psi_rad"]
            out["heading_drift_deg"] = _f(abs(math.degrees(psi[-1] - psi[a])))
            y = np.sum(v[a:] * np.sin(psi[a:] - psi[a])) * dt
            out["line_offset_m"] = _f(abs(y))

    slip_r, slip_l = getattr(rec, "slip_r_mps", None), getattr(rec, "slip_l_mps", None)
    if slip_r is not None and slip_l is not None and len(slip_r):
        slip = np.maximum(np.abs(slip_r), np.abs(slip_l))
        out["peak_slip_mps"] = _f(slip.max())
        out["slip_time_s"] = _f(np.count_nonzero(slip > SLIP_MPS) * dt)

    if sc.ramp_start_m is None and len(sc.commands) > 1 and rec.n:
        err = v - rec["v_cmd_mps"]
        out["tracking_rmse_mps"] = _f(np.sqrt(np.mean(err * err)))
        out["peak_pitch_deg"] = _f(math.degrees(float(np.max(np.abs(th)))))
    return out
