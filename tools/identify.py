"""Identification: fit the robot file's physics from recorded runs (``twip identify``, docs/identify.md).

Two fits, both linear least squares in the quantities the data determine (the regressor form is
docs/identify.md, section "The model the fit uses"):

- wheels up (:func:`fit_wheels`): per wheel ``(J/k) (phi'' + theta'') + (b/k) w + (Tc/k) tanh(w/eps) = T``
  with T the commanded torque, k the drive's torque scale (applied over commanded), J the spin
  inertia of wheel and rotor, b and Tc the viscous and Coulomb axle friction, w the relative wheel rate;
- on the ground (:func:`fit_ground`): the pitch row and the forward row of the equations of motion
  (docs/model.md Section 3, flat ground, no turning) and the accelerometer's specific force
  (Section 7.5), in the commanded-torque units of the right drive (everything divided by ``k_R``);
  the wheel radius is the one product that makes it nonlinear (Gauss-Newton).

The total mass (the scale's number) then splits the torque scale out, and with the file's wheel mass
the body mass; what stays a combination is reported as one (:class:`Estimate` ``combination``).

Signals are those a log of the bus carries (:class:`Samples`: IMU pitch, pitch rate, accelerometer,
encoders, torque commands), filtered zero-phase (``scipy.signal.sosfiltfilt``) and differentiated;
the covariance is a Newey-West (Bartlett) sandwich, since filtered residuals are correlated.
Offline only: nothing here runs in the control tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "IdentifyError",
    "Samples",
    "Estimate",
    "WheelFit",
    "GroundFit",
    "Identification",
    "fit_wheels",
    "fit_ground",
    "identify",
    "COULOMB_EPS_RADPS",
    "ROLLING_EPS_MPS",
]

#: the width of tanh(w / eps) that stands for sign(w) in the Coulomb friction (the simulator's, rad/s)
COULOMB_EPS_RADPS = 0.05
#: the same for the rolling resistance, in m/s
ROLLING_EPS_MPS = 0.01
#: the zero-phase low-pass applied to every signal before differentiating, in Hz
CUTOFF_HZ = 4.0
#: the Coulomb regressor tanh(w / eps) is computed from wheel rates low-passed at this (light) cutoff,
#: then filtered like every other signal: a nonlinear term does not commute with the filter, and
#: tanh of the 4 Hz rate smears the sign change at each reversal (the fit's b 1-2.5 % high and Tc as
#: much low, with the truth just outside their intervals), in Hz
COULOMB_RATE_CUTOFF_HZ = 30.0
#: below this the fit's pitch is the IMU's, above it the gyro's integral, in Hz
PITCH_BLEND_HZ = 0.2
#: rows are taken every this many control ticks (the filtered signals hold nothing above the cutoff)
ROW_EVERY = 5
#: seconds trimmed at both ends of every continuous stretch (the filter's edge)
TRIM_S = 1.0
#: wheels up: rows this close to a step of the commanded torque are left out, in s
STEP_GUARD_S = 0.3
#: the least a ground run must move to be fitted: peak speed (m/s), RMS forward acceleration (m/s^2)
MIN_SPEED_MPS = 0.05
MIN_ACCEL_MPS2 = 0.02
#: z of the two-sided 95 % interval
Z95 = 1.959964


class IdentifyError(ValueError):
    """The data cannot give the fit: one line naming what is missing."""


@dataclass
class Samples:
    """One recorded run, one row per control tick (s, rad, rad/s, N m) and the accelerometer's own
    samples (``acc_tick``: the tick index each belongs to, ``acc_x_mps2``: the specific force along the
    body's x axis). ``wheels_up``: the robot was on a stand (bringup's spins)."""

    dt_s: float
    t_s: np.ndarray
    pitch_rad: np.ndarray
    pitch_rate_rps: np.ndarray
    enc_r_rad: np.ndarray
    enc_l_rad: np.ndarray
    tau_r_nm: np.ndarray
    tau_l_nm: np.ndarray
    acc_tick: np.ndarray
    acc_x_mps2: np.ndarray
    wheels_up: bool = False
    yaw_rate_rps: np.ndarray | None = None
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return self.n * self.dt_s


@dataclass
class Estimate:
    """One fitted quantity: value, 95 % interval half-width, the file's value (None: not in the file),
    and what it is when the data determine only a combination."""

    name: str
    value: float
    half95: float
    unit: str
    file_value: float | None = None
    combination: str = ""
    weak: str = ""  # non-empty: the excitation was too small; which manoeuvre would excite it
    key: str = ""  # the [robot] key it writes (empty: not a robot-file parameter)

    @property
    def low(self) -> float:
        return self.value - self.half95

    @property
    def high(self) -> float:
        return self.value + self.half95

    @property
    def rel95(self) -> float:
        return self.half95 / abs(self.value) if self.value else math.inf

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "key": self.key or None,
            "value": self.value,
            "low": self.low,
            "high": self.high,
            "unit": self.unit,
            "file": self.file_value,
            "combination": self.combination or None,
            "weak": self.weak or None,
        }


# --------------------------------------------------------------------------------------------------
# signal processing


def _lowpass(x: np.ndarray, fs_hz: float, fc_hz: float | None = None) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    fc_hz = CUTOFF_HZ if fc_hz is None else fc_hz
    sos = butter(4, fc_hz, fs=fs_hz, output="sos")
    return sosfiltfilt(sos, x)


def _deriv(x: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(x, dt)


def _applied(tau: np.ndarray, dt: float, lag_s: float) -> np.ndarray:
    """The torque acting at each tick: the command of a tick is held over the next period (half a
    period late on average) and the drive lags it by ``lag_s``; for the filtered signal a delay."""
    t = np.arange(len(tau)) * dt
    return np.interp(t - (0.5 * dt + lag_s), t, tau)


def _hac(jac: np.ndarray, res: np.ndarray, lags: int) -> np.ndarray:
    """Newey-West sum: S = sum_l w_l sum_t g_t g_(t-l)^T, g = J_t e_t, Bartlett weights."""
    g = jac * res[:, None]
    s = g.T @ g
    for lag in range(1, min(lags, len(g) - 1) + 1):
        w = 1.0 - lag / (lags + 1.0)
        c = g[lag:].T @ g[:-lag]
        s += w * (c + c.T)
    return s


def _lags(fs_rows_hz: float) -> int:
    return max(1, int(math.ceil(2.0 * fs_rows_hz / CUTOFF_HZ)))


@dataclass
class _Signals:
    """Filtered signals and derivatives of one run, at the fit's rows."""

    th: np.ndarray
    thd: np.ndarray
    thdd: np.ndarray
    w_r: np.ndarray  # relative wheel rates
    w_l: np.ndarray
    wdd_r: np.ndarray  # relative wheel accelerations
    wdd_l: np.ndarray
    sg_r: np.ndarray  # the Coulomb regressors: tanh(w / eps) of the lightly filtered rates, filtered
    sg_l: np.ndarray
    tau_r: np.ndarray
    tau_l: np.ndarray
    acc: np.ndarray | None  # specific force at the rows (None: no accelerometer at these rows)
    rows: np.ndarray  # the tick indices
    ww_light: np.ndarray  # the rolling rate (wheels + pitch) lightly filtered, at every tick
    fs_hz: float  # the tick rate


def _signals(s: Samples, lag_s: float, limit_nm: float) -> _Signals:
    dt = s.dt_s
    fs = 1.0 / dt
    if s.n * dt < 2.0 * TRIM_S + 2.0:
        raise IdentifyError(f"{s.source}: {s.n * dt:.1f} s of data: too short to fit (at least {2 * TRIM_S + 2:.0f} s)")
    lp = lambda x: _lowpass(np.asarray(x, dtype=float), fs)  # noqa: E731
    # the pitch for the fit: the gyro's integral, its drift and offset taken from the IMU's pitch
    # below PITCH_BLEND_HZ (the controller answers the pitch's own noise with torque, so that noise
    # in the regressors would correlate with the wheels' acceleration and bias the fit)
    pitch = np.asarray(s.pitch_rad, dtype=float)
    th_g = np.cumsum(np.asarray(s.pitch_rate_rps, dtype=float)) * dt
    th = lp(th_g + _lowpass(pitch - th_g, fs, PITCH_BLEND_HZ))
    thd = lp(s.pitch_rate_rps)
    thdd = _deriv(thd, dt)
    pr, pl = lp(s.enc_r_rad), lp(s.enc_l_rad)
    w_r, w_l = _deriv(pr, dt), _deriv(pl, dt)
    wdd_r, wdd_l = _deriv(w_r, dt), _deriv(w_l, dt)
    # filter the nonlinear regressor, not its argument (COULOMB_RATE_CUTOFF_HZ)
    light = lambda x: _lowpass(np.asarray(x, dtype=float), fs, COULOMB_RATE_CUTOFF_HZ)  # noqa: E731
    fw_r, fw_l = _deriv(light(s.enc_r_rad), dt), _deriv(light(s.enc_l_rad), dt)
    sg_r, sg_l = lp(np.tanh(fw_r / COULOMB_EPS_RADPS)), lp(np.tanh(fw_l / COULOMB_EPS_RADPS))
    # the rolling rate at that cutoff, every tick: the rolling resistance's tanh(r ww / eps) is formed
    # from it once r is known (fit_ground), then filtered
    ww_light = 0.5 * (fw_r + fw_l) + light(s.pitch_rate_rps)
    tr = lp(_applied(np.asarray(s.tau_r_nm, dtype=float), dt, lag_s))
    tl = lp(_applied(np.asarray(s.tau_l_nm, dtype=float), dt, lag_s))
    # rows: every ROW_EVERY-th tick away from the ends, not where a command was at its limit
    trim = int(round(TRIM_S / dt))
    sat = (np.abs(s.tau_r_nm) > 0.95 * limit_nm) | (np.abs(s.tau_l_nm) > 0.95 * limit_nm)
    near_sat = np.convolve(sat.astype(float), np.ones(2 * trim + 1), mode="same") > 0
    acc = None
    if len(s.acc_tick) >= 10:
        ak = np.asarray(s.acc_tick, dtype=int)
        step = int(np.median(np.diff(ak))) if len(ak) > 1 else ROW_EVERY
        fa = _lowpass(np.asarray(s.acc_x_mps2, dtype=float), fs / max(1, step))
        ok = (ak >= trim) & (ak < s.n - trim)
        rows = ak[ok]
        acc = fa[ok]
        keep = ~near_sat[rows]
        rows, acc = rows[keep], acc[keep]
    else:
        rows = np.arange(trim, s.n - trim, ROW_EVERY)
        rows = rows[~near_sat[rows]]
    pick = lambda x: x[rows]  # noqa: E731
    return _Signals(
        pick(th),
        pick(thd),
        pick(thdd),
        pick(w_r),
        pick(w_l),
        pick(wdd_r),
        pick(wdd_l),
        pick(sg_r),
        pick(sg_l),
        pick(tr),
        pick(tl),
        acc,
        rows,
        ww_light,
        fs,
    )


# --------------------------------------------------------------------------------------------------
# wheels up


@dataclass
class WheelFit:
    """Per wheel (index 0 right, 1 left): J/k, b/k, Tc/k (kg m^2, N m s/rad, N m, in commanded-torque
    units), their covariance, the residual RMS (N m) and the peak wheel rate (rad/s)."""

    j_over_k: tuple[float, float]
    b_over_k: tuple[float, float]
    tc_over_k: tuple[float, float]
    cov: tuple[np.ndarray, np.ndarray]
    residual_nm: tuple[float, float]
    peak_rate_rps: tuple[float, float]
    rows: int


def fit_wheels(runs: list[Samples], lag_s: float = 0.002, limit_nm: float = 12.0) -> WheelFit:
    """Fit each wheel's J/k, b/k and Tc/k from wheels-up runs (the wheel free, the body held)."""
    blocks: list[list[tuple[np.ndarray, np.ndarray]]] = [[], []]
    peak = [0.0, 0.0]
    for s in runs:
        sig = _signals(s, lag_s, limit_nm)
        # away from the torque steps: there the filtered step and the drive's lag differ most
        away = int(round(STEP_GUARD_S / s.dt_s))
        for side, (w, wdd, sg, tau, raw) in enumerate(
            (
                (sig.w_r, sig.wdd_r, sig.sg_r, sig.tau_r, s.tau_r_nm),
                (sig.w_l, sig.wdd_l, sig.sg_l, sig.tau_l, s.tau_l_nm),
            )
        ):
            jump = np.abs(np.diff(np.asarray(raw, dtype=float), prepend=raw[0])) > 1e-6
            near = np.convolve(jump.astype(float), np.ones(2 * away + 1), mode="same")[sig.rows] > 0
            ok = ~near
            x = np.column_stack([wdd + sig.thdd, w, sg])[ok]
            blocks[side].append((x, tau[ok]))
            peak[side] = max(peak[side], float(np.max(np.abs(w))) if len(w) else 0.0)
    out_p, out_c, out_r = [], [], []
    fs_rows = 1.0 / (runs[0].dt_s * ROW_EVERY)
    for side in (0, 1):
        x = np.vstack([b[0] for b in blocks[side]])
        y = np.concatenate([b[1] for b in blocks[side]])
        name = "right" if side == 0 else "left"
        if peak[side] < 2.0 or np.std(x[:, 0]) < 1.0:
            raise IdentifyError(
                f"wheels-up log: the {name} wheel hardly turned (peak {peak[side]:.2f} rad/s): "
                "no spin excitation (record it with twip bringup --identify)"
            )
        p, *_ = np.linalg.lstsq(x, y, rcond=None)
        e = y - x @ p
        xtx_inv = np.linalg.inv(x.T @ x)
        cov = xtx_inv @ _hac(x, e, _lags(fs_rows)) @ xtx_inv
        out_p.append(p)
        out_c.append(cov)
        out_r.append(float(np.sqrt(np.mean(e * e))))
    return WheelFit(
        (float(out_p[0][0]), float(out_p[1][0])),
        (float(out_p[0][1]), float(out_p[1][1])),
        (float(out_p[0][2]), float(out_p[1][2])),
        (out_c[0], out_c[1]),
        (out_r[0], out_r[1]),
        (peak[0], peak[1]),
        sum(len(b[1]) for bl in blocks for b in bl),
    )


# --------------------------------------------------------------------------------------------------
# on the ground

#: the ground fit's parameters, in order
GROUND_PARAMS = ("r", "p_mbl", "p_m22", "p_a", "p_crr", "c_theta", "c_x", "c_acc", "p_b", "p_tc")


@dataclass
class GroundFit:
    """The ground fit: parameters in commanded-torque units of the right drive (GROUND_PARAMS), their
    covariance, the residual RMS per row block, and excitation figures."""

    p: dict
    cov: np.ndarray
    names: tuple[str, ...]
    residual: dict
    excitation: dict
    rows: int

    def var(self, name: str) -> float:
        i = self.names.index(name)
        return float(self.cov[i, i])

    def covar(self, a: str, b: str) -> float:
        return float(self.cov[self.names.index(a), self.names.index(b)])


def fit_ground(
    runs: list[Samples],
    mass_kg: float,
    g_mps2: float,
    imu_height_m: float,
    wheels: WheelFit | None,
    r_guess_m: float,
    lag_s: float = 0.002,
    limit_nm: float = 12.0,
) -> GroundFit:
    """Fit the pitch row, the forward row and the accelerometer (docs/identify.md) over balancing runs.

    Unknowns (commanded-torque units of the right drive): r, P_mbl = mB l / k_R, P_m22 = (I2 + mB l^2) / k_R,
    P_a = (Mt r^2 + 2 J) / k_R, P_crr = Crr / k_R, three constants (the pitch offset of each row), and,
    without a wheels-up fit, b / k and Tc / k (then both wheels alike)."""
    kappa = 1.0
    fr = fl = None
    if wheels is not None:
        kappa = wheels.j_over_k[0] / wheels.j_over_k[1]  # k_L / k_R (the wheels alike)

        def fric(side: int, w: np.ndarray, sg: np.ndarray) -> np.ndarray:
            ratio = 1.0 if side == 0 else kappa  # k_side / k_R
            return ratio * (wheels.b_over_k[side] * w + wheels.tc_over_k[side] * sg)

        fr, fl = fric, fric
    names = GROUND_PARAMS if wheels is None else GROUND_PARAMS[:-2]
    sigs = [_signals(s, lag_s, limit_nm) for s in runs]
    for s, sig in zip(runs, sigs):
        if sig.acc is None:
            raise IdentifyError(f"{s.source}: no accelerometer frames (ImuAccel): the wheel radius needs them")
    th = np.concatenate([q.th for q in sigs])
    thd = np.concatenate([q.thd for q in sigs])
    thdd = np.concatenate([q.thdd for q in sigs])
    w_r = np.concatenate([q.w_r for q in sigs])
    w_l = np.concatenate([q.w_l for q in sigs])
    sg_r = np.concatenate([q.sg_r for q in sigs])
    sg_l = np.concatenate([q.sg_l for q in sigs])
    aw = 0.5 * (np.concatenate([q.wdd_r for q in sigs]) + np.concatenate([q.wdd_l for q in sigs])) + thdd
    ww = 0.5 * (w_r + w_l) + thd  # the wheels' rolling rate (flat ground: ths = theta)
    u = np.concatenate([q.tau_r for q in sigs]) + kappa * np.concatenate([q.tau_l for q in sigs])
    acc = np.concatenate([q.acc for q in sigs])
    s_, c_ = np.sin(th), np.cos(th)
    if fr is not None and fl is not None:
        fsum = fr(0, w_r, sg_r) + fl(1, w_l, sg_l)
    else:
        fsum = np.zeros_like(u)
    n = len(u)
    one, zero = np.ones(n), np.zeros(n)
    peak = float(np.max(np.abs(r_guess_m * ww))) if n else 0.0
    if peak < MIN_SPEED_MPS or float(np.std(aw)) * r_guess_m < MIN_ACCEL_MPS2:
        src = ", ".join(s.source for s in runs)
        raise IdentifyError(
            f"{src}: no excitation: the robot stood still (peak speed {peak:.3f} m/s): the body, wheel radius and "
            "torque scale need the ground manoeuvres (twip identify --plan stand and --plan floor)"
        )
    lags = _lags(1.0 / (runs[0].dt_s * ROW_EVERY))
    # 1. the wheel radius from the accelerometer: f_x + g sin(theta) - h theta'' = r cos(theta) a_w + c
    xa = np.column_stack([c_ * aw, one])
    ya = acc - imu_height_m * thdd + g_mps2 * s_
    pa_, *_ = np.linalg.lstsq(xa, ya, rcond=None)
    ea = ya - xa @ pa_
    ia = np.linalg.inv(xa.T @ xa)
    cov_a = ia @ _hac(xa, ea, lags) @ ia
    r, vr = float(pa_[0]), float(cov_a[0, 0])

    # 2. the pitch and forward rows, linear with r known
    def stage2(rr: float):
        # sign of the rolling speed: tanh of the lightly filtered speed, then filtered like the rest
        nrr = (
            mass_kg
            * g_mps2
            * np.concatenate([_lowpass(np.tanh(rr * q.ww_light / ROLLING_EPS_MPS), q.fs_hz)[q.rows] for q in sigs])
        )
        xt = [rr * c_ * aw - g_mps2 * s_, thdd, zero, zero, one, zero]
        xx = [rr * (c_ * thdd - s_ * thd * thd), zero, aw, rr * nrr, zero, one]
        yt, yx = -u + fsum, u - fsum
        if wheels is None:
            dfb = w_r + w_l
            dftc = sg_r + sg_l
            xt += [-dfb, -dftc]
            xx += [dfb, dftc]
        xt_, xx_ = np.column_stack(xt), np.column_stack(xx)
        wts = [1.0, 1.0]
        for _ in range(2):  # weights: 1 / each row's residual RMS
            xs = np.vstack([wts[0] * xt_, wts[1] * xx_])
            ys = np.concatenate([wts[0] * yt, wts[1] * yx])
            q, *_ = np.linalg.lstsq(xs, ys, rcond=None)
            et, ex = yt - xt_ @ q, yx - xx_ @ q
            wts = [
                1.0 / max(1e-12, float(np.sqrt(np.mean(et * et)))),
                1.0 / max(1e-12, float(np.sqrt(np.mean(ex * ex)))),
            ]
        return q, (xt_, xx_), (et, ex), wts

    q, (xt_, xx_), (et, ex), wts = stage2(r)
    xs = np.vstack([wts[0] * xt_, wts[1] * xx_])
    inv = np.linalg.inv(xs.T @ xs)
    cov_q = inv @ (_hac(wts[0] * xt_, wts[0] * et, lags) + _hac(wts[1] * xx_, wts[1] * ex, lags)) @ inv
    dr = 1e-4 * r
    gq = (stage2(r + dr)[0] - stage2(r - dr)[0]) / (2.0 * dr)  # how the rest moves with r
    m = len(q)
    cov = np.zeros((m + 2, m + 2))
    # order: r, p_mbl, p_m22, p_a, p_crr, c_theta, c_x, c_acc, (p_b, p_tc)
    idx = [1, 2, 3, 4, 5, 6] + ([8, 9] if wheels is None else [])
    cov[0, 0] = vr
    cov[7, 7] = float(cov_a[1, 1])
    cov[0, 7] = cov[7, 0] = float(cov_a[0, 1])
    for i, a_ in enumerate(idx):
        cov[0, a_] = cov[a_, 0] = gq[i] * vr
        cov[7, a_] = cov[a_, 7] = gq[i] * float(cov_a[0, 1])
        for j, b_ in enumerate(idx):
            cov[a_, b_] = cov_q[i, j] + gq[i] * gq[j] * vr
    vals = [r, q[0], q[1], q[2], q[3], q[4], q[5], float(pa_[1])] + ([q[6], q[7]] if wheels is None else [])
    p = np.asarray(vals, dtype=float)
    es = (et, ex, ea)
    exc = {
        "pitch_rms_rad": float(np.std(th)),
        "pitch_accel_rms_radps2": float(np.std(thdd)),
        "accel_rms_mps2": float(np.std(r_guess_m * aw)),
        "speed_peak_mps": float(np.max(np.abs(r_guess_m * ww))),
        "moving_fraction": float(np.mean(np.abs(r_guess_m * ww) > 0.05)),
    }
    res = {
        "pitch_row_nm": float(np.sqrt(np.mean(es[0] ** 2))),
        "forward_row_nm": float(np.sqrt(np.mean(es[1] ** 2))),
        "accelerometer_mps2": float(np.sqrt(np.mean(es[2] ** 2))),
    }
    return GroundFit(dict(zip(names, (float(v) for v in p))), cov, names, res, exc, n)


# --------------------------------------------------------------------------------------------------
# the whole identification


@dataclass
class Identification:
    """The result: the estimates in print order, the residuals, the flags and the fits."""

    estimates: list[Estimate]
    residual: dict
    flags: list[str] = field(default_factory=list)
    wheels: WheelFit | None = None
    ground: GroundFit | None = None
    robot: dict = field(default_factory=dict)  # the [robot] table to write

    def get(self, name: str) -> Estimate:
        for e in self.estimates:
            if e.name == name:
                return e
        raise KeyError(name)

    def as_dict(self) -> dict:
        return {
            "estimates": [e.as_dict() for e in self.estimates],
            "residual": self.residual,
            "flags": self.flags,
            "robot": self.robot,
        }


def _ratio_var(a: float, va: float, b: float, vb: float, cab: float) -> float:
    """Variance of a / b (first order)."""
    q = a / b
    return q * q * (va / (a * a) + vb / (b * b) - 2.0 * cab / (a * b))


def identify(
    ground_runs: list[Samples],
    wheel_runs: list[Samples],
    robot: dict,
    mass_kg: float | None = None,
    imu_height_m: float = 0.10,
    lag_s: float = 0.002,
    limit_nm: float = 12.0,
) -> Identification:
    """Fit everything the runs determine. ``robot``: the file's [robot] table over the defaults (all
    of ``hal.robotfile.ROBOT_KEYS``); ``mass_kg``: the total mass on the scale (None: the file's
    m_body_kg + 2 m_wheel_kg)."""
    mb_file, mw = robot["m_body_kg"], robot["m_wheel_kg"]
    g = robot["g_mps2"]
    mt = float(mass_kg) if mass_kg is not None else mb_file + 2.0 * mw
    if not ground_runs and not wheel_runs:
        raise IdentifyError("no runs to fit")
    est: list[Estimate] = []
    flags: list[str] = []
    residual: dict = {}
    wf = fit_wheels(wheel_runs, lag_s, limit_nm) if wheel_runs else None
    if wf is not None:
        residual["wheels_up_nm"] = list(wf.residual_nm)
    if not ground_runs:
        # wheels up alone: J/k, b/k, Tc/k per wheel are what it determines
        for side, nm in ((0, "R"), (1, "L")):
            sd = np.sqrt(np.diag(wf.cov[side]))  # type: ignore[union-attr]
            for i, (lab, val, unit) in enumerate(
                (
                    ("J/k", wf.j_over_k[side], "kg m^2"),  # type: ignore[union-attr]
                    ("b/k", wf.b_over_k[side], "N m s/rad"),  # type: ignore[union-attr]
                    ("Tc/k", wf.tc_over_k[side], "N m"),  # type: ignore[union-attr]
                )
            ):
                est.append(
                    Estimate(
                        f"{lab}_{nm}",
                        val,
                        Z95 * float(sd[i]),
                        unit,
                        combination="over the torque scale k (a ground run with the scale's mass separates k)",
                    )
                )
        flags.append(
            "no ground run: body, wheel radius and torque scale not fitted (record --plan stand and --plan floor)"
        )
        return Identification(est, residual, flags, wf, None, {})
    gf = fit_ground(ground_runs, mt, g, imu_height_m, wf, robot["r_wheel_m"], lag_s, limit_nm)
    residual.update(gf.residual)
    p = gf.p
    r, vr = p["r"], gf.var("r")
    pm, p22, pa = p["p_mbl"], p["p_m22"], p["p_a"]
    # torque scale of the right drive: k_R = Mt r^2 / (P_a - 2 J/k_R)
    if wf is not None:
        jk, vjk = wf.j_over_k[0], float(wf.cov[0][0, 0])
        kappa = wf.j_over_k[0] / wf.j_over_k[1]
    else:
        jk, vjk = robot["j_wheel_kgm2"], 0.0
        kappa = 1.0
    den = pa - 2.0 * jk
    k_r = mt * r * r / den
    # first-order variance of k_R from r, P_a (covariance) and J/k (independent)
    dk_dr = 2.0 * mt * r / den
    dk_da = -k_r / den
    dk_dj = 2.0 * k_r / den
    v_kr = dk_dr**2 * vr + dk_da**2 * gf.var("p_a") + 2 * dk_dr * dk_da * gf.covar("r", "p_a") + dk_dj**2 * vjk
    k_l = kappa * k_r
    mbl = k_r * pm
    m22 = k_r * p22
    # variances of products k_R * P (k_R's dependence on r, P_a is kept, P's covariance with them too)
    names = gf.names

    def grad_k() -> np.ndarray:
        gk = np.zeros(len(names))
        gk[names.index("r")] = dk_dr
        gk[names.index("p_a")] = dk_da
        return gk

    def var_product(pname: str) -> float:
        gv = grad_k() * p[pname]
        gv[names.index(pname)] += k_r
        return float(gv @ gf.cov @ gv) + (dk_dj * p[pname]) ** 2 * vjk

    v_mbl, v_m22 = var_product("p_mbl"), var_product("p_m22")
    mb = mt - 2.0 * mw
    l_com = mbl / mb
    i2 = m22 - mbl * mbl / mb
    # I2 = m22 - mbl^2 / mB: gradient through m22 and mbl (their covariance via the shared k_R)
    gv22 = grad_k() * p["p_m22"]
    gv22[names.index("p_m22")] += k_r
    gvm = grad_k() * p["p_mbl"]
    gvm[names.index("p_mbl")] += k_r
    gi2 = gv22 - 2.0 * mbl / mb * gvm
    v_i2 = float(gi2 @ gf.cov @ gi2) + (dk_dj * (p["p_m22"] - 2.0 * mbl / mb * p["p_mbl"])) ** 2 * vjk
    file_mbl = mb_file * robot["l_com_m"]
    file_m22 = robot["i2_kgm2"] + mb_file * robot["l_com_m"] ** 2
    sep = "with the scale's total mass and the file's wheel mass"
    est += [
        Estimate("wheel radius r", r, Z95 * math.sqrt(vr), "m", robot["r_wheel_m"], key="r_wheel_m"),
        Estimate(
            "body mass mB",
            mb,
            0.0,
            "kg",
            mb_file,
            combination="the scale's total mass - 2 wheel masses (not fitted)",
            key="m_body_kg",
        ),
        Estimate("mB l", mbl, Z95 * math.sqrt(v_mbl), "kg m", file_mbl),
        Estimate(
            "COM height l",
            l_com,
            Z95 * math.sqrt(v_mbl) / mb,
            "m",
            robot["l_com_m"],
            combination=f"mB l / mB, {sep}",
            key="l_com_m",
        ),
        Estimate("pitch inertia about the axle I2 + mB l^2", m22, Z95 * math.sqrt(v_m22), "kg m^2", file_m22),
        Estimate(
            "pitch inertia about the COM I2",
            i2,
            Z95 * math.sqrt(max(v_i2, 0.0)),
            "kg m^2",
            robot["i2_kgm2"],
            combination=f"the axle's minus mB l^2, {sep}",
            key="i2_kgm2",
        ),
        Estimate("torque scale k_R", k_r, Z95 * math.sqrt(v_kr), "", 1.0, combination="from the scale's total mass"),
        Estimate(
            "torque scale k_L",
            k_l,
            Z95 * math.sqrt(v_kr) * kappa,
            "",
            1.0,
            combination="from the scale's total mass and the wheels' J alike"
            if wf
            else "assumed equal to k_R (no wheels-up run)",
        ),
    ]
    if wf is not None:
        jv = k_r * jk
        est.append(
            Estimate(
                "wheel spin inertia J",
                jv,
                Z95 * math.sqrt(k_r**2 * vjk + jk**2 * v_kr),
                "kg m^2",
                robot["j_wheel_kgm2"],
                combination="wheel and rotor, both wheels alike",
                key="j_wheel_kgm2",
            )
        )
        # b = k (b/k), Tc = k (Tc/k): the torque scale's variance counts as much as the wheel fit's
        # (k_L = kappa k_R, kappa = (J/k_R) / (J/k_L) from the two wheel fits); the right wheel's b/k
        # and Tc/k covary with its J/k, which k_R depends on
        cw_r, cw_l = wf.cov
        v_kappa = kappa**2 * (vjk / jk**2 + float(cw_l[0, 0]) / wf.j_over_k[1] ** 2)
        v_kl = kappa**2 * v_kr + k_r**2 * v_kappa
        for side, nm, ks, vks in ((0, "R", k_r, v_kr), (1, "L", k_l, v_kl)):
            cw = wf.cov[side]
            for i, label, unit, val in (
                (1, "axle viscous b", "N m s/rad", wf.b_over_k[side]),
                (2, "axle Coulomb Tc", "N m", wf.tc_over_k[side]),
            ):
                c_kv = dk_dj * float(cw[0, i]) if side == 0 else 0.0  # cov(k_R, b/k_R) through J/k_R
                var = ks**2 * float(cw[i, i]) + val**2 * vks + 2.0 * ks * val * c_kv
                est.append(Estimate(f"{label}_{nm}", ks * val, Z95 * math.sqrt(max(var, 0.0)), unit))
    else:
        flags.append(
            "J, b, Tc: no wheels-up run (twip bringup --identify): the file's J used, friction fitted on the ground"
        )
        est.append(Estimate("axle viscous b", k_r * p["p_b"], Z95 * math.sqrt(var_product("p_b")), "N m s/rad"))
        est.append(Estimate("axle Coulomb Tc", k_r * p["p_tc"], Z95 * math.sqrt(var_product("p_tc")), "N m"))
    # k_R P_crr: k_R's variance (through r, P_a and J/k) counted as for mB l
    est.append(Estimate("rolling resistance Crr", k_r * p["p_crr"], Z95 * math.sqrt(var_product("p_crr")), ""))
    # the pitch row's constant: mB l g (bias - beta) / k_R: the COM's forward offset with the IMU's pitch bias
    lean = -p["c_theta"] / (pm * g)
    est.append(
        Estimate(
            "COM forward offset - IMU pitch bias",
            lean,
            Z95 * math.sqrt(gf.var("c_theta")) / (pm * g),
            "rad",
            combination="not separable from the IMU's level error (level the IMU on a known plane to split them)",
        )
    )
    # excitation flags
    ex = gf.excitation
    if ex["pitch_accel_rms_radps2"] < 0.05:
        flags.append(
            "pitch inertia: pitch acceleration too small (record --plan stand: quick speed reversals in place)"
        )
        for e in est:
            if "pitch inertia" in e.name:
                e.weak = "record --plan stand"
    if ex["accel_rms_mps2"] < 0.05 or ex["speed_peak_mps"] < 0.1:
        flags.append("wheel radius, torque scale: forward acceleration too small (record --plan floor: speed steps)")
        for e in est:
            if e.key == "r_wheel_m" or e.name.startswith("torque scale"):
                e.weak = "record --plan floor"
    if ex["moving_fraction"] < 0.2:
        flags.append("rolling resistance: the robot hardly drove (record --plan floor)")
        est[-2].weak = "record --plan floor"
    for nm, kv in (("R", k_r), ("L", k_l)):
        if abs(kv - 1.0) > 0.02:
            flags.append(
                f"torque scale k_{nm} = {kv:.3f}: the {nm} drive applies {100 * (kv - 1):+.1f} % of its command: "
                "check its gear / torque constant (not a [robot] key)"
            )
    for e in est:
        if e.half95 > 0 and e.rel95 > 0.25 and not e.weak and e.unit != "rad" and "resistance" not in e.name:
            e.weak = "interval above 25 %: longer or larger excitation"
    out_robot = dict(robot)
    out_robot["r_wheel_m"] = r
    out_robot["m_body_kg"] = mb
    out_robot["l_com_m"] = l_com
    out_robot["i2_kgm2"] = i2
    if wf is not None:
        out_robot["j_wheel_kgm2"] = k_r * jk
    return Identification(est, residual, flags, wf, gf, out_robot)
