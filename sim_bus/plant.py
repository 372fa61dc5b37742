"""The nonlinear TWIP plant: the simulated "real world" (truth) of the robot.

Equations of motion (``docs/model.md``, re-derived independently in
``tests/test_plant_derivation.py``)::

    M(ths) q'' + c(ths, q') + G(ths, psi, alpha) = B tau + Q_friction,   q = [x, theta, psi]

- x: forward path length of the axle centre along the heading [m] (since ``reset``);
- theta: body pitch from the gravity vertical, + = top forward [rad]; ``ths = theta + alpha`` is the
  pitch from the local slope normal;
- psi: yaw about the slope normal from the uphill fall line, counter-clockwise [rad];
- tau = [T_R, T_L]: torque applied to each wheel, reaction on the body; the right wheel sits at
  -d/2 along the (leftward) axle.

Ground-plane kinematics: ``S' = x' cos(psi)``, ``Y' = x' sin(psi)``; ``S`` is the coordinate along
the terrain profile and ``alpha = terrain.slope_rad(S)``.

Approximations (stated once, here):

- Quasi-static slope: the dynamics use the local slope ``alpha(S)`` as if the ground were a plane
  of that slope; terms from the ground's curvature (alpha-dot) are neglected in the transition
  zones. ``theta`` (pitch from vertical) is the continuous state, so the pitch from the normal
  ``ths`` follows the ground; the encoder kinematics use ``ths' = theta' + (d alpha/ds) S'``.
- Payload (``set_payload``): body + point mass form one rigid composite body of mass mB + mp whose
  COM lies at distance ``l_c`` from the axle at angle ``beta`` from the body axis toward forward.
  The composite inertia is computed about its COM with the parallel-axis theorem, expressed in
  axes rotated by ``beta`` in the pitch plane, and the product of inertia in those axes is dropped
  (i.e. the composite principal axes are taken as rotated by ``beta``). The lateral COM offset
  ``y_c = mp * lateral / (mB + mp)`` enters only the static wheel-load transfer
  ``N_R/L = cos(alpha) g [(mB + mp)/2 + mw -/+ (mB + mp) y_c / d]`` that makes the two rolling
  resistances differ (which yaws a laterally eccentric robot when it drives); its inertia products
  and its gravity moment about the normal on a side-slope are neglected.
- Friction: per-wheel axle friction between wheel and body ``f = b w_rel + Tc tanh(w_rel/eps)``
  (enters as ``-B [f_R, f_L]``); rolling resistance ``F_i = Crr N_i tanh(v_i/eps_v)`` opposing each
  wheel's ground speed ``v_R/L = x' +/- (d/2) psi'`` with static normal loads ``N_i`` (no dynamic
  load transfer). By virtual work ``Q_x = -(F_R + F_L)``, ``Q_psi = (d/2)(F_L - F_R)``.
- Motor: each commanded torque is saturated at ``motor_torque_limit_nm`` and followed with a
  first-order lag, updated exactly (exponential) per substep; the generalized force of a substep
  uses the exact mean of the lagged torque over that substep.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from . import kernel
from .terrain import Terrain

__all__ = ["PlantParams", "Payload", "Plant", "dynamics_terms", "input_matrix"]


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the true robot (seed Table 2 defaults) and simulation settings."""

    m_body_kg: float = 17.6  # body mass mB [kg]
    m_wheel_kg: float = 2.2  # mass of one wheel mw [kg]
    l_com_m: float = 0.15  # axle to body COM along the body axis l [m]
    d_track_m: float = 0.47  # distance between the wheel contact points d [m]
    r_wheel_m: float = 0.127  # wheel radius r [m]
    i1_kgm2: float = 0.4032  # body roll inertia about its COM, forward axis I1 [kg m^2]
    i2_kgm2: float = 0.3297  # body pitch inertia about its COM, axle direction I2 [kg m^2]
    i3_kgm2: float = 0.1907  # body yaw inertia about its COM, body axis I3 [kg m^2]
    k_wheel_kgm2: float = 0.010  # one wheel's diametral inertia K [kg m^2]
    j_wheel_kgm2: float = 0.018  # one wheel's spin inertia J [kg m^2]
    g_mps2: float = 9.81  # gravitational acceleration [m/s^2]
    # friction
    axle_viscous_nms_per_rad: float = 0.01  # per wheel, wheel vs body [N m s/rad]
    axle_coulomb_nm: float = 0.05  # per wheel, wheel vs body [N m]
    coulomb_smoothing_radps: float = 0.05  # tanh width of the Coulomb term [rad/s]
    rolling_resistance: float = 0.015  # rolling resistance coefficient Crr [-]
    rolling_smoothing_mps: float = 0.01  # tanh width of rolling resistance [m/s]
    friction_enabled: bool = True  # False: no axle friction, no rolling resistance
    # motor drivers
    motor_torque_limit_nm: float = 12.0  # saturation of each wheel torque [N m]
    motor_lag_s: float = 0.002  # first-order lag, command -> applied torque [s]; 0 = none
    # the torque a drive really applies per N m commanded (a gear ratio or torque constant that
    # differs from the file's): the command is multiplied by it before the saturation [-]
    torque_scale_r: float = 1.0
    torque_scale_l: float = 1.0
    # integration
    physics_rate_hz: float = 2000.0  # RK4 substep rate [Hz]

    def __post_init__(self) -> None:
        positive = (
            "m_body_kg",
            "m_wheel_kg",
            "l_com_m",
            "d_track_m",
            "r_wheel_m",
            "i1_kgm2",
            "i2_kgm2",
            "i3_kgm2",
            "g_mps2",
            "coulomb_smoothing_radps",
            "rolling_smoothing_mps",
            "motor_torque_limit_nm",
            "physics_rate_hz",
            "torque_scale_r",
            "torque_scale_l",
        )
        non_negative = (
            "k_wheel_kgm2",
            "j_wheel_kgm2",
            "axle_viscous_nms_per_rad",
            "axle_coulomb_nm",
            "rolling_resistance",
            "motor_lag_s",
        )
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "friction_enabled":
                if not isinstance(v, bool):
                    raise ValueError(f"PlantParams.friction_enabled: must be True or False, got {v!r}")
            elif f.name in positive:
                if not (_is_number(v) and v > 0):
                    raise ValueError(f"PlantParams.{f.name}: must be a finite number > 0, got {v!r}")
            elif f.name in non_negative:
                if not (_is_number(v) and v >= 0):
                    raise ValueError(f"PlantParams.{f.name}: must be a finite number >= 0, got {v!r}")
        if self.rolling_resistance >= 1.0:
            raise ValueError(
                f"PlantParams.rolling_resistance: must be < 1 (a coefficient), got {self.rolling_resistance!r}"
            )


@dataclass(frozen=True)
class Payload:
    """A point mass rigidly attached to the body, in body coordinates."""

    mass_kg: float  # [kg], >= 0
    forward_m: float = 0.0  # along the body's forward axis from the body axis [m]
    lateral_m: float = 0.0  # along the axle, + = robot's left [m]
    height_m: float = 0.0  # above the axle along the body axis [m]

    def __post_init__(self) -> None:
        if not (_is_number(self.mass_kg) and self.mass_kg >= 0):
            raise ValueError(f"Payload.mass_kg: must be a finite number >= 0, got {self.mass_kg!r}")
        for name in ("forward_m", "lateral_m", "height_m"):
            v = getattr(self, name)
            if not (_is_number(v) and abs(v) <= 10.0):
                raise ValueError(f"Payload.{name}: must be a finite number within +-10 m, got {v!r}")


def composite_body(params: PlantParams, payload: Payload | None) -> dict:
    """Composite body (body + payload) as the plant uses it.

    Returns ``m_body_kg, com_l_m, com_beta_rad, com_y_m, i1_kgm2, i2_kgm2, i3_kgm2``: mass, COM
    distance from the axle in the pitch plane, its angle from the body axis toward forward, the
    lateral COM offset (+ left), and the central inertias about the beta-rotated axes (roll,
    pitch, yaw), products of inertia in those axes dropped.
    """
    p = params
    mb, l = p.m_body_kg, p.l_com_m
    if payload is None or payload.mass_kg == 0.0:
        return dict(
            m_body_kg=mb,
            com_l_m=l,
            com_beta_rad=0.0,
            com_y_m=0.0,
            i1_kgm2=p.i1_kgm2,
            i2_kgm2=p.i2_kgm2,
            i3_kgm2=p.i3_kgm2,
        )
    mp = payload.mass_kg
    m = mb + mp
    cx = mp * payload.forward_m / m
    cy = mp * payload.lateral_m / m
    cz = (mb * l + mp * payload.height_m) / m
    # inertia tensor about the composite COM, body axes (forward, left, body axis)
    t = [[p.i1_kgm2, 0.0, 0.0], [0.0, p.i2_kgm2, 0.0], [0.0, 0.0, p.i3_kgm2]]
    for mass, r in (
        (mb, (0.0 - cx, 0.0 - cy, l - cz)),
        (mp, (payload.forward_m - cx, payload.lateral_m - cy, payload.height_m - cz)),
    ):
        r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        for i in range(3):
            for j in range(3):
                t[i][j] += mass * ((r2 if i == j else 0.0) - r[i] * r[j])
    lc = math.hypot(cx, cz)
    beta = math.atan2(cx, cz)
    sb, cb = math.sin(beta), math.cos(beta)
    # u_c = (sin b, 0, cos b) along the COM direction, u_p = (cos b, 0, -sin b) forward of it
    i3c = sb * sb * t[0][0] + 2.0 * sb * cb * t[0][2] + cb * cb * t[2][2]
    i1c = cb * cb * t[0][0] - 2.0 * sb * cb * t[0][2] + sb * sb * t[2][2]
    return dict(m_body_kg=m, com_l_m=lc, com_beta_rad=beta, com_y_m=cy, i1_kgm2=i1c, i2_kgm2=t[1][1], i3_kgm2=i3c)


def input_matrix(params: PlantParams) -> tuple:
    """B (3x2) mapping [T_R, T_L] to generalized forces on [x, theta, psi]."""
    r, d = params.r_wheel_m, params.d_track_m
    return ((1.0 / r, 1.0 / r), (-1.0, -1.0), (d / (2.0 * r), -d / (2.0 * r)))


def dynamics_terms(
    params: PlantParams,
    ths: float,
    psi: float,
    alpha: float,
    xd: float,
    thd: float,
    psid: float,
    com_l_m: float | None = None,
    com_beta_rad: float = 0.0,
    m_body_kg: float | None = None,
    i2_kgm2: float | None = None,
    i1_kgm2: float | None = None,
    i3_kgm2: float | None = None,
) -> tuple:
    """(M, c, G) of ``M(ths) q'' + c + G = B tau`` as nested tuples (3x3, 3, 3).

    ``ths`` is the pitch from the slope normal (theta + alpha), ``thd`` = theta'. With the ``com_*``
    / mass / inertia arguments the body is the composite one (see ``composite_body``): all
    pitch-dependent terms use ``ths + beta`` and the central inertias are about the
    beta-rotated axes.
    """
    p = params
    mb = p.m_body_kg if m_body_kg is None else m_body_kg
    l = p.l_com_m if com_l_m is None else com_l_m
    i1 = p.i1_kgm2 if i1_kgm2 is None else i1_kgm2
    i2 = p.i2_kgm2 if i2_kgm2 is None else i2_kgm2
    i3 = p.i3_kgm2 if i3_kgm2 is None else i3_kgm2
    mw, r, d, jw, kw, g = p.m_wheel_kg, p.r_wheel_m, p.d_track_m, p.j_wheel_kgm2, p.k_wheel_kgm2, p.g_mps2
    s = math.sin(ths + com_beta_rad)
    c = math.cos(ths + com_beta_rad)
    dd = i3 - i1 - mb * l * l
    m11 = mb + 2.0 * mw + 2.0 * jw / (r * r)
    m12 = mb * l * c
    m22 = mb * l * l + i2
    m33 = i3 + 2.0 * kw + 0.5 * d * d * (mw + jw / (r * r)) - dd * s * s
    c1 = -mb * l * s * (thd * thd + psid * psid)
    c2 = dd * s * c * psid * psid
    c3 = mb * l * s * xd * psid - 2.0 * dd * s * c * thd * psid
    sa, ca = math.sin(alpha), math.cos(alpha)
    sp, cp = math.sin(psi), math.cos(psi)
    g1 = (mb + 2.0 * mw) * g * sa * cp
    g2 = -mb * g * l * (ca * s - sa * cp * c)
    g3 = -mb * g * l * sa * sp * s
    return ((m11, m12, 0.0), (m12, m22, 0.0), (0.0, 0.0, m33)), (c1, c2, c3), (g1, g2, g3)


class Plant:
    """Nonlinear TWIP truth model, RK4 at ``params.physics_rate_hz``.

    Public attributes (truth, SI units) are valid after ``reset`` and after each ``advance``:
    ``t_s, x_m, theta_rad, psi_rad, v_mps, theta_rate_rps, yaw_rate_rps, s_m, y_m, alpha_rad,
    phi_rel_r_rad, phi_rel_l_rad, wheel_rate_rel_r_rps, wheel_rate_rel_l_rps, tau_r_applied_nm,
    tau_l_applied_nm, xdd_mps2, thetadd_rps2, psidd_rps2`` (accelerations evaluated at the current
    state with the current applied torques) and ``axle_xdd_mps2`` (the axle's acceleration along the
    heading, what the IMU feels: xdd_mps2 but on a slope blend, see ``_update_outputs``). Wheel
    relative angles are positive when the wheel rolls forward relative to the body, both sides, and
    are zero at ``reset``. Change the terrain with ``set_terrain`` (the step binds it), the payload
    with ``set_payload``.

    The step is :mod:`sim_bus.kernel`'s: ``jit=None`` takes it compiled where numba is available,
    ``False`` as plain Python (the same floats), ``True`` insists on the compiled form.
    """

    __slots__ = (
        "params",
        "terrain",
        "payload",
        # States
        "t_s",
        "x_m",
        "theta_rad",
        "psi_rad",
        "v_mps",
        "theta_rate_rps",
        "yaw_rate_rps",
        "s_m",
        "y_m",
        "_roll_r",
        "_roll_l",
        "tau_r_applied_nm",
        "tau_l_applied_nm",
        # Input
        "_cmd_r",
        "_cmd_l",
        # Output (derived truth)
        "alpha_rad",
        "phi_rel_r_rad",
        "phi_rel_l_rad",
        "wheel_rate_rel_r_rps",
        "wheel_rate_rel_l_rps",
        "xdd_mps2",
        "axle_xdd_mps2",
        "thetadd_rps2",
        "psidd_rps2",
        # Composite body
        "m_body_kg",
        "com_l_m",
        "com_beta_rad",
        "com_y_m",
        "i1_kgm2",
        "i2_kgm2",
        "i3_kgm2",
        # Precomputed
        "jit",
        "_rk4",
        "_acc_at",
        "_k",
        "_terrain",
        "_lag_h",
        "_lag_e",
        "_lag_mean",
    )

    def __init__(
        self, params: PlantParams = PlantParams(), terrain: Terrain | None = None, jit: bool | None = None
    ) -> None:
        if not isinstance(params, PlantParams):
            raise TypeError(f"Plant.params: must be a PlantParams, got {type(params).__name__}")
        if jit is None:
            jit = kernel.JIT
        elif not isinstance(jit, bool):
            raise TypeError(f"Plant.jit: must be True, False or None, got {jit!r}")
        elif jit and not kernel.JIT:
            raise ValueError(f"Plant.jit: the compiled kernel is not available: {kernel.JIT_STATUS}")
        self.jit = jit  # numba-compiled step (sim_bus.kernel) or the same source as plain Python
        kern = kernel if jit else kernel.plain()
        self._rk4, self._acc_at = kern.rk4_substeps, kern.accelerations_at
        self.params = params
        self.terrain = Terrain.flat() if terrain is None else terrain
        self.payload = None
        self._lag_h = -1.0
        self._lag_e = 0.0
        self._lag_mean = 0.0
        self._set_body(None)
        self.reset()

    # -- configuration ------------------------------------------------------------------------
    def _set_body(self, payload: Payload | None) -> None:
        cb = composite_body(self.params, payload)
        self.payload = payload
        self.m_body_kg = cb["m_body_kg"]
        self.com_l_m = cb["com_l_m"]
        self.com_beta_rad = cb["com_beta_rad"]
        self.com_y_m = cb["com_y_m"]
        self.i1_kgm2 = cb["i1_kgm2"]
        self.i2_kgm2 = cb["i2_kgm2"]
        self.i3_kgm2 = cb["i3_kgm2"]
        self._make_kernel_args()

    def set_terrain(self, terrain: Terrain | None) -> None:
        """Replace the terrain (None = flat) from now on; the state is kept."""
        if terrain is not None and not isinstance(terrain, Terrain):
            raise TypeError(f"Plant.terrain: must be a Terrain or None, got {type(terrain).__name__}")
        self.terrain = Terrain.flat() if terrain is None else terrain
        self._make_kernel_args()
        self._update_outputs()

    def set_payload(self, payload: Payload | None) -> None:
        """Attach (or with None remove) a payload from now on; the state is kept."""
        if payload is not None and not isinstance(payload, Payload):
            raise TypeError(f"Plant.payload: must be a Payload or None, got {type(payload).__name__}")
        self._set_body(payload)
        self._update_outputs()

    def _make_kernel_args(self) -> None:
        """Bind the model constants and the terrain for :mod:`sim_bus.kernel`."""
        p = self.params
        mb, lc = self.m_body_kg, self.com_l_m
        mw, r, d, g = p.m_wheel_kg, p.r_wheel_m, p.d_track_m, p.g_mps2
        jw, kw = p.j_wheel_kgm2, p.k_wheel_kgm2
        mtg = (mb + 2.0 * mw) * g
        # static normal loads per unit cos(alpha) [N]; lateral COM shifts load to its side
        shift = mb * g * self.com_y_m / d
        crr = p.rolling_resistance
        self._k = kernel.pack_constants(
            m11=mb + 2.0 * mw + 2.0 * jw / (r * r),
            m22=mb * lc * lc + self.i2_kgm2,
            dd=self.i3_kgm2 - self.i1_kgm2 - mb * lc * lc,
            m33_0=self.i3_kgm2 + 2.0 * kw + 0.5 * d * d * (mw + jw / (r * r)),
            mlc=mb * lc,
            mglc=mb * g * lc,
            mtg=mtg,
            inv_r=1.0 / r,
            hd=0.5 * d,
            hd_r=0.5 * d / r,
            friction=1.0 if p.friction_enabled else 0.0,
            bv=p.axle_viscous_nms_per_rad,
            tc=p.axle_coulomb_nm,
            inv_ec=1.0 / p.coulomb_smoothing_radps,
            inv_ev=1.0 / p.rolling_smoothing_mps,
            n_r0=crr * max(0.0, 0.5 * mtg - shift),
            n_l0=crr * max(0.0, 0.5 * mtg + shift),
            beta=self.com_beta_rad,
        )
        t = self.terrain
        if self.jit:  # compiled: one signature, float64 arrays
            self._terrain = (
                np.asarray(t.edges_m, dtype=np.float64),
                np.asarray(t.slopes_rad, dtype=np.float64),
                t.transition_m,
            )
        else:  # plain Python indexes tuples faster
            self._terrain = (t.edges_m, t.slopes_rad, t.transition_m)

    # -- state ----------------------------------------------------------------------------------
    def equilibrium_theta_rad(self, s_m: float = 0.0, psi_rad: float = 0.0) -> float:
        """Static equilibrium pitch from vertical (Eq. 3 generalized to heading and composite COM).

        At rest rows x and theta give ``g1 = u / r`` and ``g2 = -u``, u = T_R + T_L.
        """
        p = self.params
        a = self.terrain.slope_rad(s_m)
        sa, ca, cp = math.sin(a), math.cos(a), math.cos(psi_rad)
        mt = self.m_body_kg + 2.0 * p.m_wheel_kg
        k = p.r_wheel_m * mt * sa * cp / (self.m_body_kg * self.com_l_m)
        amp = math.hypot(ca, sa * cp)
        if abs(k) > amp:
            raise ValueError(f"Plant.reset: no static equilibrium pitch on a {math.degrees(a):.1f} deg slope")
        # ca sin(phi) - sa cp cos(phi) = amp sin(phi - delta) = k, phi = ths + beta
        delta = math.atan2(sa * cp, ca)
        return delta + math.asin(k / amp) - self.com_beta_rad - a

    def reset(
        self,
        s_m: float = 0.0,
        v_mps: float = 0.0,
        theta_rad: float | None = None,
        psi_rad: float = 0.0,
        theta_rate_rps: float = 0.0,
        yaw_rate_rps: float = 0.0,
    ) -> None:
        """Start at profile position ``s_m`` with speed ``v_mps`` and heading ``psi_rad``.

        ``theta_rad=None`` puts the body at its static equilibrium pitch for the local slope. Rates
        default to zero; applied and commanded torques are zero; x, y, t and the encoders restart
        at zero.
        """
        for name, v in (
            ("s_m", s_m),
            ("v_mps", v_mps),
            ("psi_rad", psi_rad),
            ("theta_rate_rps", theta_rate_rps),
            ("yaw_rate_rps", yaw_rate_rps),
        ):
            if not _is_number(v):
                raise ValueError(f"Plant.reset: {name} must be a finite number, got {v!r}")
        if theta_rad is None:
            theta_rad = self.equilibrium_theta_rad(s_m, psi_rad)
        elif not _is_number(theta_rad):
            raise ValueError(f"Plant.reset: theta_rad must be a finite number or None, got {theta_rad!r}")
        self.t_s = 0.0
        self.x_m = 0.0
        self.theta_rad = float(theta_rad)
        self.psi_rad = float(psi_rad)
        self.v_mps = float(v_mps)
        self.theta_rate_rps = float(theta_rate_rps)
        self.yaw_rate_rps = float(yaw_rate_rps)
        self.s_m = float(s_m)
        self.y_m = 0.0
        ths0 = self.theta_rad + self.terrain.slope_rad(self.s_m)
        self._roll_r = ths0  # wheel rolling angle; phi_rel = roll - ths, so encoders start at 0
        self._roll_l = ths0
        self.tau_r_applied_nm = 0.0
        self.tau_l_applied_nm = 0.0
        self._cmd_r = 0.0
        self._cmd_l = 0.0
        self._update_outputs()

    def command_torque(self, tau_r_nm: float, tau_l_nm: float) -> None:
        """Torques commanded to the right/left motor drivers [N m] (held until the next command)."""
        tau_r_nm = float(tau_r_nm)
        tau_l_nm = float(tau_l_nm)
        if not (math.isfinite(tau_r_nm) and math.isfinite(tau_l_nm)):
            raise ValueError(f"Plant.command_torque: torques must be finite, got {tau_r_nm!r}, {tau_l_nm!r}")
        self._cmd_r = tau_r_nm * self.params.torque_scale_r
        self._cmd_l = tau_l_nm * self.params.torque_scale_l

    # -- integration ----------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` [s] with n = max(1, round(dt_s * physics_rate_hz)) RK4 substeps."""
        if not (dt_s > 0.0 and dt_s < math.inf):
            raise ValueError(f"Plant.advance: dt_s must be a finite number > 0, got {dt_s!r}")
        p = self.params
        n = int(round(dt_s * p.physics_rate_hz))
        if n < 1:
            n = 1
        h = dt_s / n
        lim = p.motor_torque_limit_nm
        cr = self._cmd_r
        cl = self._cmd_l
        cr = lim if cr > lim else (-lim if cr < -lim else cr)
        cl = lim if cl > lim else (-lim if cl < -lim else cl)
        if p.motor_lag_s > 0.0:
            if h != self._lag_h:
                self._lag_h = h
                self._lag_e = math.exp(-h / p.motor_lag_s)
                self._lag_mean = (p.motor_lag_s / h) * (1.0 - self._lag_e)
            e = self._lag_e
            mf = self._lag_mean
        else:
            e = 0.0
            mf = 0.0
        (
            self.x_m,
            self.theta_rad,
            self.psi_rad,
            self.s_m,
            self.y_m,
            self._roll_r,
            self._roll_l,
            self.v_mps,
            self.theta_rate_rps,
            self.yaw_rate_rps,
            self.tau_r_applied_nm,
            self.tau_l_applied_nm,
        ) = self._rk4(
            self._k,
            *self._terrain,
            (
                self.x_m,
                self.theta_rad,
                self.psi_rad,
                self.s_m,
                self.y_m,
                self._roll_r,
                self._roll_l,
                self.v_mps,
                self.theta_rate_rps,
                self.yaw_rate_rps,
                self.tau_r_applied_nm,
                self.tau_l_applied_nm,
            ),
            n,
            h,
            cr,
            cl,
            e,
            mf,
        )
        self.t_s += dt_s
        self._update_outputs()

    def _update_outputs(self) -> None:
        """Derived truth at the current state: slope, encoders, accelerations."""
        a, da, self.xdd_mps2, self.thetadd_rps2, self.psidd_rps2 = self._acc_at(
            self._k,
            *self._terrain,
            self.theta_rad,
            self.psi_rad,
            self.s_m,
            self.v_mps,
            self.theta_rate_rps,
            self.yaw_rate_rps,
            self.tau_r_applied_nm,
            self.tau_l_applied_nm,
        )
        self.alpha_rad = a
        ths = self.theta_rad + a
        cp = math.cos(self.psi_rad)
        ths_d = self.theta_rate_rps + da * self.v_mps * cp
        # the axle's acceleration along the heading (the IMU's): on a slope blend the axle runs on the
        # profile's offset curve, at v (1 - r kappa) with kappa = alpha'(s) cos(psi) the curvature along
        # the heading (the encoders' x' = r (phi_rel' + theta') is that speed); its rate adds
        # -r v kappa' to v' (kappa' = alpha'' s' cos(psi) - alpha' sin(psi) psi', alpha'' by a central
        # difference). Off a blend it is xdd_mps2.
        xdd = self.xdd_mps2
        if da != 0.0:
            r, v, sm = self.params.r_wheel_m, self.v_mps, self.s_m
            t = self.terrain
            dda = (t.slope_and_gradient(sm + 1e-4)[1] - t.slope_and_gradient(sm - 1e-4)[1]) * 5e3
            kd = dda * v * cp * cp - da * math.sin(self.psi_rad) * self.yaw_rate_rps
            xdd = xdd * (1.0 - r * da * cp) - r * v * kd
        self.axle_xdd_mps2 = xdd
        self.phi_rel_r_rad = self._roll_r - ths
        self.phi_rel_l_rad = self._roll_l - ths
        hdq = 0.5 * self.params.d_track_m * self.yaw_rate_rps
        inv_r = 1.0 / self.params.r_wheel_m
        self.wheel_rate_rel_r_rps = (self.v_mps + hdq) * inv_r - ths_d
        self.wheel_rate_rel_l_rps = (self.v_mps - hdq) * inv_r - ths_d

    # -- energy ---------------------------------------------------------------------------------
    def energy_j(self) -> float:
        """Kinetic + potential energy of the whole robot in the world [J].

        T = q'^T M q' / 2 (the no-slip kinetic energy, wheels' spin included); V = g times the
        heights of the wheels/axle (terrain height + r cos(alpha)) and of the (composite) body COM.
        """
        p = self.params
        a = self.terrain.slope_rad(self.s_m)
        m, _, _ = dynamics_terms(
            p,
            self.theta_rad + a,
            self.psi_rad,
            a,
            self.v_mps,
            self.theta_rate_rps,
            self.yaw_rate_rps,
            com_l_m=self.com_l_m,
            com_beta_rad=self.com_beta_rad,
            m_body_kg=self.m_body_kg,
            i1_kgm2=self.i1_kgm2,
            i2_kgm2=self.i2_kgm2,
            i3_kgm2=self.i3_kgm2,
        )
        u = (self.v_mps, self.theta_rate_rps, self.yaw_rate_rps)
        kin = 0.5 * sum(u[i] * m[i][j] * u[j] for i in range(3) for j in range(3))
        phi = self.theta_rad + a + self.com_beta_rad
        axle_h = self.terrain.height_m(self.s_m) + p.r_wheel_m * math.cos(a)
        com_up = self.com_l_m * (math.cos(phi) * math.cos(a) + math.sin(phi) * math.cos(self.psi_rad) * math.sin(a))
        mt = self.m_body_kg + 2.0 * p.m_wheel_kg
        return kin + p.g_mps2 * (mt * axle_h + self.m_body_kg * com_up)
