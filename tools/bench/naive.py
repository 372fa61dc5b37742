"""The naive reference tick (:class:`NaiveTick`): the same tick done the obvious way, the same
FirmwareLoop code with every compiled codec swapped for cantools ``decode_message`` /
``encode_message`` (:class:`CantoolsCodec`: a new ``can.Message`` per sent frame) and numpy arrays
for M, C, G, B and B~ built every tick with ``np.linalg.solve`` / ``inv`` / ``pinv``."""

from __future__ import annotations

import math
from typing import Any

import can
import numpy as np

from firmware_py.compensation import ConventionalCompensation, ModulatedCompensation
from firmware_py.observer import AuxNdob
from firmware_py.params import RobotParams
from hal.codec import MessageCodec
from hal.devices import MotorDriver
from hal.protocol import DriveMode

from .common import MODE
from .replay import FastTick, Recording


class NumpyAuxNdob:
    """``firmware_py.observer.AuxNdob``'s math with numpy: M(theta), C(q, q'), G, B and Y = y M(0) as
    arrays built on every update, L w = Y M^-1 w via ``np.linalg.solve``."""

    def __init__(self, robot: RobotParams, bandwidth_radps: float, dt_s: float) -> None:
        p = robot
        self.r, self.d = p.r_wheel_m, p.d_track_m
        self.mBl = p.m_body_kg * p.l_com_m
        self.m11 = p.m_body_kg + 2.0 * p.m_wheel_kg + 2.0 * p.j_wheel_kgm2 / p.r_wheel_m**2
        self.m22 = p.m_body_kg * p.l_com_m**2 + p.i2_kgm2
        self.m33_0 = (
            p.i3_kgm2 + 2.0 * p.k_wheel_kgm2 + 0.5 * p.d_track_m**2 * (p.m_wheel_kg + p.j_wheel_kgm2 / p.r_wheel_m**2)
        )
        self.dd = p.i3_kgm2 - p.i1_kgm2 - p.m_body_kg * p.l_com_m**2
        self.mBgl = p.m_body_kg * p.g_mps2 * p.l_com_m
        self.y = bandwidth_radps
        self.dt = dt_s
        self.reset()

    def reset(self) -> None:
        self.z = np.zeros(3)
        self.d1 = self.d2 = self.d3 = 0.0
        self.primed = False

    def update(self, theta, xd, thd, psid, tau_r, tau_l) -> None:
        s, c = math.sin(theta), math.cos(theta)
        mBl, dd = self.mBl, self.dd
        qd = np.array([xd, thd, psid])
        M0 = np.array([[self.m11, mBl, 0.0], [mBl, self.m22, 0.0], [0.0, 0.0, self.m33_0]])
        Y = self.y * M0
        p = Y @ qd
        if not self.primed:
            self.z = -p
            self.primed = True
        M = np.array([[self.m11, mBl * c, 0.0], [mBl * c, self.m22, 0.0], [0.0, 0.0, self.m33_0 - dd * s * s]])
        C = np.array(
            [
                [0.0, -mBl * s * thd, -mBl * s * psid],
                [0.0, 0.0, dd * s * c * psid],
                [mBl * s * psid, -2.0 * dd * s * c * psid, 0.0],
            ]
        )
        G = np.array([0.0, -self.mBgl * s, 0.0])
        B = np.array([[1.0 / self.r, 1.0 / self.r], [-1.0, -1.0], [self.d / (2 * self.r), -self.d / (2 * self.r)]])
        tau = np.array([tau_r, tau_l])
        w = C @ qd + G - B @ tau - p - self.z
        self.z = self.z + self.dt * (Y @ np.linalg.solve(M, w))
        D = self.z + p
        self.d1, self.d2, self.d3 = float(D[0]), float(D[1]), float(D[2])


class NumpyModulatedCompensation(ModulatedCompensation):
    """-B~^-1 D^ with B~ built and inverted (``np.linalg.inv``) on every update."""

    def __init__(self, robot: RobotParams, *a) -> None:
        super().__init__(robot, *a)
        self.d_track = robot.d_track_m

    def update(self, d1, d2, d3, standing=False) -> None:
        r, d = self.r, self.d_track
        k = self.d2_gain  # the pitch row's low-pass of the lean reference (docs/model.md 7.6)
        if k > 0.0:
            if not standing:
                d2 = self.d2_slow + k * (d2 - self.d2_slow)
            self.d2_slow = d2
        Bt = np.array([[1.0 / r, 1.0 / r, 0.0], [-1.0, -1.0, 1.0], [d / (2 * r), -d / (2 * r), 0.0]])
        u = -(np.linalg.inv(Bt) @ np.array([d1, d2, d3]))
        self.tau_r, self.tau_l = float(u[0]), float(u[1])
        arg = float(u[2]) * self.inv_mbgl
        sm = self.sin_max
        if arg > sm:
            arg = sm
            self.clamp_count += 1
        elif arg < -sm:
            arg = -sm
            self.clamp_count += 1
        self.theta_ref_target = math.asin(arg)
        self.theta_ref = self.limiter.update(self.theta_ref_target)


class NumpyConventionalCompensation(ConventionalCompensation):
    """tau_c = -B+ D^ with B built and pseudo-inverted (``np.linalg.pinv``) on every update."""

    def __init__(self, robot: RobotParams) -> None:
        super().__init__(robot)
        self.r, self.d = robot.r_wheel_m, robot.d_track_m

    def update(self, d1, d2, d3) -> None:
        r, d = self.r, self.d
        B = np.array([[1.0 / r, 1.0 / r], [-1.0, -1.0], [d / (2 * r), -d / (2 * r)]])
        u = -(np.linalg.pinv(B) @ np.array([d1, d2, d3]))
        self.tau_r, self.tau_l = float(u[0]), float(u[1])


_MODE_OFF, _MODE_TORQUE = int(DriveMode.OFF), int(DriveMode.TORQUE)


class CantoolsCodec:
    """A stand-in for a compiled :class:`hal.codec.MessageCodec` that does every call the obvious
    way: ``decode`` is cantools ``decode_message`` into a dict (then the values in signal order, as
    the callers unpack them), ``encode`` is ``encode_message`` from a dict into a new
    ``can.Message``."""

    def __init__(self, db: Any, name: str) -> None:
        m = db.get_message_by_name(name)
        self.db = db
        self.name = name
        self.frame_id = m.frame_id
        self.signal_names = tuple(s.name for s in m.signals)
        self.is_extended_id = bool(m.is_extended_frame)

    def require_fields(self, *names: str) -> None:
        MessageCodec.require_fields(self, *names)

    def encode(self, *values):
        data = self.db.encode_message(self.frame_id, dict(zip(self.signal_names, values)))
        return can.Message(arbitration_id=self.frame_id, is_extended_id=self.is_extended_id, data=data)

    def encode_into(self, buf, *values) -> None:
        buf[:8] = self.db.encode_message(self.frame_id, dict(zip(self.signal_names, values)))

    def decode(self, data):
        d = self.db.decode_message(self.frame_id, data, decode_choices=False)
        return [d[n] for n in self.signal_names]

    def __repr__(self) -> str:
        return f"<CantoolsCodec {self.name}>"


class _NaiveMotorDriver(MotorDriver):
    """MotorDriver whose command is a new cantools-encoded message (same fields, same E2E)."""

    __slots__ = ()

    def command(self, torque_nm: float, tick: int, enabled: bool, arm: bool = False):
        if enabled:
            msg = self.cmd.encode(0, 0, _MODE_TORQUE, torque_nm, tick & 0xFFFF)
        else:
            msg = self.cmd.encode(0, 0, _MODE_OFF, 0.0, tick & 0xFFFF)
        self.protector.protect(msg.data)
        return msg


def _slot_names(obj: Any) -> list:
    names = []
    for cls in type(obj).__mro__:
        sl = cls.__dict__.get("__slots__", ())
        names += [sl] if isinstance(sl, str) else list(sl)
    if hasattr(obj, "__dict__"):
        names += list(vars(obj))
    return names


def _swap_codecs(obj: Any, db: Any) -> int:
    """Replace every compiled codec held by ``obj`` with a :class:`CantoolsCodec`; the count."""
    n = 0
    for name in _slot_names(obj):
        v = getattr(obj, name, None)
        if isinstance(v, MessageCodec):
            setattr(obj, name, CantoolsCodec(db, v.name))
            n += 1
    return n


class NaiveTick(FastTick):
    """The same tick done the obvious way, same code paths and math: ``FirmwareLoop``'s methods
    and devices, with every compiled codec swapped for cantools (:class:`CantoolsCodec`: a dict
    and, when sending, a new ``can.Message`` per frame) and the controller's observer and
    compensation swapped for numpy versions building M, C, G, B and B~ as arrays every tick
    (``np.linalg.solve`` / ``inv`` / ``pinv``)."""

    def __init__(
        self,
        recording: Recording | None,
        mode: str = MODE,
        rate_hz: float = 500.0,
        status_every: int = 5,
        bus: Any = None,
        db: Any = None,
    ) -> None:
        super().__init__(recording, mode, rate_hz, status_every, bus)
        from hal.dbc import load_database

        db = db or load_database()
        lp = self.loop
        swapped = _swap_codecs(lp, db)
        for dev in (lp.drv_r, lp.drv_l):
            dev.__class__ = _NaiveMotorDriver
        for dev in (lp.drv_r, lp.drv_l, lp.imu, lp.host):
            swapped += _swap_codecs(dev, db)
        self.swapped = swapped
        c = lp.ctrl
        p, robot = c.params, c.robot
        if isinstance(c.observer, AuxNdob):
            c.observer = NumpyAuxNdob(robot, p.observer_bandwidth_radps, p.dt_s)
        c.modulated = NumpyModulatedCompensation(
            robot, p.theta_ref_limit_rad, p.theta_ref_rate_limit_rps, p.dt_s, p.theta_ref_pitch_row_tau_s
        )
        c.conventional = NumpyConventionalCompensation(robot)
        c.reset()
