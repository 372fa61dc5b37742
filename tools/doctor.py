"""``twip doctor``: who is on the robot's bus, in what state and at what rate, against the robot file.

The doctor only listens. It opens the bus the robot file names (``[bus]``, python-can ``can.Bus`` via
:func:`hal.bus.open_bus`) and never sends a frame; a serial IMU's port is opened and read, never
written (see :func:`open_serial` for what opening a serial port does all the same). For ``listen_s``
seconds it records every frame, then attributes each ID to a node (:func:`catalogue`):

* the twip nodes of ``dbc/twip.dbc`` (``BU_``: FW, DRV_R, DRV_L, IMU, HOST, SIM; each message by its
  sender), states through the DBC's value tables (``hal.protocol``), the MotorStatus fault bits by the
  names the DBC's comment gives them;
* every drive of another profile as its profile describes it (``DriveProfile.doctor_device``, the
  types in ``hal.catalogue``): an ODrive node N (``hal.odrive``: its 32 IDs ``N << 5 | cmd``;
  Heartbeat axis state and axis error bits by the names of the firmware line's ``VAL_`` tables), a
  CubeMars motor N (``hal.cubemars``: commands on N, replies on its master ID; the reply's error
  code by its ``VAL_`` name), with the profile's own verdicts and hints;
* anything else is "unknown".

Rates (:data:`TOLERANCE`): a message the devices send in answer to the firmware's Sync is counted per
Sync tick, so that a lockstep simulation, whose bus clock runs faster or slower than the wall clock,
gives the right rate; the bus time is ``Sync_PeriodUs`` per tick. Without Sync frames on the bus
those messages are "not expected without the firmware". Heartbeats of the twip nodes are counted on
the wall clock (``sim_bus`` sends them every 0.1 s of wall time, before and during ticking:
``sim_bus/server.py`` ``HEARTBEAT_PERIOD_S``). An ODrive's cyclic frames run on the drive's own
clock: the wall clock on a robot, the simulator's clock in the emulation (``sim_bus/odrive.py``, which
advances only on Sync), so where the simulator (node SIM) is on the bus they are counted per tick
like the answers; the emulation also repeats the last heartbeat every 0.1 s of wall time as a
keep-alive, so there an ODrive heartbeat is only checked for being frequent enough. A CubeMars motor
answers each command, one per tick.

Verdicts per expected device: missing (nothing heard), silent (heard earlier but not in the last part
of the window, or only its heartbeat while the firmware's Sync asks for feedback), in error, wrong
rate; and the bus: error frames, python-can's ``bus.state``, and on socketcan the kernel's view of the
controller (``ip -json -details -statistics link show``: state, restarts, bus-off). ``docs/doctor.md``
is the user's page.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from hal.catalogue import (  # noqa: F401 - the catalogue's types, re-exported (twip doctor's API)
    CLOCK_DEVICE,
    CLOCK_DEVICE_HB,
    CLOCK_REPLY,
    CLOCK_SYNC,
    CLOCK_WALL,
    MIN_EXPECTED_FRAMES,
    TOLERANCE,
    DeviceSpec,
    Expect,
    MsgSpec,
    bit_names,
)
from hal.catalogue import bits_text as _bits_text

if TYPE_CHECKING:  # python-can is imported where the bus is (twip's parser reads this module's constants)
    import can

__all__ = [
    "TOLERANCE",
    "DEFAULT_LISTEN_S",
    "Expect",
    "MsgSpec",
    "DeviceSpec",
    "Catalogue",
    "catalogue",
    "Listener",
    "bus_state_problems",
    "error_frame_text",
    "link_report",
    "parse_ip_link",
    "diagnose",
    "evaluate",
    "format_text",
    "bit_names",
]

DEFAULT_LISTEN_S = 3.0
#: a message is silent when the last part of the window holds none of it: the last
#: max(SILENT_MIN_S, SILENT_PERIODS periods) of wall time (wall-clock messages), or the last
#: max(SILENT_MIN_TICKS, SILENT_PERIODS periods) Sync ticks (messages that answer Sync)
SILENT_MIN_S = 0.5
SILENT_MIN_TICKS = 50
SILENT_PERIODS = 3.0

# linux/can/error.h: the error class in the ID of an error frame, and data[1] of a controller error
CAN_ERR_CLASSES = (
    (0x001, "TX_TIMEOUT"),
    (0x002, "LOSTARB"),
    (0x004, "CRTL"),
    (0x008, "PROT"),
    (0x010, "TRX"),
    (0x020, "ACK"),
    (0x040, "BUSOFF"),
    (0x080, "BUSERROR"),
    (0x100, "RESTARTED"),
    (0x200, "CNT"),
)
CAN_ERR_CRTL_BITS = (
    (0x01, "RX_OVERFLOW"),
    (0x02, "TX_OVERFLOW"),
    (0x04, "RX_WARNING"),
    (0x08, "TX_WARNING"),
    (0x10, "RX_PASSIVE"),
    (0x20, "TX_PASSIVE"),
    (0x40, "ACTIVE"),
)
#: the kernel's CAN controller states (iproute2 ip/iplink_can.c can_state_names) that are a problem
LINK_BAD = ("ERROR-PASSIVE", "BUS-OFF", "STOPPED")
LINK_WARN = ("ERROR-WARNING",)


# --------------------------------------------------------------------------------------------------
# the catalogue: every ID the robot file's devices (and the twip nodes) use


@dataclass
class Catalogue:
    devices: list
    by_id: dict  # frame ID -> MsgSpec
    sync_id: int
    sync_codec: Any
    rate_hz: float
    status_every: int
    twip_db: Any

    def device(self, key: str) -> DeviceSpec:
        return next(d for d in self.devices if d.key == key)


def _ticks_of(message: Any, sync: Any) -> float | None:
    """A message's DBC cycle time in Sync ticks (GenMsgCycleTime over Sync's)."""
    if message.cycle_time and sync.cycle_time:
        return message.cycle_time / sync.cycle_time
    return None


def catalogue(rf: Any) -> Catalogue:
    """The devices the robot file ``rf`` (hal.robotfile.RobotFile) expects, the other twip nodes, and
    every frame ID they use (a twip DRV_* or IMU node that the file replaces by another profile stays
    known, not expected: heard, it is a mismatch between the bus and the file)."""
    from hal.codec import CodecSet
    from hal.dbc import load_database

    db = load_database()
    codecs = CodecSet(db)
    sync = db.get_message_by_name("Sync")
    status_every = int(rf.status_every)
    # a wheel whose drive speaks the twip DBC's drive frames (its profile says: twip_frames)
    twip_drive = {side: bool(c.kind.twip_frames(side)) for side, c in zip("RL", rf.drives)}
    serial_imu = rf.imu.serial
    devices: list[DeviceSpec] = []
    by_id: dict[int, MsgSpec] = {}

    def add(dev: DeviceSpec, spec: MsgSpec) -> None:
        dev.messages.append(spec)
        by_id[spec.frame_id] = spec

    # -- the twip nodes of the DBC ----------------------------------------------------------------
    for node in db.nodes:
        n = node.name
        side = n[-1] if n.startswith("DRV_") else None
        if side is not None:
            expected = twip_drive[side]
            what = f"twip drive {side}"
            if not expected:
                what += f" (not in the robot file: its drives are {rf.drives[0].profile})"
        elif n == "IMU":
            expected = not serial_imu
            what = "twip IMU" + (f" (not in the robot file: its IMU is {rf.imu.profile})" if serial_imu else "")
        elif n == "FW":
            expected, what = False, "twip firmware (twip-fw)"
        elif n == "HOST":
            expected, what = False, "twip host (drive commands)"
        elif n == "SIM":
            expected, what = False, "twip simulator (twip-sim): this bus is a simulation"
        else:  # pragma: no cover - the DBC's node list is FW DRV_R DRV_L IMU HOST SIM
            expected, what = False, f"twip node {n}"
        dev = DeviceSpec(n, what, "twip", expected, kind="twip", side=side)
        for m in db.messages:
            if not m.senders or m.senders[0] != n:  # a message belongs to its first sender (BO_)
                continue
            codec = codecs[m.name]
            exp, role, watch = None, "other", ()
            if m.name.startswith("Heartbeat_"):
                role, watch = "heartbeat", (f"{m.name}_State",)
                exp = Expect(CLOCK_WALL, period_s=m.cycle_time * 1e-3, why=f"DBC cycle {m.cycle_time} ms, wall clock")
            elif m.name.startswith("MotorFb_"):
                role, watch = "feedback", (f"{m.name}_State",)
                exp = Expect(CLOCK_SYNC, period_ticks=_ticks_of(m, sync) or 1.0, why="every Sync")
            elif m.name.startswith("MotorStatus_"):
                role, watch = "status", (f"{m.name}_Faults",)
                exp = Expect(CLOCK_SYNC, period_ticks=float(status_every), why=f"every {status_every} ticks")
            elif m.name == "ImuMotion":
                role, watch = "feedback", ("ImuMotion_Status",)
                exp = Expect(CLOCK_SYNC, period_ticks=_ticks_of(m, sync) or 1.0, why="every Sync")
            elif m.name == "ImuAccel":
                role = "feedback"
                t = _ticks_of(m, sync)
                exp = Expect(CLOCK_SYNC, period_ticks=t, why=f"every {t:g} ticks (DBC cycle)") if t else None
            elif n == "FW":
                if m.name == "Sync":
                    role, watch = "sync", ()
                elif m.name.startswith("MotorCmd_"):
                    role = "command"
                    if twip_drive[m.name[-1]]:
                        exp = Expect(CLOCK_SYNC, period_ticks=1.0, why="every Sync")
                else:  # FwStatus, FwTiming, FwCounters, TelemRef, TelemDist, TelemTorque
                    role = "status"
                    if m.name == "FwStatus":
                        watch = ("FwStatus_State", "FwStatus_Fault")
                    exp = Expect(CLOCK_SYNC, period_ticks=float(status_every), why=f"every {status_every} ticks")
            add(dev, MsgSpec(m.frame_id, m.name, n, exp, role, codec, watch))
        devices.append(dev)

    # -- drives of the other profiles -------------------------------------------------------------
    ctx = _DoctorContext(next(d for d in devices if d.key == "FW"), dict(rf.drive_options or {}), add)
    for side, cfg in zip("RL", rf.drives):
        own = cfg.kind.doctor_device(cfg, side, ctx)  # hal.drives.DriveProfile: its own catalogue entry
        if own is not None:
            devices.append(own)

    # -- a serial IMU -----------------------------------------------------------------------------
    if serial_imu:
        rate = rf.imu_rate_hz if hasattr(rf, "imu_rate_hz") else rf.imu.rate_hz
        dev = DeviceSpec(
            f"IMU ({rf.imu.profile})",
            f"{rf.imu.profile} serial IMU on {rf.imu.port}",
            rf.imu.profile,
            True,
            kind="serial-imu",
            info={"port": rf.imu.port, "baud": rf.imu.baud, "rate_hz": rate},
        )
        dev.messages.append(
            MsgSpec(-1, "samples", dev.key, Expect(CLOCK_DEVICE, period_s=1.0 / rate, why=f"rate_hz {rate:g}"))
        )
        devices.append(dev)
    return Catalogue(devices, by_id, sync.frame_id, codecs["Sync"], float(rf.rate_hz), status_every, db)


class _DoctorContext:
    """What a profile's ``doctor_device`` gets (hal.drives.DoctorContext)."""

    def __init__(self, fw: DeviceSpec, options: dict, add: Callable[[DeviceSpec, MsgSpec], None]) -> None:
        self.fw = fw
        self.options = options
        self.add = add


# --------------------------------------------------------------------------------------------------
# listening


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


# --------------------------------------------------------------------------------------------------
# the bus itself


def error_frame_text(arbitration_id: int, data: bytes) -> str:
    """An error frame (linux/can/error.h) in words: its classes, and the controller's state bits."""
    cls = [name for bit, name in CAN_ERR_CLASSES if arbitration_id & bit]
    out = "+".join(cls) if cls else f"0x{arbitration_id:X}"
    if arbitration_id & 0x004 and len(data) > 1 and data[1]:
        out += "(" + "+".join(name for bit, name in CAN_ERR_CRTL_BITS if data[1] & bit) + ")"
    return out


def bus_state_problems(bus: Any) -> tuple[str, list[str]]:
    """python-can's ``bus.state`` (where the interface implements it; the base class always says
    ACTIVE): ``(text, problems)``."""
    import can

    try:
        st = bus.state
    except Exception as exc:  # noqa: BLE001 - an interface that cannot tell
        return f"unknown ({type(exc).__name__})", []
    if st == can.BusState.ERROR:
        return "ERROR", ["bus in error: python-can reports bus state ERROR (bus-off)"]
    if st == can.BusState.PASSIVE:
        return "PASSIVE", ["bus in error: python-can reports bus state PASSIVE (error passive)"]
    return getattr(st, "name", str(st)), []


def parse_ip_link(text: str) -> dict | None:
    """The CAN part of ``ip -json -details -statistics link show DEV`` (or of its text form, for an
    iproute2 whose JSON lacks the CAN state): ``{"operstate", "kind", "state", "berr", "xstats",
    "rx_errors", "tx_errors", "rx_dropped"}``; None when the text says nothing usable."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, ValueError):
        doc = None
    if isinstance(doc, list) and doc and isinstance(doc[0], dict):
        link = doc[0]
        info = link.get("linkinfo") or {}
        data = info.get("info_data") or {}
        stats = (link.get("stats64") or link.get("stats") or {}) if isinstance(link, dict) else {}
        rx, tx = stats.get("rx") or {}, stats.get("tx") or {}
        return {
            "operstate": link.get("operstate"),
            "flags": link.get("flags") or [],
            "kind": info.get("info_kind"),
            "state": data.get("state"),
            "restart_ms": data.get("restart_ms"),
            "berr": data.get("berr_counter"),
            "xstats": info.get("info_xstats") or {},
            "rx_errors": rx.get("errors"),
            "tx_errors": tx.get("errors"),
            "rx_dropped": rx.get("dropped"),
        }
    if not text or not text.strip():
        return None
    out: dict[str, Any] = {"operstate": None, "flags": [], "kind": None, "state": None, "berr": None, "xstats": {}}
    m = re.search(r"\bstate (\S+) mode", text)
    if m:
        out["operstate"] = m.group(1)
    m = re.search(r"\n\s+can\b.*?\bstate (\S+)", text)
    if m:
        out["kind"] = "can"
        out["state"] = m.group(1)
    m = re.search(r"berr-counter tx (\d+) rx (\d+)", text)
    if m:
        out["berr"] = {"tx": int(m.group(1)), "rx": int(m.group(2))}
    m = re.search(
        r"re-started bus-errors arbit-lost error-warn error-pass bus-off\s*\n\s*" + r"(\d+)\s+" * 5 + r"(\d+)", text
    )
    if m:
        keys = ("restarts", "bus_error", "arbitration_lost", "error_warning", "error_passive", "bus_off")
        out["xstats"] = dict(zip(keys, map(int, m.groups())))
    return out


def _ip_link(channel: str) -> tuple[dict | None, str]:
    """What the kernel says about a SocketCAN interface: ``(parsed, how)``."""
    for argv in (
        ["ip", "-json", "-details", "-statistics", "link", "show", channel],
        ["ip", "-details", "-statistics", "link", "show", channel],
    ):
        try:
            r = subprocess.run(argv, capture_output=True, text=True, timeout=5.0)
        except (OSError, subprocess.SubprocessError):
            continue
        if r.returncode != 0:
            continue
        parsed = parse_ip_link(r.stdout)
        if parsed is not None and (parsed.get("state") is not None or parsed.get("kind") not in (None, "can")):
            return parsed, " ".join(argv[:-1])
        if parsed is not None and argv[1] != "-json":
            return parsed, " ".join(argv[:-1])
    sysdir = Path("/sys/class/net") / channel
    if sysdir.exists():
        out: dict[str, Any] = {"operstate": None, "kind": None, "state": None, "berr": None, "xstats": {}}
        try:
            out["operstate"] = (sysdir / "operstate").read_text().strip().upper()
            for k in ("rx_errors", "tx_errors", "rx_dropped"):
                out[k] = int((sysdir / "statistics" / k).read_text())
        except (OSError, ValueError):
            pass
        return out, f"/sys/class/net/{channel}"
    return None, "no ip command and no /sys/class/net entry"


def link_report(before: dict | None, after: dict | None) -> tuple[list[str], list[str]]:
    """Problems and notes from the kernel's view of a CAN interface before and after the window."""
    problems: list[str] = []
    notes: list[str] = []
    if after is None:
        return problems, notes
    flags = after.get("flags") or []
    if (after.get("operstate") == "DOWN") or (flags and "UP" not in flags):
        problems.append("bus in error: the interface is down (ip link set up ...)")
    st = after.get("state")
    if st in LINK_BAD:
        problems.append(f"bus in error: the controller is {st}")
    elif st in LINK_WARN:
        notes.append(f"the controller is {st} (error counters above 96)")
    berr = after.get("berr")
    if berr:
        notes.append(f"error counters tx {berr.get('tx')} rx {berr.get('rx')}")
    x1 = after.get("xstats") or {}
    x0 = (before or {}).get("xstats") or {}
    for key, what in (
        ("restarts", "restarts"),
        ("bus_off", "bus-off events"),
        ("error_passive", "error-passive events"),
    ):
        if key in x1:
            d = int(x1[key]) - int(x0.get(key, x1[key]))
            if d > 0:
                problems.append(f"bus in error: {d} {what} during the window")
            elif int(x1[key]):
                notes.append(f"{x1[key]} {what} since the interface came up")
    for key in ("rx_errors", "tx_errors"):
        if after.get(key) is not None and before and before.get(key) is not None:
            d = int(after[key]) - int(before[key])
            if d > 0:
                problems.append(f"bus in error: {d} {key.replace('_', ' ')} during the window (interface statistics)")
    return problems, notes


# --------------------------------------------------------------------------------------------------
# the serial IMU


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


# --------------------------------------------------------------------------------------------------
# evaluation


@dataclass
class Window:
    t0: float
    t1: float
    n_sync: int
    sync_period_s: float | None
    sim_present: bool
    nominal_period_s: float | None = None  # the robot file's control period (shown without Sync)
    lost_fraction: float = 0.0  # frames this listener's socket dropped, over all frames

    @property
    def wall_s(self) -> float:
        return self.t1 - self.t0


def _count_between_syncs(o: Obs, n_sync: int) -> int:
    """Frames heard after the first Sync and before the last one (marks 1..n_sync-1)."""
    lo = bisect.bisect_left(o.marks, 1)
    hi = bisect.bisect_left(o.marks, n_sync)
    return hi - lo


def _wall_rate(o: Obs) -> float | None:
    if o.count >= 3 and o.last > o.first:
        return (o.count - 1) / (o.last - o.first)
    return None


def _fmt_hz(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.1f} Hz" if v < 1000 else f"{v:.0f} Hz"


class _Verdicts:
    def __init__(self) -> None:
        self.problems: list[str] = []
        self.notes: list[str] = []


class _Judgement:
    """One device's verdicts, as a profile gives them (hal.catalogue.Judgement)."""

    def __init__(self, dev: DeviceSpec, v: _Verdicts) -> None:
        self.dev, self.v = dev, v

    def problem(self, text: str) -> None:
        _problem(self.dev, self.v, text)

    def note(self, text: str) -> None:
        self.v.notes.append(text)


def _judge_rate(spec: MsgSpec, o: Obs | None, w: Window, dev: DeviceSpec, v: _Verdicts, row: dict) -> None:
    """One message's measured rate against its expectation (``row`` gets the figures)."""
    e = spec.expect
    count = o.count if o is not None else 0
    wall = _wall_rate(o) if o is not None else None
    row["count"] = count
    row["wall_hz"] = wall
    if w.n_sync >= 2 and o is not None and w.sync_period_s:
        per_tick = _count_between_syncs(o, w.n_sync) / (w.n_sync - 1)
        row["bus_hz"] = per_tick / w.sync_period_s
    else:
        per_tick = None
        row["bus_hz"] = None
    if e is None:
        row["clock"] = "bus" if row["bus_hz"] is not None else "wall"
        row["rate_hz"] = row["bus_hz"] if row["bus_hz"] is not None else wall
        return
    clock = e.clock
    sync_clock = clock in (CLOCK_SYNC, CLOCK_REPLY) or (clock in (CLOCK_DEVICE,) and (w.sim_present or w.n_sync >= 2))
    if clock == CLOCK_DEVICE and dev.kind == "serial-imu":
        sync_clock = w.sim_present  # the emulated sensor writes on the simulator's clock
    if sync_clock:
        if e.period_ticks is not None:
            exp_tick = 1.0 / e.period_ticks
        elif w.sync_period_s:
            exp_tick = w.sync_period_s / e.period_s
        else:
            exp_tick = None
        row["clock"] = "bus"
        per = w.sync_period_s or w.nominal_period_s
        if e.period_s is not None:
            row["expected_hz"] = 1.0 / e.period_s
        elif per:
            row["expected_hz"] = 1.0 / (e.period_ticks * per)
        row["rate_hz"] = row["bus_hz"]
        if w.n_sync < 2:
            why = "no Sync on the bus" if clock != CLOCK_DEVICE else "no Sync on the bus: the emulation's clock stands"
            row["verdict"] = f"not expected without the firmware ({why})"
            if count:
                row["clock"], row["rate_hz"] = "wall", wall
            return
        expected_frames = exp_tick * (w.n_sync - 1)
        if count == 0:
            row["verdict"] = "none"
            return
        if expected_frames < MIN_EXPECTED_FRAMES:
            row["verdict"] = "window too short to judge"
            return
        # silent: the Syncs after its last frame
        quiet = w.n_sync - (o.marks[-1] if o.marks else 0)
        if quiet >= max(SILENT_MIN_TICKS, SILENT_PERIODS / exp_tick):
            row["verdict"] = "silent"
            _problem(dev, v, f"silent: no {spec.name} in the last {quiet} Sync ticks of the window")
            return
        tol = TOLERANCE + 1.0 / expected_frames
        got = per_tick
        low = tol + 2.0 * w.lost_fraction  # frames this listener lost can only make a rate read low
        if got / exp_tick - 1.0 > tol or 1.0 - got / exp_tick > low:
            row["verdict"] = "wrong rate"
            _rate_problem(spec, dev, v, row["bus_hz"], row["expected_hz"], "bus time", e)
            return
        row["verdict"] = "ok"
        return
    # the wall clock (and an ODrive's heartbeat)
    exp_hz = 1.0 / e.period_s
    row["clock"] = "wall"
    row["expected_hz"] = exp_hz
    row["rate_hz"] = wall
    if count == 0:
        row["verdict"] = "none"
        return
    quiet_s = w.t1 - o.last
    if quiet_s >= max(SILENT_MIN_S, SILENT_PERIODS * e.period_s):
        row["verdict"] = "silent"
        _problem(dev, v, f"silent: no {spec.name} in the last {quiet_s:.1f} s of the window (heard {count} before)")
        return
    span = o.last - o.first
    if wall is None or span < 2.0 * e.period_s or count - 1 < MIN_EXPECTED_FRAMES - 1:
        row["verdict"] = "window too short to judge"
        return
    tol = TOLERANCE + 1.0 / max(1, count - 1)
    low = tol + 2.0 * w.lost_fraction
    if clock == CLOCK_DEVICE_HB and w.sim_present:
        # the emulation: sim-clock heartbeats plus a 0.1 s wall-clock keep-alive; at least the rate
        best = max(wall, row["bus_hz"] or 0.0)
        row["rate_hz"] = best
        row["clock"] = "wall/bus"
        if best < exp_hz * (1.0 - low):
            row["verdict"] = "wrong rate"
            _rate_problem(spec, dev, v, best, exp_hz, "the faster of wall and bus time", e)
            return
        row["verdict"] = "ok (at least: the emulation also sends it on other clocks)"
        return
    if wall / exp_hz - 1.0 > tol or 1.0 - wall / exp_hz > low:
        row["verdict"] = "wrong rate"
        _rate_problem(spec, dev, v, wall, exp_hz, "wall time", e)
        return
    row["verdict"] = "ok"


def _problem(dev: DeviceSpec, v: _Verdicts, text: str) -> None:
    (v.problems if dev.expected or dev.key == "FW" else v.notes).append(text)


def _rate_problem(spec, dev, v, got, want, clock, e: Expect) -> None:
    _problem(dev, v, f"wrong rate: {spec.name} {_fmt_hz(got)} ({clock}), expected {_fmt_hz(want)} ({e.why})")


def _state_checks(dev: DeviceSpec, cat: Catalogue, listener: Listener, w: Window, v: _Verdicts, state: dict) -> None:
    """States and errors of one device from the watched signals (values from the DBC)."""
    from hal.protocol import DriveState, Fault, FwState, ImuStatus, NmtState

    fw_running = w.n_sync >= 2
    judge = _Judgement(dev, v)
    for spec in dev.messages:
        o = listener.obs.get(spec.frame_id)
        if o is None or not o.seen:
            continue
        for sig, values in o.seen.items():
            if dev.judge_signal is not None and dev.judge_signal(
                dev, sig, values, _last_value(o, sig, values), o.count, judge, state
            ):
                continue  # the profile's own signal
            if spec.role == "heartbeat" and dev.kind == "twip":
                latest = _last_value(o, sig, values)
                name = _enum_name(NmtState, latest)
                state["heartbeat"] = name
                if name == NmtState.STOPPED.name:
                    _problem(dev, v, f"stopped: {spec.name} State {name}")
                elif name.startswith("unknown"):
                    _problem(dev, v, f"in error: {spec.name} State {name} (not in the DBC's value table)")
            elif sig.endswith("_State") and spec.name.startswith("MotorFb_"):
                state["drive"] = _enum_name(DriveState, _last_value(o, sig, values))
                n_fault = values.get(int(DriveState.FAULT), 0)
                n_wd = values.get(int(DriveState.WATCHDOG_TRIPPED), 0)
                if n_fault:
                    _problem(dev, v, f"in error: {sig} {DriveState.FAULT.name} in {n_fault} of {o.count} frames")
                if n_wd:
                    text = f"{sig} {DriveState.WATCHDOG_TRIPPED.name} in {n_wd} of {o.count} frames"
                    if fw_running:
                        _problem(dev, v, "in error: " + text + " (commands lost while the firmware runs)")
                    else:
                        v.notes.append(text + ": no firmware commands it")
            elif sig.endswith("_Faults"):
                sigobj = cat.twip_db.get_message_by_name(spec.name).get_signal_by_name(sig)
                names = bit_names(sigobj)
                wd_bits = sum(b for b, n in names.items() if "watchdog" in n)
                union = 0
                for raw in values:
                    union |= raw
                state["faults"] = _bits_text(_last_value(o, sig, values), names)
                errs = union & ~wd_bits
                if errs:
                    frames = sum(n for raw, n in values.items() if raw & errs)
                    _problem(
                        dev,
                        v,
                        f"in error: {sig} 0x{errs:02X} {_bits_text(errs, names)} in {frames} of {o.count} frames",
                    )
                if union & wd_bits:
                    text = f"{sig} {_bits_text(union & wd_bits, names)}"
                    if fw_running:
                        _problem(dev, v, "in error: " + text + " (commands lost while the firmware runs)")
                    else:
                        v.notes.append(text + ": no firmware commands it")
            elif sig == "ImuMotion_Status":
                state["imu"] = _enum_name(ImuStatus, _last_value(o, sig, values))
                nf = values.get(int(ImuStatus.FAULT), 0)
                if nf:
                    _problem(dev, v, f"in error: {sig} {ImuStatus.FAULT.name} in {nf} of {o.count} frames")
                ns = values.get(int(ImuStatus.SATURATED), 0)
                if ns:
                    v.notes.append(f"{sig} {ImuStatus.SATURATED.name} in {ns} frames")
            elif sig == "FwStatus_State":
                name = _enum_name(FwState, _last_value(o, sig, values))
                state["firmware"] = name
                if name in (FwState.FAULT.name, FwState.ESTOP.name):
                    fault = _last_value(o, "FwStatus_Fault", o.seen.get("FwStatus_Fault", {}))
                    _problem(dev, v, f"in error: FwStatus_State {name}, FwStatus_Fault {_enum_name(Fault, fault)}")


def _last_value(o: Obs, sig: str, values: dict):
    """The last raw value of a watched signal in the window."""
    return o.latest.get(sig)


def _enum_name(enum, raw) -> str:
    if raw is None:
        return "-"
    try:
        return enum(int(raw)).name
    except ValueError:
        return f"unknown {raw}"


def evaluate(cat: Catalogue, listener: Listener, w: Window) -> dict:
    """The report: devices with their messages, states and verdicts; unknown IDs; problems."""
    devices_out = []
    problems: list[str] = []
    for dev in cat.devices:
        v = _Verdicts()
        state: dict[str, Any] = {}
        rows = []
        heard = 0
        for spec in dev.messages:
            if dev.kind == "serial-imu":
                o = listener.serial if listener.serial.count else None
            else:
                o = listener.obs.get(spec.frame_id)
            if o is not None and o.count and spec.role != "command":
                heard += o.count
        for spec in dev.messages:
            o = (listener.serial if listener.serial.count else None) if dev.kind == "serial-imu" else None
            if dev.kind != "serial-imu":
                o = listener.obs.get(spec.frame_id)
            if o is None and spec.expect is None:
                continue
            row: dict[str, Any] = {"name": spec.name, "id": spec.frame_id if spec.frame_id >= 0 else None}
            if o is not None and o.remote:
                row["remote_requests"] = o.remote
            if spec.expect is not None:
                row["expected"] = spec.expect.why
            # a device not heard at all is judged once, as missing, not message by message
            _judge_rate(spec, o, w, dev, v if heard else _Verdicts(), row)
            rows.append(row)
        status = "present" if heard else "missing"
        if dev.kind == "serial-imu":
            status = _serial_verdict(dev, listener, w, v, rows)
        else:
            if dev.judge_device is not None:  # the profile's verdict on the device as a whole
                status = dev.judge_device(dev, listener.count_of, w.n_sync, heard, _Judgement(dev, v), rows) or status
            _state_checks(dev, cat, listener, w, v, state)
        if dev.expected and status == "missing" and dev.kind != "serial-imu":
            names = ", ".join(s.name for s in dev.messages if s.expect is not None and s.role != "command")
            v.problems.insert(0, f"missing: nothing heard from it (expected {names})")
        elif dev.expected and status == "present":
            # only a heartbeat while the firmware's Sync asks for feedback
            absent = [r["name"] for r in rows if r.get("verdict") == "none" and r.get("clock") == "bus"]
            if absent:
                hb = [r["name"] for r in rows if r.get("count")]
                what = "only its " + ", ".join(hb) if hb else "nothing else"
                v.problems.insert(
                    0, f"silent: {what}, no {', '.join(absent)} although the firmware's Sync is on the bus"
                )
        if not dev.expected and heard and (dev.key.startswith("DRV_") or dev.key == "IMU"):
            v.problems.append(f"not in the robot file: {dev.key} frames on the bus ({dev.what})")
        if not dev.expected and not heard:
            continue
        if v.problems:
            verdict = "problem"
        elif dev.expected and status == "present":
            verdict = "healthy"
        else:
            verdict = status
        devices_out.append(
            {
                "name": dev.key,
                "profile": dev.profile,
                "what": dev.what,
                "expected": dev.expected,
                "status": status,
                "verdict": verdict,
                "state": state,
                "messages": rows,
                "problems": v.problems,
                "notes": v.notes,
            }
        )
        problems += [f"{dev.key}: {p}" for p in v.problems]
    unknown = []
    for (aid, ext), o in sorted(listener.unknown.items()):
        hint = _unknown_hint(cat, aid, o)
        unknown.append(
            {
                "id": aid,
                "extended": ext,
                "count": o.count,
                "wall_hz": _wall_rate(o),
                "lengths": sorted(o.lengths),
                **({"hint": hint} if hint else {}),
            }
        )
    return {"devices": devices_out, "unknown": unknown, "problems": problems}


def _unknown_hint(cat: Catalogue, aid: int, o: Obs) -> str | None:
    """What an unknown ID may be: a device of the catalogue misconfigured (its profile's hint)."""
    first = (o.seen.get("byte0") or {}).keys()
    for d in cat.devices:
        hint = d.hint(d, aid, o.lengths, first) if d.hint is not None else None
        if hint:
            return hint
    return None


def _serial_verdict(dev, listener: Listener, w: Window, v: _Verdicts, rows) -> str:
    st = listener.serial_stats
    if st.get("problem"):
        v.problems.append(st["problem"])
        return "missing"
    if st.get("note"):
        v.notes.append(st["note"])
        return "unverified"
    if not st.get("bytes"):
        if w.sim_present and w.n_sync < 2:
            v.notes.append(
                "no bytes: not expected without the firmware (the emulation writes on the simulator's clock, no Sync)"
            )
            return "unverified"
        v.problems.append(f"missing: no bytes from {dev.info['port']} in {w.wall_s:.1f} s")
        return "missing"
    v.notes.append(
        f"{st['bytes']} bytes, {st.get('frames', 0)} good frames, {st.get('checksum_errors', 0)} checksum errors, "
        f"{st.get('garbage_bytes', 0)} bytes between frames"
    )
    if not st.get("samples"):
        v.problems.append(
            f"in error: {st['bytes']} bytes but no valid {dev.profile} sample (wrong baud rate or profile?)"
        )
        return "present"
    if st.get("checksum_errors"):
        v.problems.append(f"in error: {st['checksum_errors']} frames with a wrong checksum")
    return "present"


# --------------------------------------------------------------------------------------------------
# the run


def diagnose(
    rf: Any,
    listen_s: float = DEFAULT_LISTEN_S,
    bus: Any = None,
    clock: Callable[[], float] = time.monotonic,
) -> dict:
    """Listen to the robot file's bus for ``listen_s`` seconds and judge what was heard (the report
    dict; ``report["exit"]`` is 0 or 1). ``bus``: an open bus to use instead (``twip doctor`` opens it
    first with :func:`open_listener`, so that a bus that cannot be opened is its exit 2; tests); it
    is not shut down here."""
    from hal.bus import BusOpenError

    cat = catalogue(rf)
    listener = Listener(cat)
    bus_info: dict[str, Any] = {k: v for k, v in rf.bus.kwargs().items()}
    bus_problems: list[str] = []
    bus_notes: list[str] = []
    own = bus is None
    if own:
        try:
            bus = open_listener(rf)
        except BusOpenError as exc:
            bus = None
            bus_problems.append(f"bus in error: {exc}")
    if bus is not None:
        bus_info["python_can"] = type(bus).__name__
        bus_info["channel_info"] = getattr(bus, "channel_info", None)
    iface = (rf.bus.interface or "").lower() or (type(bus).__name__ if bus is not None else "")
    socketcan = bus is not None and type(bus).__name__ == "SocketcanBus"
    channel = getattr(bus, "channel", None) if socketcan else None
    link0 = _ip_link(channel)[0] if socketcan and channel else None
    serial_dev = next((d for d in cat.devices if d.kind == "serial-imu"), None)
    port = parser = None
    if serial_dev is not None:
        port, parser, msg = open_serial(serial_dev)
        if msg is not None:
            listener.serial_stats[msg[0]] = msg[1]
    if bus is not None:
        _grow_buffer(bus, bus_notes)
    sock_drops0 = _drops(bus)
    state0 = bus_state_problems(bus) if bus is not None else ("-", [])
    t0 = clock()
    t_end = t0 + float(listen_s)
    buf = bytearray(4096)
    nbytes = 0
    try:
        while True:
            now = clock()
            if now >= t_end:
                break
            if bus is not None:
                msg = bus.recv(min(0.005 if port is not None else 0.1, t_end - now))
                if msg is not None:
                    listener.feed(msg, clock())
                    # what is already waiting, without the serial poll in between
                    for _ in range(64):
                        msg = bus.recv(0.0)
                        if msg is None:
                            break
                        listener.feed(msg, clock())
            else:
                time.sleep(min(0.005, max(0.0, t_end - now)))
            if port is not None:
                n = port.in_waiting
                if n:
                    got = port.readinto(memoryview(buf)[: min(n, len(buf))])
                    if got:
                        nbytes += got
                        k = parser.feed(buf, got)
                        if k:
                            listener.samples(k, clock())
    finally:
        t1 = clock()
        if port is not None:
            port.close()
    if port is not None:
        listener.serial_stats.update(
            bytes=nbytes,
            frames=parser.frames,
            samples=parser.samples,
            checksum_errors=parser.checksum_errors,
            garbage_bytes=parser.garbage_bytes,
        )
    # -- the bus itself ---------------------------------------------------------------------------
    if bus is not None:
        st_text, st_problems = bus_state_problems(bus)
        bus_info["state"] = st_text if not state0[1] else state0[0]
        bus_problems += state0[1] or st_problems
        if not socketcan and iface and "udp" in iface.lower():
            bus_notes.append("udp_multicast has no controller: no error frames, no bus state")
    if listener.error_frames:
        kinds: dict[str, int] = {}
        for _t, aid, data in listener.error_frames:
            k = error_frame_text(aid, data)
            kinds[k] = kinds.get(k, 0) + 1
        text = ", ".join(f"{k} x{n}" for k, n in sorted(kinds.items()))
        if set(kinds) == {"LOSTARB"}:
            bus_notes.append(f"error frames: {text} (arbitration lost: normal on a busy bus)")
        else:
            bus_problems.append(f"bus in error: {len(listener.error_frames)} error frames: {text}")
    if socketcan and channel:
        link1, how = _ip_link(channel)
        bus_info["link"] = link1
        bus_info["link_source"] = how
        p, n = link_report(link0, link1)
        bus_problems += p
        bus_notes += n
        bus_notes.append(
            "error frames are received (python-can's SocketcanBus sets CAN_RAW_ERR_FILTER to all classes "
            "unless ignore_rx_error_frames=True); bus errors need 'berr-reporting on' on the controller"
        )
    drops = _drops(bus)
    lost = drops - sock_drops0 if drops is not None and sock_drops0 is not None else 0
    if lost > 0:
        bus_notes.append(
            f"this listener lost {lost} frames (receive buffer overflow): rates may read low, and the "
            "low-side tolerance is widened by twice the lost fraction"
        )
    if own and bus is not None:
        bus.shutdown()
    # -- the devices ------------------------------------------------------------------------------
    sim = cat.device("SIM")
    sim_present = any(listener.obs.get(s.frame_id) is not None for s in sim.messages)
    periods = listener.periods
    period_us = max(periods, key=periods.get) if periods else None
    w = Window(
        t0,
        t1,
        listener.n_sync,
        period_us * 1e-6 if period_us else None,
        sim_present,
        1.0 / cat.rate_hz,
        lost / (lost + listener.frames) if lost > 0 else 0.0,
    )
    rep = evaluate(cat, listener, w)
    sync: dict[str, Any] | None = None
    if listener.n_sync:
        ticks = (listener.sync_last_tick - listener.sync_first_tick) if not listener.sync_restarts else None
        span = listener.sync_last_t - listener.sync_first_t
        sync = {
            "frames": listener.n_sync,
            "period_us": period_us,
            "periods": {str(k): c for k, c in periods.items()},
            "first_tick": listener.sync_first_tick,
            "last_tick": listener.sync_last_tick,
            "restarts": listener.sync_restarts,
            "bus_s": ticks * period_us * 1e-6 if ticks is not None and period_us else None,
            "wall_s": span,
            "ticks_per_wall_s": (listener.n_sync - 1) / span if span > 0 else None,
        }
        if sync["bus_s"] and span > 0:
            sync["bus_per_wall"] = sync["bus_s"] / span
        want_us = 1e6 / cat.rate_hz
        if period_us and abs(period_us - want_us) > 1.0:
            rep["problems"].insert(
                0,
                f"FW: wrong rate: Sync_PeriodUs {period_us} us, the robot file's rate_hz {cat.rate_hz:g} gives "
                f"{want_us:.0f} us",
            )
    problems = [f"bus: {p}" for p in bus_problems] + rep["problems"]
    return {
        "file": str(rf.path),
        "bus": {**bus_info, "problems": bus_problems, "notes": bus_notes},
        "listen_s": float(listen_s),
        "wall_s": w.wall_s,
        "frames": listener.frames,
        "sync": sync,
        "simulator": sim_present,
        "rate_hz": cat.rate_hz,
        "status_every": cat.status_every,
        "tolerance": TOLERANCE,
        "devices": rep["devices"],
        "unknown": rep["unknown"],
        "problems": problems,
        "exit": 1 if problems else 0,
    }


def _bus_kwargs(rf: Any) -> dict:
    kw = dict(rf.bus.kwargs())
    if (kw.get("interface") or "") == "udp_multicast":
        kw.setdefault("hop_limit", 0)  # kept on this host, as every twip program does
    return kw


def open_listener(rf: Any) -> Any:
    """The robot file's bus, opened as :func:`diagnose` listens to it (receive only).
    :raises hal.bus.BusOpenError: one line naming interface, channel and the reason."""
    from hal.bus import open_bus

    return open_bus(None, **_bus_kwargs(rf))


#: the listener's receive buffer: a lockstep simulation on udp_multicast brings bursts of tens of
#: thousands of frames per second
RCVBUF_BYTES = 16 << 20


def _grow_buffer(bus: Any, notes: list) -> None:
    try:
        from hal.sockstat import grow_rcvbuf, raw_socket

        sock = raw_socket(bus)
        if sock is not None:
            size, how = grow_rcvbuf(sock, RCVBUF_BYTES)
            if size < RCVBUF_BYTES:
                notes.append(f"receive buffer {size} bytes ({how})")
    except OSError:
        pass


def _drops(bus: Any) -> int | None:
    if bus is None:
        return None
    try:
        from hal.sockstat import kernel_drops, raw_socket

        return kernel_drops(raw_socket(bus))
    except Exception:  # noqa: BLE001 - informational only
        return None


# --------------------------------------------------------------------------------------------------
# text


def format_text(rep: dict) -> str:
    lines = []
    b = rep["bus"]
    where = ", ".join(f"{k} {b[k]}" for k in ("interface", "channel", "port", "bitrate") if b.get(k) is not None)
    lines.append(
        f"twip doctor: {rep['file']}: listened {rep['wall_s']:.1f} s on {where or 'the default bus'}, "
        f"{rep['frames']} frames"
    )
    s = rep["sync"]
    if s:
        txt = f"firmware clock: {s['frames']} Sync frames, period {s['period_us']} us"
        if s.get("bus_s"):
            txt += f", {s['bus_s']:.2f} s of bus time in {s['wall_s']:.2f} s of wall time"
            ratio = s.get("bus_per_wall")
            if ratio and abs(ratio - 1.0) > 0.1:
                txt += f" ({ratio:.2f}x: a lockstep simulation)"
        if s.get("restarts"):
            txt += f"; the tick went back {s['restarts']} times (the firmware restarted)"
        lines.append(txt)
    else:
        lines.append(
            "firmware clock: no Sync on the bus (no firmware running): messages that answer Sync are not expected"
        )
    if rep.get("simulator"):
        lines.append("simulator (SIM) on the bus: this is a simulation, not a robot")
    lines.append("")
    for d in rep["devices"]:
        head = f"{d['name']}  [{d['what']}]"
        exp = "expected" if d["expected"] else "not in the robot file's devices"
        st = ", ".join(f"{k} {v}" for k, v in d["state"].items())
        lines.append(f"{head}: {d['verdict'].upper() if d['verdict'] == 'problem' else d['verdict']} ({exp})")
        if st:
            lines.append(f"    state: {st}")
        for r in d["messages"]:
            rate = _fmt_hz(r.get("rate_hz"))
            clock = r.get("clock", "")
            want = ""
            if r.get("expected"):
                want = f"expected {_fmt_hz(r.get('expected_hz'))} ({r['expected']})"
            verdict = r.get("verdict", "")
            ident = f"0x{r['id']:03X}" if r.get("id") is not None else "serial"
            lines.append(
                f"    {ident} {r['name']:<34} {r.get('count', 0):>6} frames  {rate:>9} {clock:<5} "
                f"{want:<52} {verdict}".rstrip()
            )
        for p in d["problems"]:
            lines.append(f"    PROBLEM: {p}")
        for n in d["notes"]:
            lines.append(f"    note: {n}")
    for u in rep["unknown"]:
        ident = f"0x{u['id']:08X} (extended)" if u["extended"] else f"0x{u['id']:03X}"
        lines.append(f"unknown {ident}: {u['count']} frames, {_fmt_hz(u['wall_hz'])} wall, length {u['lengths']}")
        if u.get("hint"):
            lines.append(f"    note: {u['hint']}")
    lines.append("")
    lines.append(f"bus: state {b.get('state', '-')}")
    for p in b["problems"]:
        lines.append(f"    PROBLEM: {p}")
    for n in b["notes"]:
        lines.append(f"    note: {n}")
    lines.append("")
    if rep["problems"]:
        lines.append(f"{len(rep['problems'])} problem(s):")
        lines += [f"  {p}" for p in rep["problems"]]
    else:
        lines.append("every expected device present and healthy")
    return "\n".join(lines)
