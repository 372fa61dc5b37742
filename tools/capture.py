"""The bus recorder's own process: take every frame off the socket first, write the logs after.

``python -m tools.capture --out DIR --interface udp_multicast --channel G --port P`` (or
``--interface socketcan --channel vcan0``) listens on the bus, never sends, and on SIGTERM/SIGINT
(a stop: the nodes have ended) or SIGHUP (its parent died: ``twip run`` starts it with
``PR_SET_PDEATHSIG`` = SIGHUP) drains the socket, then writes ``bus.log`` (candump ``-L``) and
``bus.blf`` with python-can's writers and ``capture.json`` (what it holds and what it knows it lost).
After a SIGHUP the nodes are still ending (they were told by their own PR_SET_PDEATHSIG): with
``--await-file`` (the nodes' report files, each written after its node's last frame) it records
until they all exist (at most ``--await-s``), otherwise until 2.5 s without a frame.

Why a process of its own, and why two phases (docs/record.md has the measurements):

* A lockstep run sends about 40,000 frames/s. python-can's ``recv`` with msgpack decoding and the
  two writers cost about 10-15 us a frame in Python: more than the share of a CPU a logger gets on
  a loaded two-core machine, so the kernel's receive queue filled and dropped frames (in
  the first recorder: down to 46 % of a run). Here the receive loop only takes the datagram (python-can's own
  ``recv``, without decoding) and appends it to a raw file: a few microseconds a frame. Decoding
  (python-can's ``unpack_message``) and writing the logs happen once the run is over.
* A process of its own shares no interpreter lock with ``twip run``'s threads, and it still writes
  the logs when ``twip run`` is killed (``PR_SET_PDEATHSIG``: its parent's death is a SIGHUP).
* The receive buffer is enlarged (``SO_RCVBUFFORCE`` as root, else ``SO_RCVBUF`` up to
  ``net.core.rmem_max``) so that a stall of the recorder (these machines' vCPUs stop for 50-140
  ms) is absorbed. What the kernel dropped anyway is read from the socket's own drop counter
  (``SO_MEMINFO``'s ``SKMEMINFO_DROPS``, the counter ``SO_RXQ_OVFL`` reports per frame and
  ``candump -d`` prints) and reported, as are the peak queue fill and the buffer size.

The frames' timestamps are the kernel's receive times (``SO_TIMESTAMPNS``, set by python-can),
whenever the loop reads them. The raw file (``bus.raw``, removed once both logs are written) is a
sequence of records ``<d ts_s><B kind><H length>`` + payload, kind 0 python-can's msgpack form of a
``can.Message`` (``can.interfaces.udp_multicast.utils.pack_message``): a udp_multicast datagram as
received, a SocketCAN frame as python-can's ``recv`` built it, packed. Decoding is python-can's
``unpack_message`` in both cases.

``--ignore-id ID`` (socketcan only): frames with that ID are kept out of the record by the kernel
(an inverted ``CAN_RAW_FILTER``, several joined with ``CAN_RAW_JOIN_FILTERS``): a declared
foreign sender, e.g. a ``cangen`` flood, would otherwise cost the recorder its CPU on a slow
machine and the record its completeness. The summary names them (``ignored_ids``); the count of
frames on the interface is the kernel's (``/sys/class/net/DEV/statistics/tx_packets``).

Test hooks (environment): ``TWIP_CAPTURE_STALL=FRAMES:SECONDS`` stops reading for SECONDS after
FRAMES frames, once (a recorder that cannot keep up, to see a run fail with the loss named).
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import signal
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Any

import can

from hal.reportfile import write_report_file
from hal.sockstat import MEMINFO_DROPS, MEMINFO_RMEM_ALLOC, grow_rcvbuf, meminfo, raw_socket

__all__ = ["RAW_NAME", "SUMMARY_NAME", "DEFAULT_RCVBUF", "main", "convert", "raw_socket"]

RAW_NAME = "bus.raw"
SUMMARY_NAME = "capture.json"
DEFAULT_RCVBUF = 32 << 20  # bytes asked for; the kernel doubles it for its bookkeeping
_HDR = struct.Struct("<dBH")
KIND_MSGPACK = 0  # python-can's msgpack form of a Message (udp_multicast's datagram)
#: a SocketCAN record as the kernel gave it: recvmsg flags (u32), the SO_TIMESTAMPNS timespec, then
#: the struct can_frame / canfd_frame; turned into a Message by python-can's own capture_message
KIND_CANFRAME = 1
_CF_HDR = struct.Struct("<I")


def _stall_hook() -> tuple[int, float] | None:
    text = os.environ.get("TWIP_CAPTURE_STALL")
    if not text:
        return None
    try:
        frames, seconds = text.split(":")
        return int(frames), float(seconds)
    except ValueError:
        raise SystemExit(f"twip capture: TWIP_CAPTURE_STALL must be FRAMES:SECONDS, got {text!r}") from None


#: the sleep when the socket is empty: as long as the receive buffer holds a quarter of, at the
#: lockstep peak, but 1 to 20 ms. Every wake-up costs the nodes time: in the emulated machine of
#: ``make test-vcan`` a 1 ms poll halved the lockstep speed (real-time factor 0.143 against 0.216
#: at 10 ms and 0.226 at 50 ms, ``ramp-climb`` over vcan0), while a stock 208 KiB buffer without
#: root holds about 10 ms of frames.
POLL_MIN_S, POLL_MAX_S = 0.001, 0.020
PEAK_FRAMES_PER_S = 40_000  # lockstep, this project's fastest runs (docs/record.md)
BYTES_PER_QUEUED_FRAME = 1024  # kernel accounting (skb truesize) of one small frame, about


def poll_interval(rcvbuf_bytes: int) -> float:
    """The empty-socket sleep for a receive buffer of ``rcvbuf_bytes`` (see :data:`POLL_MIN_S`)."""
    hold_s = rcvbuf_bytes / (PEAK_FRAMES_PER_S * BYTES_PER_QUEUED_FRAME)
    return min(POLL_MAX_S, max(POLL_MIN_S, hold_s / 4))


class Capture:
    """The receive loop of one bus into a raw file (see the module docstring)."""

    def __init__(
        self,
        bus: Any,
        raw_path: Path,
        rcvbuf: int = DEFAULT_RCVBUF,
        poll_s: float | None = None,
        ignore_ids: tuple[int, ...] = (),
    ) -> None:
        self.bus = bus
        self.raw_path = Path(raw_path)
        self.poll_s = poll_s
        self.stop_requested = False
        self.parent_died = False  # SIGHUP (PR_SET_PDEATHSIG): the nodes are still ending
        self.await_files: tuple[Path, ...] = ()  # after a SIGHUP: record until these exist
        self.await_s = 30.0
        self.awaited: str | None = None  # what the stop waited for (the summary's "stop")
        self.parent_pid = os.getppid()
        self.frames = 0
        self.peak_queue_bytes = 0
        name = type(bus).__name__
        self.sock = raw_socket(bus)
        if name == "UdpMulticastBus":
            self._take = self._take_udp
        elif name == "SocketcanBus":
            self._take = self._take_socketcan
            from can.interfaces.socketcan import constants
            from can.interfaces.socketcan.socketcan import RECEIVED_ANCILLARY_BUFFER_SIZE, RECEIVED_TIMESTAMP_STRUCT

            self._mtu, self._ancsize = constants.CANFD_MTU, RECEIVED_ANCILLARY_BUFFER_SIZE
            self._ts_struct = RECEIVED_TIMESTAMP_STRUCT
            self._ts_zero = bytes(RECEIVED_TIMESTAMP_STRUCT.size)
            self._recvmsg = self.sock.recvmsg if self.sock is not None else None
        else:
            raise ValueError(f"the recorder process reads udp_multicast or socketcan, not {name}")
        if self.sock is None:
            raise ValueError(f"no socket found under the {name} bus")
        self.ignored_ids = tuple(int(i) for i in ignore_ids)
        if self.ignored_ids:
            if name != "SocketcanBus":
                raise ValueError("--ignore-id needs socketcan (a kernel receive filter)")
            ignore_in_kernel(self.sock, self.ignored_ids)
        self.rcvbuf_bytes, self.rcvbuf_how = grow_rcvbuf(self.sock, rcvbuf)
        if self.poll_s is None:
            self.poll_s = poll_interval(self.rcvbuf_bytes)
        self.sock.setblocking(False)  # python-can selects before reading; we read until empty
        mi = meminfo(self.sock)
        self.drops_at_start = mi[MEMINFO_DROPS] if mi else None

    # one frame off the socket into the file; False when the queue is empty
    def _take_udp(self, write) -> bool:
        got = self.bus._multicast.recv(0.0)  # python-can: select, recvmsg, SO_TIMESTAMPNS
        if got is None:
            return False
        data, _addr, ts = got
        write(_HDR.pack(ts, KIND_MSGPACK, len(data)))
        write(data)
        return True

    def _take_socketcan(self, write) -> bool:
        # the frame as python-can's capture_message reads it (recvmsg with the SO_TIMESTAMPNS
        # ancillary data), stored raw: no Message, no packing here, so the recorder keeps up on a
        # slow machine; :func:`_decoder` hands the record to capture_message at conversion
        try:
            frame, anc, flags, _addr = self._recvmsg(self._mtu, self._ancsize)
        except BlockingIOError:
            return False
        ts_raw = anc[0][2] if anc else self._ts_zero
        sec, ns = self._ts_struct.unpack_from(ts_raw)
        write(_HDR.pack(sec + ns * 1e-9, KIND_CANFRAME, 4 + len(ts_raw) + len(frame)))
        write(_CF_HDR.pack(flags))
        write(ts_raw)
        write(frame)
        return True

    def _drain(self, write, limit: int | None = None) -> int:
        n = 0
        take = self._take
        while (limit is None or n < limit) and take(write):
            n += 1
        self.frames += n
        return n

    def run(self) -> None:
        """Read until a stop is requested, then until the queue has stayed empty for 50 ms."""
        stall = _stall_hook()
        sock = self.sock
        with open(self.raw_path, "wb", buffering=1 << 20) as f:
            write = f.write
            while not self.stop_requested:
                mi = meminfo(sock)
                if mi is not None and mi[MEMINFO_RMEM_ALLOC] > self.peak_queue_bytes:
                    self.peak_queue_bytes = mi[MEMINFO_RMEM_ALLOC]
                if stall is not None and self.frames >= stall[0]:
                    time.sleep(stall[1])  # test hook: a recorder that cannot keep up
                    stall = None
                if not self._drain(write, None if stall is None else max(1, stall[0] - self.frames)):
                    time.sleep(self.poll_s)
            # twip run stops the recorder once both nodes have ended: 50 ms without a frame is the end.
            # When the parent died instead (SIGKILL of twip run: all three told by PR_SET_PDEATHSIG at
            # once) the nodes are still ending: the firmware's tick in flight waits up to its lockstep
            # timeout (1 s) for a simulator that has stopped, then sends zero torque, its status and
            # the STOPPED heartbeat. Those frames are the run's too: record until each node's report
            # file exists (written after its last frame), else until 2.5 s without a frame. The
            # parent's death is the SIGHUP, never getppid(): that still names a parent whose threads
            # are exiting when the first PR_SET_PDEATHSIG comes (tools/procs.py), and a 50 ms drain
            # then lost the firmware's last tick in about one kill in five
            orphan = self.parent_died or os.getppid() != self.parent_pid
            quiet_polls = 5
            if orphan and self.await_files:
                t_end = time.monotonic() + self.await_s
                while not all(p.exists() for p in self.await_files) and time.monotonic() < t_end:
                    self._drain(write)
                    time.sleep(0.01)
                missing = [p.name for p in self.await_files if not p.exists()]
                self.awaited = "parent died; " + (
                    f"{', '.join(missing)} not written within {self.await_s:g} s" if missing else "report files written"
                )
            elif orphan:
                quiet_polls = 250
                self.awaited = "parent died; 2.5 s without a frame"
            else:
                self.awaited = "stopped by the parent"
            quiet = 0
            while quiet < quiet_polls:
                quiet = 0 if self._drain(write) else quiet + 1
                time.sleep(0.01)

    def kernel_drops(self) -> int | None:
        mi = meminfo(self.sock)
        if mi is None or self.drops_at_start is None:
            return None
        return mi[MEMINFO_DROPS] - self.drops_at_start


#: linux/can.h and linux/can/raw.h
CAN_INV_FILTER = 0x20000000
CAN_EFF_FLAG = 0x80000000
CAN_SFF_MASK = 0x7FF
CAN_RAW_JOIN_FILTERS = 6


def ignore_in_kernel(sock: socket.socket, ids: tuple[int, ...]) -> None:
    """Accept every frame but these standard IDs, in the kernel: one inverted filter per ID
    (``can_id | CAN_INV_FILTER``, mask the 11-bit ID and the EFF flag); with more than one, the
    filters must all match (``CAN_RAW_JOIN_FILTERS``, Linux 4.1), not any."""
    mask = CAN_SFF_MASK | CAN_EFF_FLAG
    for i in ids:
        if not 0 <= i <= CAN_SFF_MASK:
            raise ValueError(f"--ignore-id: a standard 11-bit ID, got 0x{i:X}")
    packed = b"".join(struct.pack("=II", i | CAN_INV_FILTER, mask) for i in ids)
    if len(ids) > 1:
        sock.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_JOIN_FILTERS, 1)
    sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, packed)


def read_raw(path: Path):
    """(timestamp, kind, payload) of each record of a raw capture file; a torn last record (the
    process killed while writing) ends the iteration."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            off, hdr = 0, _HDR.size
            while off + hdr <= size:
                ts, kind, n = _HDR.unpack_from(buf, off)
                off += hdr
                if off + n > size:
                    return
                yield ts, kind, buf[off : off + n]
                off += n


class _Recorded:
    """A socket whose one ``recvmsg`` returns a recorded SocketCAN record, for python-can's
    ``capture_message``: the Message is built by python-can exactly as it would have been live."""

    __slots__ = ("record",)

    def __init__(self, record) -> None:
        self.record = record

    def recvmsg(self, _bufsize, _ancbufsize):
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import RECEIVED_TIMESTAMP_STRUCT

        rec = bytes(self.record)
        (flags,) = _CF_HDR.unpack_from(rec)
        ts_len = RECEIVED_TIMESTAMP_STRUCT.size  # struct timespec, as the recorder stored it
        ts_raw, frame = rec[4 : 4 + ts_len], rec[4 + ts_len :]
        return frame, [(socket.SOL_SOCKET, constants.SO_TIMESTAMPNS, ts_raw)], flags, None


def _decoder(kind: int):
    if kind == KIND_MSGPACK:
        from can.interfaces.udp_multicast.utils import unpack_message

        return lambda ts, data: unpack_message(data, replace={"timestamp": ts})
    if kind == KIND_CANFRAME:
        from can.interfaces.socketcan.socketcan import capture_message

        return lambda _ts, data: capture_message(_Recorded(data))
    raise ValueError(f"unknown record kind {kind}")


def convert(raw_path: Path, log_path: Path, blf_path: Path, channel: str) -> dict:
    """Write the candump and BLF logs from a raw capture with python-can's writers. Returns
    ``frames``, ``per_id`` (frames per arbitration ID, hex keys) and ``undecodable``."""
    per_id: dict[int, int] = {}
    frames = bad = 0
    decoders: dict[int, Any] = {}
    writers = [can.CanutilsLogWriter(log_path, channel=channel), can.BLFWriter(blf_path, channel=1)]
    try:
        for ts, kind, data in read_raw(raw_path):
            dec = decoders.get(kind) or decoders.setdefault(kind, _decoder(kind))
            try:
                msg = dec(ts, data)
            except Exception:  # noqa: BLE001 - counted: a datagram that is no CAN frame
                bad += 1
                continue
            msg.channel = channel
            frames += 1
            per_id[msg.arbitration_id] = per_id.get(msg.arbitration_id, 0) + 1
            for w in writers:
                w.on_message_received(msg)
    finally:
        for w in writers:
            w.stop()
    return {"frames": frames, "undecodable": bad, "per_id": {f"0x{i:X}": n for i, n in sorted(per_id.items())}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.capture",
        description="Record a bus (udp_multicast or socketcan) without losing frames: raw first, "
        "candump and BLF logs on SIGTERM/SIGINT. Prints one JSON line when ready and "
        "one with the summary (also in capture.json) at the end.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="directory for bus.log, bus.blf, capture.json")
    p.add_argument("--interface", required=True, choices=("udp_multicast", "socketcan"))
    p.add_argument("--channel", required=True, help="udp_multicast group or SocketCAN device")
    p.add_argument("--port", type=int, help="udp_multicast UDP port")
    p.add_argument("--log-channel", default="can0", help="channel name written into the logs (default can0)")
    p.add_argument(
        "--rcvbuf",
        type=int,
        default=DEFAULT_RCVBUF,
        metavar="BYTES",
        help=f"receive buffer to ask for (default {DEFAULT_RCVBUF >> 20} MiB)",
    )
    p.add_argument(
        "--poll-ms",
        type=float,
        default=float(os.environ["TWIP_CAPTURE_POLL_MS"]) if os.environ.get("TWIP_CAPTURE_POLL_MS") else None,
        metavar="MS",
        help="sleep this long when the socket is empty (default: from the receive buffer granted, 1 to "
        "20 ms; or TWIP_CAPTURE_POLL_MS); the buffer holds what comes meanwhile",
    )
    p.add_argument(
        "--ignore-id",
        action="append",
        type=lambda v: int(v, 0),
        default=[],
        metavar="ID",
        help="socketcan: keep frames with this standard ID out of the record, in the kernel (a declared "
        "foreign sender such as a cangen flood); repeatable",
    )
    p.add_argument("--keep-raw", action="store_true", help="keep bus.raw after the logs are written")
    p.add_argument(
        "--await-file",
        action="append",
        default=[],
        metavar="PATH",
        help="a node's report file: after a SIGHUP (the parent died) record until every one exists; repeatable",
    )
    p.add_argument(
        "--await-s",
        type=float,
        default=30.0,
        metavar="S",
        help="after a SIGHUP, wait at most this long for the --await-file files (default 30)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from hal.bus import BusConfig, open_bus

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    if args.interface == "udp_multicast":
        extra = {"hop_limit": 0, **({"port": args.port} if args.port else {})}
    cfg = BusConfig(args.interface, args.channel, None, extra)
    cap: Capture | None = None
    stop = []  # a stop that came before the Capture existed

    def on_signal(signum, _frame):  # may come more than once (PR_SET_PDEATHSIG, tools/procs.py)
        stop.append(signum)
        if cap is not None:
            cap.stop_requested = True
            cap.parent_died = cap.parent_died or signum == signal.SIGHUP

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    t0 = time.monotonic()
    errors: list[str] = []
    try:
        bus = open_bus(cfg)
    except Exception as exc:  # noqa: BLE001 - one line for the parent
        print(json.dumps({"error": str(exc)}), flush=True)
        return 2
    try:
        try:
            cap = Capture(
                bus,
                out / RAW_NAME,
                rcvbuf=args.rcvbuf,
                poll_s=None if args.poll_ms is None else args.poll_ms * 1e-3,
                ignore_ids=tuple(args.ignore_id),
            )
        except (ValueError, OSError) as exc:
            print(json.dumps({"error": str(exc)}), flush=True)
            return 2
        cap.stop_requested = bool(stop)
        cap.parent_died = signal.SIGHUP in stop
        cap.await_files = tuple(Path(f) for f in args.await_file)
        cap.await_s = args.await_s
        print(
            json.dumps({"ready": {"pid": os.getpid(), "rcvbuf_bytes": cap.rcvbuf_bytes, "rcvbuf_how": cap.rcvbuf_how}}),
            flush=True,
        )
        try:
            cap.run()
        except Exception as exc:  # noqa: BLE001 - still write what was taken
            errors.append(f"receive: {type(exc).__name__}: {exc}")
        drops = cap.kernel_drops()
    finally:
        bus.shutdown()
    t1 = time.monotonic()
    summary: dict[str, Any] = {
        "captured": cap.frames,
        "kernel_drops": drops,
        "rcvbuf_bytes": cap.rcvbuf_bytes,
        "rcvbuf_how": cap.rcvbuf_how,
        "poll_ms": round(cap.poll_s * 1e3, 3),
        "ignored_ids": [f"0x{i:X}" for i in cap.ignored_ids],
        "peak_queue_bytes": cap.peak_queue_bytes,
        "receive_s": round(t1 - t0, 3),
        "stop": cap.awaited,
    }
    try:
        summary.update(convert(out / RAW_NAME, out / "bus.log", out / "bus.blf", args.log_channel))
        if not args.keep_raw:
            (out / RAW_NAME).unlink()
    except Exception as exc:  # noqa: BLE001
        errors.append(f"writing the logs: {type(exc).__name__}: {exc} (the raw capture is kept in {out / RAW_NAME})")
    summary["write_s"] = round(time.monotonic() - t1, 3)
    summary["errors"] = errors
    # atomically (a temporary file renamed): whoever waits for capture.json never reads half of it
    write_report_file(str(out / SUMMARY_NAME), json.dumps(summary, indent=2))
    try:
        print(json.dumps({"summary": summary}), flush=True)
    except OSError:  # the parent is gone (killed): capture.json holds the summary
        pass
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
