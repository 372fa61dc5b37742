"""``twip doctor``'s listening: what was heard of each message of the catalogue (and of unknown
IDs) in the window, and the serial IMU's port, opened as the firmware opens it and only read."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hal.catalogue import DeviceSpec

from .doctor_catalogue import Catalogue

if TYPE_CHECKING:  # python-can is imported where the bus is
    import can

__all__ = ["Obs", "Listener", "port_holders", "open_serial"]


class Obs:
    """What was heard of one message (or unknown ID)."""

    __slots__ = ("count", "first", "last", "marks", "seen", "latest", "lengths", "remote")

    def __init__(self) -> None:
        self.count = 0
        self.first = math.inf
        self.last = -math.inf
        self.marks: list[int] = []  # Syncs heard before each frame
        self.seen: dict[str, dict] = {}  # watched signal -> {raw value: count}
        self.latest: dict[str, Any] = {}  # watched signal -> its last raw value
        self.lengths: dict[int, int] = {}
        self.remote = 0

    def add(self, now: float, n_sync: int) -> None:
        self.count += 1
        if now < self.first:
            self.first = now
        self.last = now
        self.marks.append(n_sync)


class Listener:
    """Takes the frames of the window (:meth:`feed`) and serial samples (:meth:`samples`)."""

    def __init__(self, cat: Catalogue) -> None:
        self.cat = cat
        self.obs: dict[int, Obs] = {}
        self.unknown: dict[tuple, Obs] = {}
        self.n_sync = 0
        self.sync_first_tick: int | None = None
        self.sync_last_tick: int | None = None
        self.sync_restarts = 0
        self.sync_first_t = math.inf
        self.sync_last_t = -math.inf
        self.sync_wall: list[float] = []
        self.periods: dict[int, int] = {}
        self.error_frames: list[tuple[float, int, bytes]] = []
        self.frames = 0
        self.serial = Obs()
        self.serial_stats: dict[str, Any] = {}
        self._tick_get = cat.sync_codec
        sync = cat.twip_db.get_message_by_name("Sync")
        self._tick_sig = next(s.name for s in sync.signals if s.name.endswith("_Tick"))
        self._period_sig = next(s.name for s in sync.signals if s.name.endswith("_PeriodUs"))

    def feed(self, msg: can.Message, now: float) -> None:
        self.frames += 1
        if msg.is_error_frame:
            self.error_frames.append((now, msg.arbitration_id, bytes(msg.data)))
            return
        aid = msg.arbitration_id
        spec = None if msg.is_extended_id else self.cat.by_id.get(aid)
        if spec is None:
            key = (aid, bool(msg.is_extended_id))
            o = self.unknown.get(key)
            if o is None:
                o = self.unknown[key] = Obs()
            o.add(now, self.n_sync)
            n = len(msg.data)
            o.lengths[n] = o.lengths.get(n, 0) + 1
            if n and o.count == 1:
                o.seen["byte0"] = {msg.data[0]: 1}
            return
        o = self.obs.get(aid)
        if o is None:
            o = self.obs[aid] = Obs()
        if msg.is_remote_frame:
            o.remote += 1
            return
        data = msg.data
        n = len(data)
        o.lengths[n] = o.lengths.get(n, 0) + 1
        if aid == self.cat.sync_id and n == 8:
            tick = self._tick_get.get_raw(data, self._tick_sig)
            per = self._tick_get.get_raw(data, self._period_sig)
            self.periods[per] = self.periods.get(per, 0) + 1
            if self.sync_first_tick is None:
                self.sync_first_tick = tick
                self.sync_first_t = now
            elif self.sync_last_tick is not None and tick < self.sync_last_tick:
                self.sync_restarts += 1
            self.sync_last_tick = tick
            self.sync_last_t = now
            self.sync_wall.append(now)
            self.n_sync += 1
        o.add(now, self.n_sync)
        if spec.watch and spec.codec is not None:
            seen, latest = o.seen, o.latest
            for name, at in spec.watch_bytes:  # raw payload bytes a profile watches
                if n > at:
                    d = seen.setdefault(name, {})
                    d[data[at]] = d.get(data[at], 0) + 1
                    latest[name] = data[at]
            if n != spec.codec.length:  # a 6-byte CubeMars reply carries no error code
                return
            for sig in spec.watch:
                raw = spec.codec.get_raw(data, sig)
                d = seen.get(sig)
                if d is None:
                    d = seen[sig] = {}
                d[raw] = d.get(raw, 0) + 1
                latest[sig] = raw

    def count_of(self, frame_id: int) -> int:
        """Frames heard of ``frame_id`` (0: none)."""
        o = self.obs.get(frame_id)
        return o.count if o is not None else 0

    def samples(self, k: int, now: float) -> None:
        for _ in range(k):
            self.serial.add(now, self.n_sync)


def port_holders(path: str) -> list[tuple[int, str]]:
    """Other processes that have ``path`` open (``/proc/*/fd``; only those this user may see). The
    owner of a pseudo-terminal, which holds its master (``/dev/ptmx`` with that ``tty-index``) and
    writes into it, is no competing reader: left out (the simulator's emulated serial IMU)."""
    try:
        target = os.path.realpath(path)
    except OSError:
        return []
    m = re.fullmatch(r"/dev/pts/(\d+)", target)
    pty_index = m.group(1) if m else None
    me = os.getpid()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        holds = owns = False
        try:
            for fd in (d / "fd").iterdir():
                try:
                    link = os.readlink(fd)
                except OSError:
                    continue
                if link == target:
                    holds = True
                elif pty_index is not None and link == "/dev/ptmx":
                    try:
                        info = (d / "fdinfo" / fd.name).read_text()
                    except OSError:
                        continue
                    if re.search(rf"^tty-index:\s*{pty_index}$", info, re.M):
                        owns = True
        except OSError:
            continue
        if holds and not owns:
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                cmd = "?"
            out.append((int(d.name), cmd[:80]))
    return out


def open_serial(dev: DeviceSpec):
    """The serial IMU's port, opened as the firmware opens it (pyserial, 8N1, non-blocking) and only
    read. Opening a serial port is not silent on every device: the kernel raises DTR and RTS on open
    (an Arduino-style board resets); the IMUs this project supports have no such input. Returns
    ``(port, parser, note)``; port None with a note or problem when it is not read."""
    import serial

    from hal.serial_imu import PROFILES

    prof = PROFILES[dev.profile]
    path = dev.info.get("port")
    if not path:
        return None, None, ("problem", "missing: the robot file gives no imu.port")
    holders = port_holders(path)
    if holders:
        who = ", ".join(f"pid {p} ({c})" for p, c in holders)
        return (
            None,
            None,
            (
                "note",
                f"not read: {path} is open in {who}; a second reader would take bytes from it "
                "(stop it, or judge the IMU by the firmware's state)",
            ),
        )
    try:
        port = serial.Serial(path, baudrate=dev.info.get("baud") or prof.default_baud, timeout=0)
    except (OSError, ValueError, serial.SerialException) as exc:
        return None, None, ("problem", f"missing: cannot open {path}: {exc}")
    return port, prof.parser(), None
