"""The host's inputs: a plan file and the terminal's keyboard. Each feeds :class:`tools.host.node.HostNode`
(``feed`` for speed, turn rate and dead-man; ``act`` for enable, E-stop, release, confirm, reset).

Keyboard (a terminal has no key-up events): a drive key is *held* while its characters keep
arriving. A key held down in a terminal repeats (the terminal's autorepeat: a first delay of
250-660 ms, then 25-40 characters a second), so the dead-man counts as held for
``HOLD_S`` after each drive character, longer than the autorepeat's first delay; when the key is
let go the characters stop, and ``HOLD_S`` later the dead-man is released and the references ramp
to zero at the braking limit. One key at a time repeats, so the diagonals are keys of their own.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time

from hal.plan import Plan

__all__ = ["PlanInput", "KeyboardInput", "KEYS", "HOLD_S"]

#: a drive key counts as held this long after its last character, in s (> the autorepeat delay)
HOLD_S = 0.7

#: key -> (speed fraction, turn fraction) of the cruise speed and turn rate
DRIVE_KEYS = {
    "w": (1.0, 0.0),
    "s": (-1.0, 0.0),
    "a": (0.0, 1.0),
    "d": (0.0, -1.0),
    "q": (1.0, 0.5),
    "e": (1.0, -0.5),
}
#: key -> host action (upper case: deliberate, with Shift)
ACTION_KEYS = {
    " ": "estop",
    "E": "enable",
    "R": "release",
    "y": "confirm",
    "F": "reset",
    "D": "disable",
}
KEYS = (
    "w/s forward/back, a/d turn left/right, q/e forward-left/right (hold: autorepeat), "
    "1-9 cruise 10-90 % of the limits (default 30 %), SPACE E-stop (latched), "
    "E then y enable, R then y release the E-stop, F fault reset, D disable, Ctrl-C quit"
)


class PlanInput:
    """A plan, run on the host's clock from the firmware's start (:meth:`HostNode.firmware_up`:
    READY or BALANCING heard; on the sync clock its first Sync): enables at once (running a plan
    is the deliberate action), feeds each step, and stops feeding at the plan's end (an input
    loss: references to zero). ``done`` is set once the plan has ended and the references are
    zero. Before the firmware is up the host sends Enable 0 (the edge's first half)."""

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.t0: float | None = None
        self.done = threading.Event()
        self.ended_at: float | None = None

    def __call__(self, node, now_s: float) -> None:
        if self.t0 is None:
            if not node.firmware_up():
                return
            self.t0 = now_s
            with node.lock:
                node.logic.enable_now()
        t = now_s - self.t0
        step = self.plan.step_at(t)
        if step is None:
            if self.ended_at is None:
                self.ended_at = now_s
            lg = node.logic
            if lg.v_ref_mps == 0.0 and lg.yaw_rate_ref_rps == 0.0 and now_s - self.ended_at > lg.limits.input_timeout_s:
                self.done.set()
            return
        with node.lock:
            node.logic.feed(now_s, step.speed_mps, step.yaw_rate_rps, step.enable)


class KeyboardInput:
    """The terminal's keys (module docstring), read in a thread of their own from ``fd``."""

    def __init__(self, node, max_speed_mps: float, max_yaw_rate_rps: float, fd: int | None = None) -> None:
        self.node = node
        self.max_speed = max_speed_mps
        self.max_yaw = max_yaw_rate_rps
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.cruise = 0.3
        self.held = (0.0, 0.0)
        self.last_key = -1e9
        self.closed = threading.Event()  # the terminal is gone (EOF, read error): an input loss
        self.quit = threading.Event()
        self.key_times: list[tuple[float, str]] = []  # (time.time(), key) of the action keys
        self._saved = None

    def __enter__(self):
        try:
            import termios
            import tty

            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        except Exception:  # noqa: BLE001 - not a terminal (a pipe in a test): read it as it is
            self._saved = None
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)

    def run(self) -> None:
        """The reading loop: feeds the node at least every 20 ms while the terminal is there."""
        node = self.node
        while not self.quit.is_set():
            try:
                r, _, _ = select.select([self.fd], [], [], 0.02)
                data = os.read(self.fd, 64) if r else b""
            except OSError:
                self.closed.set()
                return
            if r and not data:  # EOF: the terminal closed
                self.closed.set()
                return
            now = time.monotonic()
            for ch in data.decode("utf-8", "replace"):
                self.key(ch, now)
            held = now - self.last_key < HOLD_S
            fv, fq = self.held if held else (0.0, 0.0)
            node.feed(fv * self.cruise * self.max_speed, fq * self.cruise * self.max_yaw, held)

    def key(self, ch: str, now: float) -> None:
        if ch == "\x03":  # Ctrl-C in cbreak mode
            self.quit.set()
            return
        if ch in DRIVE_KEYS:
            self.held = DRIVE_KEYS[ch]
            self.last_key = now
        elif ch in ACTION_KEYS:
            self.key_times.append((time.time(), ACTION_KEYS[ch]))
            self.node.act(ACTION_KEYS[ch])
        elif ch.isdigit() and ch != "0":
            self.cruise = int(ch) / 10.0
