"""Wheels up: the robot on a stand (``twip-sim SCENARIO --wheels-up``), for ``twip bringup``.

:class:`StandWorld` takes the analytic plant's place in the server (``sim_bus.world.make_world``
with ``wheels_up=True``) with the same interface: ``command_torque``, ``advance``, ``reset``,
``set_payload``, ``set_terrain``, ``params``, ``terrain`` and the truth attributes the sensors,
the truth frames and the drive emulations read (``theta_rad``, ``phi_rel_r_rad``,
``wheel_rate_rel_r_rps``, ``tau_r_applied_nm``, ...). The world is small:

- The body is held by the stand: it does not fall, it does not move forward or turn (x, v, psi,
  yaw rate, slope all zero). Its pitch follows the operator's script (:class:`StandScript`) on the
  simulator's clock: level until ``tilt_at_s``, then tilted forward (+, top toward the front,
  docs/model.md) to ``tilt_rad`` over ``tilt_ramp_s`` with a cosine blend (pitch, rate and
  acceleration continuous), held ``tilt_hold_s``, back to level over ``tilt_ramp_s``.
- Each wheel spins freely about the axle, off the ground: spin inertia ``j_wheel_kgm2`` of the
  plant parameters and nothing else (no rotor or gear inertia: the plant has none), driven by the
  motor torque (saturated at ``motor_torque_limit_nm`` and lagged by ``motor_lag_s`` exactly as
  :class:`sim_bus.plant.Plant` does) against the plant's axle friction
  ``b w + Tc tanh(w / eps)`` of the relative wheel rate w (when ``friction_enabled``; no rolling
  resistance: nothing touches the ground). With the relative angle ``phi_rel = phi_wheel - ths``
  as the state, the body's held pitch enters as an inertial term::

      J (w' + theta'') = T - f(w),      phi_rel' = w

  so the encoders, the drives' velocity and the emulated drives (twip, ODrive, CubeMars) read
  ``phi_rel`` and ``w`` unchanged, and the IMU reads the scripted pitch and rate.
- The operator also turns each wheel forward by hand when asked (``turn_at_s``: the right wheel,
  ``turn_gap_s`` later the left): the wheel's relative angle is moved by ``turn_rad`` over
  ``turn_s`` with a cosine blend, whatever the motor does (a hand is stiff), and released at rest.
  This is the one external reference for a wheel's direction: a drive's torque and its encoder
  carry the same direction setting, so commanded torque always reads as a turn the same way
  (docs/bringup.md).

Integration: RK4 at ``physics_rate_hz`` (substeps of the control period, as the plant), in plain
Python floats (two scalar ODEs; nothing to compile). Never imports ``firmware_py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .plant import Payload, PlantParams
from .terrain import Terrain

__all__ = ["StandScript", "StandWorld"]


@dataclass(frozen=True)
class StandScript:
    """What the operator does to the robot on its stand, on the simulator's clock [s, rad]."""

    tilt_at_s: float = 4.0  # the forward tilt starts
    tilt_rad: float = 0.25  # how far (+: top forward)
    tilt_ramp_s: float = 1.0  # over this long, and back over as long
    tilt_hold_s: float = 2.0  # held this long
    turn_at_s: float | None = None  # the right wheel turned by hand (None: tilt_at_s + 5 s)
    turn_gap_s: float = 2.0  # the left wheel this long after the right
    turn_rad: float = 0.5 * math.pi  # a quarter turn forward
    turn_s: float = 0.5  # over this long

    def __post_init__(self) -> None:
        for name in ("tilt_at_s", "tilt_hold_s", "turn_gap_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"StandScript.{name}: must be a finite number >= 0, got {v!r}")
        for name in ("tilt_ramp_s", "turn_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"StandScript.{name}: must be a finite number > 0, got {v!r}")
        for name in ("tilt_rad", "turn_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 2.0 * math.pi):
                raise ValueError(f"StandScript.{name}: must be within +-2 pi rad, got {v!r}")
        if self.turn_at_s is not None and not (math.isfinite(self.turn_at_s) and self.turn_at_s >= 0.0):
            raise ValueError(f"StandScript.turn_at_s: must be a finite number >= 0 or None, got {self.turn_at_s!r}")

    @property
    def turn_start_s(self) -> tuple[float, float]:
        """When the right and the left wheel are turned by hand."""
        t = (
            self.tilt_at_s + 2.0 * self.tilt_ramp_s + self.tilt_hold_s + 1.0
            if self.turn_at_s is None
            else self.turn_at_s
        )
        return t, t + self.turn_gap_s

    def pitch(self, t: float) -> tuple[float, float, float]:
        """The body's pitch [rad], rate [rad/s] and acceleration [rad/s^2] at ``t`` [s]."""
        u = t - self.tilt_at_s
        T = self.tilt_ramp_s
        if u <= 0.0:
            return 0.0, 0.0, 0.0
        a = self.tilt_rad
        if u < T:
            sign = 1.0
        elif u <= T + self.tilt_hold_s:
            return a, 0.0, 0.0
        elif u < 2.0 * T + self.tilt_hold_s:
            u = 2.0 * T + self.tilt_hold_s - u  # the same blend, backwards in time
            sign = -1.0
        else:
            return 0.0, 0.0, 0.0
        k = math.pi / T
        return (
            0.5 * a * (1.0 - math.cos(k * u)),
            sign * 0.5 * a * k * math.sin(k * u),
            0.5 * a * k * k * math.cos(k * u),
        )


def _blend(x: float) -> tuple[float, float]:
    """(1 - cos(pi x)) / 2 and its derivative in x, x clamped to [0, 1]."""
    if x >= 1.0:
        return 1.0, 0.0
    if x <= 0.0:
        return 0.0, 0.0
    return 0.5 * (1.0 - math.cos(math.pi * x)), 0.5 * math.pi * math.sin(math.pi * x)


class StandWorld:
    """The robot on a stand: held body, free wheels (see the module docstring). The plant's interface."""

    __slots__ = (
        "params",
        "script",
        "terrain",
        "payload",
        "t_s",
        "x_m",
        "theta_rad",
        "psi_rad",
        "v_mps",
        "theta_rate_rps",
        "yaw_rate_rps",
        "s_m",
        "y_m",
        "alpha_rad",
        "phi_rel_r_rad",
        "phi_rel_l_rad",
        "wheel_rate_rel_r_rps",
        "wheel_rate_rel_l_rps",
        "wheel_acc_r_rps2",
        "wheel_acc_l_rps2",
        "tau_r_applied_nm",
        "tau_l_applied_nm",
        "xdd_mps2",
        "axle_xdd_mps2",
        "thetadd_rps2",
        "psidd_rps2",
        "hand_turns",
        "_cmd_r",
        "_cmd_l",
        "_inv_j",
        "_fric",
        "_lag_h",
        "_lag_e",
        "_lag_mean",
        "_grab",
    )

    def __init__(self, params: PlantParams | None = None, script: StandScript | None = None) -> None:
        params = PlantParams() if params is None else params
        if not isinstance(params, PlantParams):
            raise TypeError(f"StandWorld.params: must be a PlantParams, got {type(params).__name__}")
        if not params.j_wheel_kgm2 > 0.0:
            raise ValueError(f"StandWorld: a free wheel needs j_wheel_kgm2 > 0, got {params.j_wheel_kgm2!r}")
        self.params = params
        self.script = StandScript() if script is None else script
        self.terrain = Terrain.flat()  # the stand stands on level ground; the scenario's terrain is not used
        self.payload = None
        self._inv_j = 1.0 / params.j_wheel_kgm2
        self._fric = params.friction_enabled
        self._lag_h = -1.0
        self._lag_e = self._lag_mean = 0.0
        self.reset()

    # -- the plant's configuration interface (the stand holds the body: nothing changes) ----------
    def set_terrain(self, terrain: Terrain | None) -> None:
        """Accepted and ignored: the robot is on its stand."""

    def set_payload(self, payload: Payload | None) -> None:
        """Kept (``payload``) but without effect: the stand holds the body whatever it carries."""
        self.payload = payload

    def equilibrium_theta_rad(self, s_m: float = 0.0, psi_rad: float = 0.0) -> float:
        return 0.0

    def reset(self, *_args, **_kwargs) -> None:
        """Time zero, body level, wheels at rest with the encoders at zero, torques zero."""
        self.t_s = 0.0
        self.x_m = self.psi_rad = self.v_mps = self.yaw_rate_rps = self.s_m = self.y_m = self.alpha_rad = 0.0
        self.xdd_mps2 = self.axle_xdd_mps2 = self.psidd_rps2 = 0.0
        self.phi_rel_r_rad = self.phi_rel_l_rad = 0.0
        self.wheel_rate_rel_r_rps = self.wheel_rate_rel_l_rps = 0.0
        self.tau_r_applied_nm = self.tau_l_applied_nm = 0.0
        self._cmd_r = self._cmd_l = 0.0
        self._grab = [None, None]  # a hand's grip: the relative angle it started from, per wheel
        self.hand_turns = 0  # hand turns completed (both wheels)
        self._outputs()

    def command_torque(self, tau_r_nm: float, tau_l_nm: float) -> None:
        """Torques commanded to the right/left motor drivers [N m] (held until the next command)."""
        tau_r_nm = float(tau_r_nm)
        tau_l_nm = float(tau_l_nm)
        if not (math.isfinite(tau_r_nm) and math.isfinite(tau_l_nm)):
            raise ValueError(f"StandWorld.command_torque: torques must be finite, got {tau_r_nm!r}, {tau_l_nm!r}")
        self._cmd_r = tau_r_nm * self.params.torque_scale_r
        self._cmd_l = tau_l_nm * self.params.torque_scale_l

    # -- integration --------------------------------------------------------------------------
    def _acc(self, tm: float, w: float, thdd: float) -> float:
        """The relative wheel acceleration at rate ``w`` under mean motor torque ``tm``."""
        f = 0.0
        if self._fric:
            p = self.params
            f = p.axle_viscous_nms_per_rad * w + p.axle_coulomb_nm * math.tanh(w / p.coulomb_smoothing_radps)
        return (tm - f) * self._inv_j - thdd

    def _wheel(self, side: int, phi: float, w: float, tm: float, t: float, h: float) -> tuple[float, float]:
        """One RK4 substep of one wheel from ``t``, or the hand's motion while it holds the wheel."""
        start = self.script.turn_start_s[side]
        sc = self.script
        if start <= t < start + sc.turn_s:
            if self._grab[side] is None:
                self._grab[side] = phi
            s, ds = _blend((t + h - start) / sc.turn_s)
            return self._grab[side] + sc.turn_rad * s, sc.turn_rad * ds / sc.turn_s
        if self._grab[side] is not None:  # released (at rest relative to the body)
            self._grab[side] = None
            self.hand_turns += 1
        pitch = sc.pitch
        acc = self._acc
        th1 = pitch(t)[2]
        th2 = pitch(t + 0.5 * h)[2]
        th4 = pitch(t + h)[2]
        k1p, k1w = w, acc(tm, w, th1)
        w2 = w + 0.5 * h * k1w
        k2p, k2w = w2, acc(tm, w2, th2)
        w3 = w + 0.5 * h * k2w
        k3p, k3w = w3, acc(tm, w3, th2)
        w4 = w + h * k3w
        k4p, k4w = w4, acc(tm, w4, th4)
        return (
            phi + h / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p),
            w + h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w),
        )

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` [s] with n = max(1, round(dt_s * physics_rate_hz)) RK4 substeps."""
        if not (dt_s > 0.0 and dt_s < math.inf):
            raise ValueError(f"StandWorld.advance: dt_s must be a finite number > 0, got {dt_s!r}")
        p = self.params
        n = max(1, int(round(dt_s * p.physics_rate_hz)))
        h = dt_s / n
        lim = p.motor_torque_limit_nm
        cr = min(lim, max(-lim, self._cmd_r))
        cl = min(lim, max(-lim, self._cmd_l))
        if p.motor_lag_s > 0.0:
            if h != self._lag_h:
                self._lag_h = h
                self._lag_e = math.exp(-h / p.motor_lag_s)
                self._lag_mean = (p.motor_lag_s / h) * (1.0 - self._lag_e)
            e, mf = self._lag_e, self._lag_mean
        else:
            e = mf = 0.0
        t = self.t_s
        pr, wr, tr = self.phi_rel_r_rad, self.wheel_rate_rel_r_rps, self.tau_r_applied_nm
        pl, wl, tl = self.phi_rel_l_rad, self.wheel_rate_rel_l_rps, self.tau_l_applied_nm
        wheel = self._wheel
        for i in range(n):
            ts = t + i * h
            pr, wr = wheel(0, pr, wr, cr + (tr - cr) * mf, ts, h)
            pl, wl = wheel(1, pl, wl, cl + (tl - cl) * mf, ts, h)
            tr = cr + (tr - cr) * e
            tl = cl + (tl - cl) * e
        self.phi_rel_r_rad, self.wheel_rate_rel_r_rps, self.tau_r_applied_nm = pr, wr, tr
        self.phi_rel_l_rad, self.wheel_rate_rel_l_rps, self.tau_l_applied_nm = pl, wl, tl
        self.t_s = t + dt_s
        self._outputs()

    def _outputs(self) -> None:
        """The body's scripted pitch at ``t_s`` and the wheels' accelerations (truth)."""
        th, thd, thdd = self.script.pitch(self.t_s)
        self.theta_rad, self.theta_rate_rps, self.thetadd_rps2 = th, thd, thdd
        self.wheel_acc_r_rps2 = self._acc(self.tau_r_applied_nm, self.wheel_rate_rel_r_rps, thdd)
        self.wheel_acc_l_rps2 = self._acc(self.tau_l_applied_nm, self.wheel_rate_rel_l_rps, thdd)
