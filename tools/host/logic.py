"""The host's logic: what ``twip host`` puts in every DriveCmd, from what the operator does.

Pure and clock-injected: :meth:`HostLogic.step` takes the time (s, any monotonic origin) and
returns the command of this cycle; no I/O, no threads, so a table test covers it
(tests/test_host_logic.py), as the firmware's safety state machine is covered. Every input
(gamepad, keyboard, Foxglove, a plan) feeds the same :class:`HostInput` and events.

The rules, in the order :meth:`HostLogic.step` applies them:

* **E-stop** (:meth:`estop`): latched here. Every DriveCmd then has EStop 1, Enable 0 and zero
  references (no ramp: the firmware's ESTOP state is zero torque). It is released only by a
  deliberate second action: :meth:`request_release` then :meth:`confirm` within
  ``confirm_window_s``. After the release the host sends Enable 0 (the firmware goes ESTOP ->
  READY) and the operator enables again.
* **Enable** (:meth:`request_enable` then :meth:`confirm`, or :meth:`enable_now` for an input
  that is itself deliberate: a plan, a held button): Enable goes 1 only after at least one DriveCmd
  with Enable 0 went out, so the firmware sees the 0 -> 1 edge that ``[host] enable = "edge"``
  requires. :meth:`disable` sends Enable 0 again (the firmware stops balancing: READY, no torque).
* **FaultReset** (:meth:`fault_reset`): ``reset_cycles`` DriveCmds with FaultReset 1 and Enable 0
  (the firmware leaves FAULT only with Enable 0), then Enable 0 until the operator enables again.
* **Dead-man:** the references follow the input only while ``HostInput.deadman`` is held, the
  input is fresh and the host is enabled; otherwise their target is zero and they ramp down at the
  braking limit ``max_decel_mps2`` (turn rate: ``max_yaw_accel_rps2``). Enable stays 1: the robot
  keeps balancing, standing.
* **Limits:** the target is clamped to ``max_speed_mps`` / ``max_yaw_rate_rps``; the references
  move towards it at most at ``max_accel_mps2`` when speeding up, ``max_decel_mps2`` when slowing
  down, ``max_yaw_accel_rps2`` for the turn rate. Whatever the input says, the references never
  exceed these.
* **Input loss:** no :meth:`feed` for ``input_timeout_s`` (a gamepad unplugged, a terminal
  closed, a Foxglove client gone, a plan ended) is a released dead-man. The references are zero
  at most ``input_timeout_s + max_speed_mps / max_decel_mps2`` after the last input, rounded up
  to whole cycles (:meth:`HostLimits.loss_bound_s`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.drivecmd import DRIVE_PERIOD_S

__all__ = ["HostLimits", "HostInput", "HostCommand", "HostLogic", "LIMIT_KEYS"]

#: the robot file's [host] keys the host applies, with their defaults (docs/robot-file.md)
LIMIT_KEYS = {
    "max_speed_mps": 2.0,
    "max_yaw_rate_rps": 2.0,
    "max_accel_mps2": 1.0,
    "max_decel_mps2": 1.5,
    "max_yaw_accel_rps2": 4.0,
}


#: the longest time one cycle's ramp step covers, in s (2.5 DriveCmd cycles)
MAX_STEP_S = 0.05


@dataclass(frozen=True)
class HostLimits:
    """The host's limits (the robot file's ``[host]`` table)."""

    max_speed_mps: float = 2.0  # |speed reference| at most, in m/s
    max_yaw_rate_rps: float = 2.0  # |turn-rate reference| at most, in rad/s
    max_accel_mps2: float = 1.0  # speeding up at most, in m/s^2
    max_decel_mps2: float = 1.5  # slowing down (and the dead-man's braking ramp) at most, in m/s^2
    max_yaw_accel_rps2: float = 4.0  # turn-rate change at most, in rad/s^2
    input_timeout_s: float = 0.25  # no input this long is an input loss, in s
    confirm_window_s: float = 2.0  # a request must be confirmed within this, in s
    reset_cycles: int = 3  # DriveCmds with FaultReset 1 (and Enable 0) per reset

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_yaw_rate_rps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"HostLimits.{name}: must be >= 0, got {v!r}")
        for name in ("max_accel_mps2", "max_decel_mps2", "max_yaw_accel_rps2", "input_timeout_s", "confirm_window_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"HostLimits.{name}: must be > 0, got {v!r}")
        if self.reset_cycles < 1:
            raise ValueError(f"HostLimits.reset_cycles: must be >= 1, got {self.reset_cycles!r}")

    def loss_bound_s(self, period_s: float = DRIVE_PERIOD_S) -> float:
        """The longest time from the last input to zero references (an input loss at full speed),
        in s, for cycles of ``period_s`` on time: the loss is seen at the first cycle more than
        ``input_timeout_s`` after the last input (at most one period later), and that cycle is
        the ramp's first step of n = ceil(ramp / period): ``input_timeout_s + n * period_s``
        (1.59 s with the defaults). A cycle that runs late on a loaded machine adds its lateness."""
        ramp = max(self.max_speed_mps / self.max_decel_mps2, self.max_yaw_rate_rps / self.max_yaw_accel_rps2)
        return self.input_timeout_s + math.ceil(ramp / period_s - 1e-9) * period_s

    @classmethod
    def from_host_table(cls, host: dict, **extra) -> HostLimits:
        """From a robot file's ``[host]`` table (hal.robotfile.RobotFile.host); missing keys: defaults."""
        kw = {k: float(host[k]) for k in LIMIT_KEYS if k in host}
        return cls(**kw, **extra)


class HostInput:
    """The latest operator input: what an input adapter writes, what :meth:`HostLogic.feed` takes."""

    __slots__ = ("speed_mps", "yaw_rate_rps", "deadman")

    def __init__(self, speed_mps: float = 0.0, yaw_rate_rps: float = 0.0, deadman: bool = False) -> None:
        self.speed_mps = speed_mps  # m/s, + forward (docs/model.md)
        self.yaw_rate_rps = yaw_rate_rps  # rad/s, + to the left
        self.deadman = deadman


@dataclass(frozen=True)
class HostCommand:
    """One cycle's DriveCmd content."""

    enable: bool
    estop: bool
    fault_reset: bool
    v_ref_mps: float
    yaw_rate_ref_rps: float
    send: bool = True  # False: this cycle sends nothing (adopting a balancing firmware)


def _toward(x: float, target: float, up: float, down: float) -> float:
    """``x`` moved towards ``target`` by at most ``up`` while |x| grows, ``down`` while it shrinks
    (a change of sign brakes to zero first)."""
    if (x > 0.0 and target < 0.0) or (x < 0.0 and target > 0.0):
        target = 0.0
    step = up if abs(target) > abs(x) else down
    d = target - x
    if abs(d) <= step:
        return target
    return x + step if d > 0.0 else x - step


class HostLogic:
    """Enable edge, E-stop latch, FaultReset, dead-man, limits and ramps, input-loss timeout."""

    __slots__ = (
        "limits",
        "inp",
        "last_input_s",
        "last_s",
        "enabled",
        "estopped",
        "low_sent",
        "reset_left",
        "pending",
        "pending_s",
        "v_ref_mps",
        "yaw_rate_ref_rps",
        "input_lost",
        "events",
        "now_s",
        "adopting",
    )

    def __init__(self, limits: HostLimits | None = None) -> None:
        self.limits = limits if limits is not None else HostLimits()
        self.inp = HostInput()
        self.last_input_s = -math.inf  # no input yet: lost
        self.last_s: float | None = None
        self.enabled = False  # Enable 1 in the DriveCmds
        self.estopped = False  # the E-stop latch
        self.low_sent = False  # a DriveCmd with Enable 0 went out since the last Enable 1
        self.reset_left = 0
        self.pending = ""  # "enable" | "release": waiting for confirm()
        self.pending_s = -math.inf
        self.v_ref_mps = 0.0
        self.yaw_rate_ref_rps = 0.0
        self.input_lost = True
        self.events: list[str] = []  # what happened, for the operator's view (newest last)
        self.now_s = 0.0
        self.adopting = False

    # -- input and events ------------------------------------------------------------------
    def feed(self, now_s: float, speed_mps: float, yaw_rate_rps: float, deadman: bool) -> None:
        """The input's latest sample at ``now_s`` (an unchanged input is fed again: it is alive)."""
        i = self.inp
        i.speed_mps = speed_mps if math.isfinite(speed_mps) else 0.0
        i.yaw_rate_rps = yaw_rate_rps if math.isfinite(yaw_rate_rps) else 0.0
        i.deadman = bool(deadman)
        self.last_input_s = now_s

    def _note(self, what: str) -> None:
        self.events.append(what)
        del self.events[:-20]

    def adopt(self) -> None:
        """A firmware already BALANCING when this host starts (an earlier host died; the firmware's
        host timeout keeps it standing): send nothing, so its torque does not change, until the
        operator enables (then Enable 1 at once: the firmware balances already, its edge was seen)
        or E-stops."""
        self.adopting = True
        self._note("firmware balancing: waiting for the operator's enable")

    def estop(self) -> None:
        """E-stop: latched until :meth:`request_release` + :meth:`confirm`."""
        self.adopting = False
        if not self.estopped:
            self._note("E-STOP latched")
        self.estopped = True
        self.enabled = False
        self.pending = ""
        self.v_ref_mps = self.yaw_rate_ref_rps = 0.0

    def request_enable(self, now_s: float) -> None:
        """First half of press-and-confirm: enable (needs :meth:`confirm` within the window)."""
        if self.estopped:
            self._note("enable refused: E-stop latched (release it first)")
            return
        if self.enabled:
            return
        self.pending, self.pending_s = "enable", now_s
        self._note("enable? confirm")

    def request_release(self, now_s: float) -> None:
        """First half of press-and-confirm: release the E-stop latch."""
        if not self.estopped:
            return
        self.pending, self.pending_s = "release", now_s
        self._note("release E-stop? confirm")

    def confirm(self, now_s: float) -> None:
        """Second half: carries out the pending request if made within ``confirm_window_s``."""
        p, self.pending = self.pending, ""
        if not p:
            return
        if now_s - self.pending_s > self.limits.confirm_window_s:
            self._note(f"{p} not confirmed in time")
            return
        if p == "release":
            self.estopped = False
            self.enabled = False
            self.low_sent = False
            self._note("E-stop released (Enable 0; enable again to balance)")
        elif p == "enable":
            self.enable_now()

    def enable_now(self) -> None:
        """Enable without a confirmation (a plan, a held button): refused while E-stopped."""
        if self.estopped:
            self._note("enable refused: E-stop latched")
            return
        if self.adopting:
            self.adopting = False
            self.low_sent = True  # the firmware is balancing: it has seen its edge
        if not self.enabled:
            self.enabled = True
            self.reset_left = 0
            self._note("enabled")

    def disable(self) -> None:
        """Enable 0: the firmware stops balancing (READY, no torque)."""
        if self.enabled:
            self._note("disabled")
        self.enabled = False
        self.pending = ""

    def fault_reset(self) -> None:
        """FaultReset 1 with Enable 0 for ``reset_cycles`` cycles; then Enable 0."""
        if self.estopped:
            self._note("reset refused: E-stop latched")
            return
        self.adopting = False
        self.enabled = False
        self.reset_left = self.limits.reset_cycles
        self._note("fault reset")

    # -- the cycle -------------------------------------------------------------------------
    def step(self, now_s: float) -> HostCommand:
        """This cycle's command at ``now_s`` (s); the ramps use the time since the last step."""
        lim = self.limits
        # a late cycle (a stalled process) ramps as if on time: no jump in the references
        dt = 0.0 if self.last_s is None else min(max(now_s - self.last_s, 0.0), MAX_STEP_S)
        self.last_s = now_s
        self.now_s = now_s
        if self.pending and now_s - self.pending_s > lim.confirm_window_s:
            self._note(f"{self.pending} not confirmed in time")
            self.pending = ""
        self.input_lost = now_s - self.last_input_s > lim.input_timeout_s
        if self.adopting:
            return HostCommand(False, False, False, 0.0, 0.0, send=False)
        if self.estopped:
            self.v_ref_mps = self.yaw_rate_ref_rps = 0.0
            self.low_sent = True
            return HostCommand(False, True, False, 0.0, 0.0)
        enable = self.enabled and self.low_sent  # the 0 -> 1 edge: one Enable 0 out first
        i = self.inp
        if enable and i.deadman and not self.input_lost:
            tv = min(max(i.speed_mps, -lim.max_speed_mps), lim.max_speed_mps)
            tq = min(max(i.yaw_rate_rps, -lim.max_yaw_rate_rps), lim.max_yaw_rate_rps)
        else:
            tv = tq = 0.0
        if enable:
            self.v_ref_mps = _toward(self.v_ref_mps, tv, lim.max_accel_mps2 * dt, lim.max_decel_mps2 * dt)
            a = lim.max_yaw_accel_rps2 * dt
            self.yaw_rate_ref_rps = _toward(self.yaw_rate_ref_rps, tq, a, a)
        else:
            self.v_ref_mps = self.yaw_rate_ref_rps = 0.0
        reset = False
        if not enable:
            self.low_sent = True
            if self.reset_left > 0:
                self.reset_left -= 1
                reset = True
        return HostCommand(enable, False, reset, self.v_ref_mps, self.yaw_rate_ref_rps)
