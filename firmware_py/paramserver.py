"""Live tuning, the firmware's side: ParamReq frames in, the rules, the change applied, ParamAns out.

Two halves, so that no request can delay the control tick:

- :meth:`ParamServer.take` runs inside the tick's collect (``FirmwareLoop.take``): it copies the
  frame's 8 bytes into a slot of a preallocated ring (slice assignment, nothing created) or, the
  ring full, drops it and counts it (``FwParams_Dropped``). Nothing is decoded there.
- :meth:`ParamServer.serve` runs between ticks (``FirmwareLoop.run``, after ``step`` returned and
  the tick's torques were sent; in real time only while more than half a period is left before the
  next deadline): at most one request per tick, in the order they came, so at 500 Hz at most 500
  requests/s are answered. The E2E check (``hal.e2e``: only a VALID frame is acted on, anything
  else is answered E2E_REJECTED), then the rules, then the change, then one ParamAns, so the
  record holds every change and every refusal.

The rules (docs/tune.md "Rules in the firmware"; the change classes of ``firmware_py/tuning.py``):
restart-class parameters are refused (RESTART_REQUIRED), safety-class ones while BALANCING
(NOT_ALLOWED_IN_STATE); a value outside the table's range, not a whole number for an integer, or one
that breaks a cross-field check of the parameter class (filters below Nyquist, the observer's
bandwidth, the drives' torque limit) is OUT_OF_RANGE; while BALANCING a gain or limit moves by at
most ``hal.param_table.max_step`` per request (STEP_TOO_LARGE). BUSY is not used by this firmware.

Applied between ticks, bumplessly: the live objects are updated in place (the PIDs' gains, the
limiters' steps, the lean reference's bound, the torque limit, the supervisor's SafetyParams and
what it derived from them), integrators, filters and the observer keep their states, and
``controller.params`` follows (``dataclasses.replace``). A proportional gain whose loop has an
integrator (velocity, yaw) is changed with the classic bumpless transfer: the integrator absorbs
``(kp_old - kp_new) * error`` (within its clamp), so the loop's output does not step
(:data:`TRANSFER_BUMPLESS`; :data:`TRANSFER_PLAIN` and :data:`TRANSFER_RESET` exist to measure
against: the plain change, and the integrators reset as a firmware restart does).
"""

from __future__ import annotations

import math
import struct
from dataclasses import replace
from typing import Any

from hal.codec import CodecSet
from hal.e2e import VALID, E2EChecker, E2EProtector
from hal.param_table import PARAMS, TABLE_CRC, max_step
from hal.protocol_enums import ParamOp, ParamResult

from . import safety as S
from .params import ParamError
from .supervision import READY_FEEDBACK_S

__all__ = ["ParamServer", "TRANSFER_BUMPLESS", "TRANSFER_PLAIN", "TRANSFER_RESET", "RING_SLOTS", "CHANGES_KEPT"]

#: requests waiting between ticks at most (more in one tick are dropped and counted)
RING_SLOTS = 4
#: the changes status() lists (the last ones)
CHANGES_KEPT = 64
TRANSFER_BUMPLESS, TRANSFER_PLAIN, TRANSFER_RESET = "bumpless", "plain", "reset"
TRANSFERS = (TRANSFER_BUMPLESS, TRANSFER_PLAIN, TRANSFER_RESET)

_GET, _SET, _LIST = int(ParamOp.GET), int(ParamOp.SET), int(ParamOp.LIST)
_R = ParamResult
OK, APPLIED, OUT_OF_RANGE, NOT_ALLOWED, UNKNOWN, E2E_REJECTED, STEP_TOO_LARGE, RESTART, END = (
    int(_R.OK),
    int(_R.APPLIED),
    int(_R.OUT_OF_RANGE),
    int(_R.NOT_ALLOWED_IN_STATE),
    int(_R.UNKNOWN),
    int(_R.E2E_REJECTED),
    int(_R.STEP_TOO_LARGE),
    int(_R.RESTART_REQUIRED),
    int(_R.END_OF_LIST),
)
_F32 = struct.Struct("<f")


def _wire_value(v: float) -> float:
    """The shortest decimal that the float32 ``v`` stands for (8.7 sent arrives as 8.69999980...;
    8.7 is applied, and saved), so the value in force is what the requester typed."""
    raw = _F32.pack(v)
    for digits in range(6, 10):
        d = float(f"{v:.{digits}g}")
        if _F32.pack(d) == raw:
            return d
    return v


class ParamServer:
    """The parameter service of one :class:`firmware_py.loop.FirmwareLoop`."""

    __slots__ = (
        "loop",
        "ring",
        "n_in",
        "n_out",
        "checker",
        "req",
        "ans",
        "ans_tx",
        "fwp",
        "changes",
        "refused",
        "dropped",
        "handled",
        "results",
        "history",
        "transfer",
        "torque_ceiling_nm",
        "last_seq",
        "last_result",
    )

    def __init__(
        self,
        loop: Any,
        codecs: CodecSet,
        slots: int = RING_SLOTS,
        transfer: str = TRANSFER_BUMPLESS,
        torque_ceiling_nm: float | None = None,
    ) -> None:
        if transfer not in TRANSFERS:
            raise ValueError(f"transfer: must be one of {', '.join(TRANSFERS)}, got {transfer!r}")
        self.loop = loop
        self.ring = [bytearray(8) for _ in range(max(1, int(slots)))]
        self.n_in = 0  # frames taken into the ring, ever
        self.n_out = 0  # frames served from it
        self.req = codecs["ParamReq"]
        self.ans = codecs["ParamAns"]
        self.checker = E2EChecker(self.req)
        self.ans_tx = E2EProtector(self.ans)
        self.fwp = codecs["FwParams"]
        self.changes = 0
        self.refused = 0
        self.dropped = 0
        self.handled = 0
        self.results = [0] * len(ParamResult)  # answers per result
        #: the last CHANGES_KEPT changes: (id, old, new, tick)
        self.history: list[tuple[int, float, float, int]] = []
        self.transfer = transfer
        #: the drives' lowest torque limit (the robot file's drives.*.torque_limit_nm): the
        #: controller's torque_limit_nm may not be set above it
        self.torque_ceiling_nm = torque_ceiling_nm
        self.last_seq = -1
        self.last_result = -1

    # -- inside the tick: copy only ----------------------------------------------------------------
    def take(self, data: Any) -> None:
        """A received ParamReq payload (8 bytes: the loop checked the length): into the ring, or
        dropped and counted when the ring is full."""
        ring = self.ring
        n = self.n_in
        if n - self.n_out >= len(ring):
            self.dropped += 1
            return
        ring[n % len(ring)][:] = data
        self.n_in = n + 1

    @property
    def pending(self) -> int:
        return self.n_in - self.n_out

    # -- between ticks -----------------------------------------------------------------------------
    def serve(self, tick: int) -> bool:
        """Handle the oldest waiting request, if any: check, rules, apply, answer. True if one was."""
        if self.n_in == self.n_out:
            return False
        buf = self.ring[self.n_out % len(self.ring)]
        self.n_out += 1
        st = self.checker.check(buf)
        _crc, _alive, op, pid, seq, value = self.req.decode(buf)
        if st not in VALID:
            result, now = E2E_REJECTED, self._value(pid)
        elif op == _GET:
            result, now = (OK, self._value(pid)) if pid < len(PARAMS) else (UNKNOWN, 0.0)
        elif op == _LIST:
            result, now = (OK, self._value(pid)) if pid < len(PARAMS) else (END, float(len(PARAMS)))
        elif op == _SET:
            result, now = self._set(pid, value, tick)
        else:
            result, now = UNKNOWN, self._value(pid)
        self.handled += 1
        self.results[result] += 1
        if result == APPLIED:
            self.changes += 1
        elif result != OK and result != END:
            self.refused += 1
        self.last_seq, self.last_result = seq, result
        msg = self.ans.encode(0, 0, result, pid, seq, now)
        self.ans_tx.protect(msg.data)
        self.loop.bus.send(msg)
        return True

    def status_frame(self) -> Any:
        """The FwParams message (rolling 16-bit counters and the table's CRC)."""
        return self.fwp.encode(self.changes & 0xFFFF, self.refused & 0xFFFF, self.dropped & 0xFFFF, TABLE_CRC)

    # -- the values --------------------------------------------------------------------------------
    def _owner(self, key: str) -> Any:
        loop = self.loop
        return loop.ctrl.params if key.startswith("controller.") else loop.sp

    def _value(self, pid: int) -> float:
        if not 0 <= pid < len(PARAMS):
            return 0.0
        p = PARAMS[pid]
        return float(getattr(self._owner(p.key), p.name))

    def value(self, name: str) -> float:
        """The value in force of the parameter ``name`` (its field name)."""
        return self._value(next(p.id for p in PARAMS if p.name == name))

    def _set(self, pid: int, value: float, tick: int) -> tuple[int, float]:
        if not 0 <= pid < len(PARAMS):
            return UNKNOWN, 0.0
        p = PARAMS[pid]
        old = self._value(pid)
        if p.change == "restart":
            return RESTART, old
        balancing = self.loop.safety.state == S.BALANCING
        if p.change == "safety" and balancing:
            return NOT_ALLOWED, old
        if not math.isfinite(value):
            return OUT_OF_RANGE, old
        v = _wire_value(value)
        if (p.lo is not None and v < p.lo) or (p.hi is not None and v > p.hi):
            return OUT_OF_RANGE, old
        if p.integer:
            if v != math.floor(v):
                return OUT_OF_RANGE, old
        if balancing and abs(v - old) > max_step(p, old) * (1.0 + 1e-9):
            return STEP_TOO_LARGE, old
        if p.name == "torque_limit_nm" and self.torque_ceiling_nm is not None and v > self.torque_ceiling_nm:
            return OUT_OF_RANGE, old
        new_v: float | int = int(v) if p.integer else v
        try:  # the class's own checks, cross-field ones included (Nyquist, observer bandwidth)
            obj = replace(self._owner(p.key), **{p.name: new_v})
        except (ParamError, ValueError, TypeError):
            return OUT_OF_RANGE, old
        if p.key.startswith("controller."):
            self._apply_controller(p.name, old, float(new_v), obj)
        else:
            self._apply_safety(obj)
        h = self.history
        h.append((pid, old, float(new_v), tick))
        if len(h) > CHANGES_KEPT:
            del h[0]
        return APPLIED, float(new_v)

    def _apply_controller(self, name: str, old: float, new: float, params: Any) -> None:
        c = self.loop.ctrl
        dt = params.dt_s
        pid = {"vel": c.pid_vel, "pitch": c.pid_pitch, "yaw": c.pid_yaw}
        if name.startswith(("kp_", "ki_", "kd_")):
            loop_name = name.split("_")[1]
            pd = pid[loop_name]
            kind = name[:2]
            if kind == "kp":
                has_integrator = pd.ki != 0.0 and loop_name in ("vel", "yaw")
                if self.transfer == TRANSFER_BUMPLESS and has_integrator:
                    # absorb the proportional step into the integrator: kp_old e + I = kp_new e + I'
                    i = pd.integral + (old - new) * pd.error
                    lim = pd.i_limit
                    pd.integral = lim if i > lim else (-lim if i < -lim else i)
                pd.kp = new
            elif kind == "ki":
                pd.ki = new  # the integral is a torque (N m): a new ki changes its growth, not its value
            else:
                if pd.kd == 0.0 and new != 0.0:
                    pd.deriv.reset()  # the derivative filter ran only while kd was nonzero
                pd.kd = new
        elif name == "standstill_bleed_tau_s":
            c.bleed_keep = math.exp(-dt / new) if new > 0.0 else 1.0
        elif name in ("i_vel_limit_nm", "i_pitch_limit_nm", "i_yaw_limit_nm"):
            pid[name.split("_")[1]].i_limit = new  # the integrator is clamped at its next update
        elif name == "accel_limit_mps2":
            c.v_ref_limiter.step_max = new * dt
        elif name == "theta_ref_rate_limit_rps":
            c.modulated.limiter.step_max = new * dt
        elif name == "theta_ref_limit_rad":
            c.modulated.sin_max = math.sin(new)
        elif name == "torque_limit_nm":
            c.limit = new
        elif name == "tip_over_rad":
            c.tip_over = new
        else:  # pragma: no cover - tuning.py lists no other controller parameter as settable
            raise AssertionError(f"{name}: no live application")
        c.params = params
        if self.transfer == TRANSFER_RESET:
            c.pid_vel.integral = c.pid_pitch.integral = c.pid_yaw.integral = 0.0

    def _apply_safety(self, sp: Any) -> None:
        """The new SafetyParams everywhere the loop and the supervisor read it, with what they
        derived from it at start (only while not BALANCING: nothing is mid-way)."""
        loop = self.loop
        sup = loop.sup
        loop.sp = sup.sp = sp
        sup.imu_monitor.p = sp
        sup.imu_monitor.accel_quarter = 0.25 * sp.imu_pitch_accel_max_radps2
        sup.enc_monitor.p = sp
        sup.tq_r.p = sup.tq_l.p = sp
        rate = loop.rate_hz
        sup.ride_through_ticks = int(sp.ride_through_s * rate + 1e-9)
        sup.max_missed = max(sp.max_missed_ticks, sup.ride_through_ticks)
        sup.ready_miss_ticks = max(sup.max_missed, int(READY_FEEDBACK_S * rate))
        sup.slip_pause_ticks = int(sp.encoder_slip_pause_s * rate + 1e-9)
        sup.slip_pause_left = sup.slip_pause_ticks
        sup.host_timeout_ticks = int(round(sp.host_timeout_s * rate))
        loop.ride_through = sp.ride_through_s > 0.0
        h = loop.host
        h.max_speed, h.max_yaw_rate = sp.max_speed_mps, sp.max_yaw_rate_rps
        imu = loop.imu
        if hasattr(imu, "max_pitch"):
            imu.max_pitch, imu.max_rate = sp.max_pitch_rad, sp.max_rate_rps
        for d in (loop.drv_r, loop.drv_l):
            if hasattr(d, "max_rate"):
                d.max_rate = float(sp.max_wheel_rate_rps)

    def status(self) -> dict:
        return {
            "changes": self.changes,
            "refused": self.refused,
            "dropped": self.dropped,
            "handled": self.handled,
            "pending": self.pending,
            "results": {r.name: self.results[int(r)] for r in ParamResult if self.results[int(r)]},
            "transfer": self.transfer,
            "table_crc": TABLE_CRC,
            "last_changes": [
                {"id": i, "name": PARAMS[i].name, "old": o, "new": n, "tick": t} for i, o, n, t in self.history
            ],
        }
