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

import time
from typing import Any, Callable

# the catalogue's types, re-exported (twip doctor's API)
from hal.catalogue import TOLERANCE, DeviceSpec, Expect, MsgSpec, bit_names  # noqa: F401
from hal.link import (  # noqa: F401 - re-exported
    bus_state_problems,
    error_frame_text,
    ip_link,
    link_report,
    parse_ip_link,
)

from .doctor_catalogue import Catalogue, catalogue
from .doctor_judge import Window, evaluate
from .doctor_listen import Listener, Obs, open_serial, port_holders  # noqa: F401 - re-exported
from .doctor_report import format_text

__all__ = [
    "TOLERANCE",
    "DEFAULT_LISTEN_S",
    "Expect",
    "MsgSpec",
    "DeviceSpec",
    "Catalogue",
    "catalogue",
    "Listener",
    "Window",
    "bus_state_problems",
    "error_frame_text",
    "link_report",
    "parse_ip_link",
    "port_holders",
    "diagnose",
    "evaluate",
    "format_text",
    "bit_names",
]

DEFAULT_LISTEN_S = 3.0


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
    link0 = ip_link(channel)[0] if socketcan and channel else None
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
        link1, how = ip_link(channel)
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
