"""Offline gain design: LQR on the flat-ground linearisation, mapped to the nominal PID gains.

Design time only (numpy and python-control): the control loop never calls it. The firmware imports
it at load time for a robot file's ``design = "lqr"`` (``firmware_py.config``), and ``twip gains``
for its report; it sits in ``firmware_py`` so that no package below ``tools`` imports ``tools``.
python-control (the tools extra) is imported by the functions that call it (:func:`_control`), so
importing this module, and building ``twip``'s parser, works on the plain install.

States [x, x', theta, theta'] (m, m/s, rad, rad/s), input u = T_R + T_L (N m); u = -K x maps
to ki_vel = -K[0], kp_vel = -K[1], kp_pitch = -K[2], kd_pitch = -K[3] (the velocity integrator is
the position state; ``firmware_py/params.py``, docs/model.md Section 7.3).

:func:`design` computes K by ``control.lqr`` (method "continuous") or ``control.dlqr`` on the
zero-order-hold model at the control rate (method "discrete"), and in both cases evaluates the
loop as the firmware runs it: the plant sampled at ``rate_hz`` with a zero-order hold, u[k] =
-K x[k] held over the tick (``firmware_py.loop``: feedback of tick k in, torques of tick k out).

Stability margins (:class:`Margins`) are those of the loop broken at the plant input,
``L(z) = K (zI - Ad)^-1 Bd`` (negative feedback: the closed loop is 1 + L(z) = 0). The pendulum
is open-loop unstable (a pole at +sqrt(a2), +7.69 rad/s for Table 2), so by the Nyquist
criterion L must encircle -1 and the gain of the loop is bounded on both sides: scaling K by a
factor below the *gain reduction margin* (less than 1, negative dB) lets the pendulum fall, above
the *gain margin* (more than 1) the loop oscillates at high frequency (for these designs: at the
Nyquist frequency, pi * rate_hz, a sampling effect). ``control.stability_margins`` returns the
gain of L at every phase crossover as 1/|L| (below 1 for the reduction margins) and, without
``returnall``, the one nearest to 1 in dB, which for the Table 2 robot is the reduction margin
(0.371, -8.61 dB at 2.65 rad/s); :func:`loop_margins` takes the stable interval of the factor
from all of them. The delay margin, phase margin / gain crossover, is the extra delay before the
torque reaches the wheels that the loop tolerates (one tick of computation, or the 2 ms lag of
the drives, is far inside it for the default gains).

Two numerical points, both found by the check of ``tests/test_gains.py`` (scale K just outside a
reported bound: the sampled closed loop must turn unstable, just inside it must not):

- python-control's default ('best' -> 'poly') margin method for a discrete loop converts it to a
  transfer function in z; at 500 Hz the poles crowd z = 1 and the polynomial roots are wrong (for
  the default design it reported a gain margin of 0.558 at 2.36 rad/s and a phase margin of 15.8
  deg at 5.97 rad/s, where |L| = 2.17; the closed loop is in fact stable down to 0.371 and the
  phase margin is 62.6 deg at 18.8 rad/s). The margins are therefore computed from a dense
  frequency response (``control.frd``), which python-control's own 'frd' method also uses.
- A crossing of the negative real axis exactly at the Nyquist frequency (z = -1, where L is real)
  is no sign change of the phase on a grid below it, so python-control does not find it; it is
  evaluated directly (the upper gain margin of the default design, x49.85, +33.95 dB).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .params import ControllerParams, ParamError, RobotParams

METHODS = ("continuous", "discrete")
DEFAULT_Q = (3.0, 30.0, 300.0, 1.0)
DEFAULT_R = 1.0
#: initial pitch of the torque check, at rest, in rad
LEAN_RAD = math.radians(3.0)
#: slope of the static torque check, in rad
SLOPE_RAD = math.radians(10.0)
#: relative step outside/inside a margin at which the sampled closed loop is checked
MARGIN_CHECK_STEP = 0.01
#: points of the log frequency grid of the margins (the crossings are refined on its spline)
N_FREQ = 2000


def _control():
    """python-control: a ``ModuleNotFoundError`` (name ``control``) where it is not installed, which
    ``twip`` (tools.extras) and the robot file's reading (firmware_py.config) turn into one line
    naming the tools extra."""
    import control

    return control


def linearise(p: RobotParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A, B of the upright flat-ground model: x'' = a1 theta + b1 u, theta'' = a2 theta + b2 u.

    From rows x and theta of M q'' + C q' + G = B tau at theta = theta' = psi' = 0 (C q' vanishes to
    first order, G = [0, -mB g l theta]): ``M0 [x'', theta''] = [u / r, -u] + [0, mB g l theta]``,
    M0 = [[mB + 2 mw + 2 J / r^2, mB l], [mB l, mB l^2 + I2]]. Valid for any RobotParams: only mB,
    mw, l, r, J, I2 and g enter (d, I1, I3 and K act on yaw only, decoupled at upright).
    """
    p = p or RobotParams()
    mB, mw, l, r, g = p.m_body_kg, p.m_wheel_kg, p.l_com_m, p.r_wheel_m, p.g_mps2
    m11 = mB + 2 * mw + 2 * p.j_wheel_kgm2 / r**2
    m12 = mB * l
    m22 = mB * l * l + p.i2_kgm2
    Minv = np.linalg.inv(np.array([[m11, m12], [m12, m22]]))
    # M q'' = B u - G, G linearised: [0, -mB g l theta]
    acc_theta = Minv @ np.array([0.0, mB * g * l])
    acc_u = Minv @ np.array([1.0 / r, -1.0])
    A = np.array([[0, 1, 0, 0], [0, 0, acc_theta[0], 0], [0, 0, 0, 1], [0, 0, acc_theta[1], 0]], float)
    B = np.array([[0.0], [acc_u[0]], [0.0], [acc_u[1]]])
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Ad, Bd of the zero-order-hold discretisation at ``rate_hz`` (``control.c2d``)."""
    control = _control()
    sysd = control.c2d(control.ss(A, B, np.eye(A.shape[0]), np.zeros((A.shape[0], B.shape[1]))), 1.0 / rate_hz, "zoh")
    return np.asarray(sysd.A), np.asarray(sysd.B)


def lqr(q_diag=(10.0, 1.0, 100.0, 1.0), r_weight: float = 1.0, p: RobotParams | None = None):
    """K (u = -K x) of the continuous LQR (``control.lqr``) and the continuous closed-loop poles (rad/s)."""
    control = _control()
    A, B = linearise(p)
    K, _, poles = control.lqr(A, B, np.diag(np.asarray(q_diag, float)), np.array([[float(r_weight)]]))
    return np.asarray(K).ravel(), np.asarray(poles)


def pid_gains(K) -> dict:
    return {
        "ki_vel_nm_per_m": -K[0],
        "kp_vel_nms_per_m": -K[1],
        "kp_pitch_nm_per_rad": -K[2],
        "kd_pitch_nms_per_rad": -K[3],
    }


@dataclass(frozen=True)
class Margins:
    """Margins of the sampled loop broken at the plant input, L(z) = K (zI - Ad)^-1 Bd.

    The closed loop stays stable while K is scaled by a factor between ``gain_reduction_factor``
    (below 1: the open-loop unstable pendulum needs at least that much of K; 0 when there is no
    such bound) and ``gain_margin_factor`` (above 1; inf when there is none). In dB:
    ``gain_reduction_margin_db`` (negative) and ``gain_margin_db``. ``phase_margin_deg`` at
    ``gain_crossover_radps`` is the smallest one over all gain crossovers; ``delay_margin_ms`` the
    smallest phase margin / crossover (in rad over rad/s). ``modulus_margin`` = min |1 + L| over
    the frequency grid (1 / the peak sensitivity). ``python_control`` holds what
    ``control.stability_margins`` returned for the frequency response (returnall: every phase
    crossover's 1/|L| and frequency, every gain crossover's phase margin and frequency; the
    Nyquist-frequency crossing it cannot see is added to ``gm``/``wpc`` separately as
    ``nyquist_gm``). ``verified``: the sampled closed loop is unstable at 1 % beyond each finite
    bound and stable at 1 % inside it.
    """

    gain_margin_factor: float
    gain_margin_db: float
    phase_crossover_radps: float  # where the upper bound is met, in rad/s (nan without one)
    gain_reduction_factor: float
    gain_reduction_margin_db: float
    reduction_crossover_radps: float  # where the lower bound is met, in rad/s (nan without one)
    phase_margin_deg: float
    gain_crossover_radps: float
    delay_margin_ms: float
    modulus_margin: float
    verified: bool
    python_control: dict = field(default_factory=dict)


@dataclass(frozen=True)
class GainDesign:
    """One LQR design and the loop it gives when run at ``rate_hz``.

    ``K`` (u = -K [x, x', theta, theta'], u = T_R + T_L in N m), ``gains`` (the PID gains it maps
    to, :func:`pid_gains`, unrounded), ``poles_continuous_radps`` (eig(A - B K), method continuous
    only, else None), ``poles_z`` (eig(Ad - Bd K) at ``rate_hz``) and ``poles_z_as_s_radps`` (ln(z)
    * rate_hz), ``margins``; the torque checks: ``peak_torque_sum_nm`` (max |u| of the sampled
    linear closed loop from a 3 deg lean at rest; None when that loop is unstable),
    ``slope_torque_sum_nm`` and ``slope_theta_eq_rad`` (standing still on a 10 deg slope; None
    without an equilibrium there). ``feasible`` and ``reasons`` (one sentence each).
    """

    robot: RobotParams
    method: str
    rate_hz: float
    q: tuple
    r: float
    torque_limit_nm: float
    K: tuple
    gains: dict
    poles_continuous_radps: tuple | None
    poles_z: tuple
    poles_z_as_s_radps: tuple
    margins: Margins | None
    controllability_rank: int
    peak_torque_sum_nm: float | None
    slope_torque_sum_nm: float
    slope_theta_eq_rad: float | None
    feasible: bool
    reasons: list

    @property
    def max_abs_z(self) -> float:
        return max(abs(z) for z in self.poles_z) if self.poles_z else math.nan

    def describe(self) -> str:
        """The method and discretisation in words."""
        if self.method == "continuous":
            return f"continuous LQR, implemented at {self.rate_hz:g} Hz: zero-order hold, one sample per tick"
        return (
            f"discrete LQR on the zero-order-hold model at {self.rate_hz:g} Hz, implemented at {self.rate_hz:g} Hz: "
            "zero-order hold, one sample per tick"
        )


def _spectral_radius(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, factor: float = 1.0) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(Ad - factor * (Bd @ K)))))


def _loop_at(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, z: complex) -> complex | None:
    """L(z) = K (zI - Ad)^-1 Bd, None where zI - Ad is (numerically) singular."""
    M = z * np.eye(Ad.shape[0]) - Ad
    if np.linalg.cond(M) > 1e12:
        return None
    return complex((K @ np.linalg.solve(M, Bd)).item())


def loop_margins(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, rate_hz: float) -> Margins:
    """Margins of L(z) = K (zI - Ad)^-1 Bd sampled at ``rate_hz`` (see the module docstring, :class:`Margins`)."""
    control = _control()
    K = np.atleast_2d(np.asarray(K, float))
    dt = 1.0 / rate_hz
    w_nyq = math.pi * rate_hz
    # a grid from well below the slowest closed-loop dynamics to just below the Nyquist frequency
    s_cl = np.log(np.linalg.eigvals(Ad - Bd @ K).astype(complex)) * rate_hz
    slow = min((abs(s) for s in s_cl if abs(s) > 1e-9), default=1.0)
    w = np.logspace(math.log10(min(1e-3, 1e-2 * slow)), math.log10(w_nyq * (1 - 1e-6)), N_FREQ)
    zs = np.exp(1j * w * dt)
    resp = (K @ np.linalg.solve(zs[:, None, None] * np.eye(Ad.shape[0]) - Ad, Bd)).ravel()  # L(e^jwT) on the grid
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(control.frd(resp, w), returnall=True)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(a, float)) for a in (gm, pm, wpc, wgc))
    crossings = list(zip(gm.tolist(), wpc.tolist()))
    nyquist_gm = math.nan
    for z, wz in ((-1.0, w_nyq), (1.0, 0.0)):  # the ends of the grid, where L is real
        Lz = _loop_at(Ad, Bd, K, z)
        if Lz is not None and Lz.real < 0:
            crossings.append((1.0 / abs(Lz.real), wz))
            if z == -1.0:
                nyquist_gm = 1.0 / abs(Lz.real)
    lower = [(g, wz) for g, wz in crossings if g < 1.0]
    upper = [(g, wz) for g, wz in crossings if g > 1.0]
    g_lo, w_lo = max(lower) if lower else (0.0, math.nan)
    g_hi, w_hi = min(upper) if upper else (math.inf, math.nan)
    if pm.size:
        i = int(np.argmin(np.abs(pm)))
        pm_deg, wc = float(pm[i]), float(wgc[i])
        dm_s = min(
            (max(math.radians(p), 0.0) / wi for p, wi in zip(pm.tolist(), wgc.tolist()) if wi > 0), default=math.inf
        )
    else:
        pm_deg, wc, dm_s = math.inf, math.nan, math.inf
    modulus = float(np.min(np.abs(1.0 + resp)))

    step = MARGIN_CHECK_STEP
    verified = _spectral_radius(Ad, Bd, K) < 1.0
    if verified and g_lo > 0:
        verified = (
            _spectral_radius(Ad, Bd, K, g_lo * (1 - step)) >= 1.0 > _spectral_radius(Ad, Bd, K, g_lo * (1 + step))
        )
    if verified and math.isfinite(g_hi):
        verified = (
            _spectral_radius(Ad, Bd, K, g_hi * (1 - step)) < 1.0 <= _spectral_radius(Ad, Bd, K, g_hi * (1 + step))
        )

    def db(x: float) -> float:
        return 20.0 * math.log10(x) if x > 0 else -math.inf

    return Margins(
        gain_margin_factor=g_hi,
        gain_margin_db=db(g_hi),
        phase_crossover_radps=w_hi,
        gain_reduction_factor=g_lo,
        gain_reduction_margin_db=db(g_lo),
        reduction_crossover_radps=w_lo,
        phase_margin_deg=pm_deg,
        gain_crossover_radps=wc,
        delay_margin_ms=1000.0 * dm_s,
        modulus_margin=modulus,
        verified=bool(verified),
        python_control={
            "gm": gm.tolist(),
            "wpc_radps": wpc.tolist(),
            "pm_deg": pm.tolist(),
            "wgc_radps": wgc.tolist(),
            "nyquist_gm": nyquist_gm,
        },
    )


def _check_inputs(q, r, rate_hz, torque_limit_nm, method, where: str = "") -> tuple[tuple, float]:
    bad_q = f"{where}q: four non-negative numbers (weights of x, x', theta, theta'), got {q!r}"
    if isinstance(q, (str, bytes)):
        raise ValueError(bad_q)
    try:
        ql = list(q)
        qt = tuple(float(v) for v in ql)
    except (TypeError, ValueError):
        raise ValueError(bad_q) from None
    if len(qt) != 4 or any(isinstance(v, bool) for v in ql) or not all(math.isfinite(v) and v >= 0 for v in qt):
        raise ValueError(bad_q)
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r <= 0:
        raise ValueError(f"{where}r: a positive number (weight of the torque sum), got {r!r}")
    if method not in METHODS:
        raise ValueError(f"{where}method: one of {', '.join(METHODS)}, got {method!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: a positive control rate in Hz, got {rate_hz!r}")
    if not (math.isfinite(torque_limit_nm) and torque_limit_nm > 0):
        raise ValueError(f"torque_limit_nm: a positive torque per wheel in N m, got {torque_limit_nm!r}")
    return qt, float(r)


def design(
    robot: RobotParams,
    rate_hz: float = 500.0,
    q=DEFAULT_Q,
    r: float = DEFAULT_R,
    torque_limit_nm: float = 12.0,
    method: str = "continuous",
) -> GainDesign:
    """LQR gains for ``robot`` with Q = diag(q), R = r, and the loop they give at ``rate_hz``.

    method "continuous": ``control.lqr`` on (A, B) (the ControllerParams defaults for Table 2 and
    the default q, r). method "discrete": ``control.dlqr`` on the zero-order-hold model at
    ``rate_hz`` with Q dt, R dt (the sampled cost; the common factor dt leaves K unchanged). The
    design is then checked (``reasons``, ``feasible``): (a) (A, B) stabilisable (rank of
    ``control.ctrb``), (b) the peak torque sum of the sampled linear loop from a 3 deg lean at
    rest within 2 * torque_limit_nm (both wheels saturated: a saturated inverted pendulum is not
    stabilised by a linear design), (c) the static torque sum to stand on a 10 deg slope,
    (mB + 2 mw) g r sin(10 deg) (pitch theta_eq of Eq. 3), within 2 * torque_limit_nm, (d) every
    sampled closed-loop pole inside the unit circle, (e) the gains within ControllerParams' ranges.
    Raises ValueError for bad q, r, method, rate or torque limit.
    """
    control = _control()
    qt, rw = _check_inputs(q, r, rate_hz, torque_limit_nm, method)
    A, B = linearise(robot)
    dt = 1.0 / rate_hz
    Q, R = np.diag(qt), np.array([[rw]])
    Ad, Bd = zoh(A, B, rate_hz)
    reasons: list[str] = []

    rank = int(np.linalg.matrix_rank(control.ctrb(A, B)))
    poles_c = None
    if rank < A.shape[0]:
        reasons.append(
            f"(A, B) is not stabilisable: the controllability matrix has rank {rank} of {A.shape[0]}, the wheel "
            "torque does not reach every state; check the robot parameters (mass, inertia, l_com_m, r_wheel_m)"
        )
        K = np.full((1, 4), math.nan)
    else:
        try:
            if method == "continuous":
                K, _, e = control.lqr(A, B, Q, R)
                poles_c = tuple(complex(p) for p in np.asarray(e))
            else:
                K, _, _ = control.dlqr(Ad, Bd, Q * dt, R * dt)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise ValueError(f"q, r: no stabilising LQR solution for Q = diag{qt}, R = {rw:g} ({e})") from None
        K = np.atleast_2d(np.asarray(K, float))

    ok = bool(np.all(np.isfinite(K)))
    Kv = K.ravel()
    poles_z: tuple = ()
    poles_s: tuple = ()
    margins = None
    peak = None
    if ok:
        z = np.linalg.eigvals(Ad - Bd @ K).astype(complex)
        z = z[np.argsort(-np.abs(z))]
        poles_z = tuple(complex(v) for v in z)
        poles_s = tuple(complex(v) for v in np.log(z) * rate_hz)
        margins = loop_margins(Ad, Bd, K, rate_hz)
        rho = max(abs(v) for v in z)
        if rho >= 1.0:
            reasons.append(
                f"the loop is unstable as the firmware runs it: at {rate_hz:g} Hz (zero-order hold) a closed-loop "
                f"pole has |z| = {rho:.6f} >= 1; raise the control rate, use the discrete method, or give every "
                "Q weight a positive value"
            )
        else:
            peak = _peak_torque_sum(Ad, Bd, K, rate_hz, poles_s)
            if peak > 2.0 * torque_limit_nm:
                reasons.append(
                    f"the torque limit {torque_limit_nm:g} N m per wheel cannot catch a 3 deg lean: the loop asks "
                    f"{peak:.1f} N m in sum, more than {2.0 * torque_limit_nm:g} N m; raise drives.*.torque_limit_nm "
                    f"or lower Q's pitch weight (q[2] = {qt[2]:g}) or raise r"
                )
        try:
            ControllerParams(**{k: float(v) for k, v in pid_gains(Kv).items()})  # type: ignore[arg-type]
        except ParamError as e:
            reasons.append(f"the gains do not fit the controller: {e}; change Q or R")

    mt = robot.m_body_kg + 2.0 * robot.m_wheel_kg
    slope_torque = mt * robot.g_mps2 * robot.r_wheel_m * math.sin(SLOPE_RAD)
    try:
        theta_eq = robot.theta_eq_rad(SLOPE_RAD)
    except ParamError:
        theta_eq = None
        reasons.append(
            f"the robot has no static equilibrium on a 10 deg slope: (mB + 2 mw) r sin(10 deg) = "
            f"{mt * robot.r_wheel_m * math.sin(SLOPE_RAD):.3f} kg m exceeds mB l = "
            f"{robot.m_body_kg * robot.l_com_m:.3f} kg m; raise the body's centre of gravity or use smaller wheels"
        )
    if slope_torque > 2.0 * torque_limit_nm:
        eq = f" (pitch {math.degrees(theta_eq):.1f} deg)" if theta_eq is not None else ""
        reasons.append(
            f"the torque limit {torque_limit_nm:g} N m per wheel cannot hold the robot on a 10 deg slope: standing "
            f"there{eq} takes (mB + 2 mw) g r sin(10 deg) = {slope_torque:.2f} N m in sum, more than "
            f"{2.0 * torque_limit_nm:g} N m; raise drives.*.torque_limit_nm (or lower the mass or the wheel radius)"
        )

    return GainDesign(
        robot=robot,
        method=method,
        rate_hz=float(rate_hz),
        q=qt,
        r=rw,
        torque_limit_nm=float(torque_limit_nm),
        K=tuple(float(k) for k in Kv),
        gains={k: float(v) for k, v in pid_gains(Kv).items()},
        poles_continuous_radps=poles_c,
        poles_z=poles_z,
        poles_z_as_s_radps=poles_s,
        margins=margins,
        controllability_rank=rank,
        peak_torque_sum_nm=peak,
        slope_torque_sum_nm=slope_torque,
        slope_theta_eq_rad=theta_eq,
        feasible=not reasons,
        reasons=reasons,
    )


def _peak_torque_sum(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, rate_hz: float, poles_s, x0=None) -> float:
    """max |u[k]| of x[k+1] = (Ad - Bd K) x[k], u[k] = -K x[k], from x0 (default [0, 0, 3 deg, 0]), in N m.

    For the LQR designs tried (Table 2, the heavy robot, Q from 0.1 to 3e5) the peak from a lean
    at rest is the first tick's, kp_pitch * 3 deg; other initial states peak later.

    Over five time constants of the slowest closed-loop pole (at least 5 s, at most 120 s).
    """
    decay = min((-s.real for s in poles_s if s.real < 0), default=1.0)
    n = int(rate_hz * min(120.0, max(5.0, 5.0 / decay)))
    Acl = Ad - Bd @ K
    x = np.array([0.0, 0.0, LEAN_RAD, 0.0]) if x0 is None else np.asarray(x0, float)
    Kr = K.ravel()
    peak = 0.0
    # block the propagation: X[:, j] = Acl^j x over 256 steps at a time
    block = 256
    powers = [np.eye(4)]
    for _ in range(block - 1):
        powers.append(Acl @ powers[-1])
    P = np.stack(powers)  # (block, 4, 4)
    Ablock = Acl @ P[-1]
    done = 0
    while done < n:
        X = P @ x  # (block, 4)
        peak = max(peak, float(np.max(np.abs(X @ Kr))))
        x = Ablock @ x
        done += block
    return peak


def design_from_table(robot: RobotParams, controller_table: dict, rate_hz: float, torque_limit_nm: float) -> GainDesign:
    """:func:`design` from a robot file's [controller] table (``design = "lqr"``).

    Keys read: ``q`` (four non-negative numbers, default 3, 30, 300, 1), ``r`` (positive, default
    1), ``method`` ("continuous" or "discrete", default continuous); other keys are ignored.
    Raises ValueError naming ``controller.q`` / ``controller.r`` / ``controller.method``.
    """
    q = controller_table.get("q", DEFAULT_Q)
    r = controller_table.get("r", DEFAULT_R)
    method = controller_table.get("method", "continuous")
    _check_inputs(q, r, rate_hz, torque_limit_nm, method, where="controller.")
    return design(robot, rate_hz=rate_hz, q=q, r=r, torque_limit_nm=torque_limit_nm, method=method)
