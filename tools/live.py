"""The bus, live, over Foxglove's WebSocket protocol (``twip live``, docs/visualize.md).

A process of its own that listens on the bus the way candump does and serves what it hears with
foxglove-sdk's WebSocket server: the same channels as ``twip export --mcap`` (:mod:`tools.export`),
``/can/<Message>`` decoded by cantools against the DBC and ``/can/raw``. ``/can/raw`` is advertised
at start; a DBC message's channel when its first frame is heard (a bus carries the messages of its
devices, not every message of the DBC), so each advertised channel has data.

It never sends: the bus is held by :class:`ListenOnly`, which has no ``send``; the firmware and
the simulator have no network code and do not know it is there. The one exception is opt-in:
``twip live --tune`` also serves the firmware's parameters to Foxglove's Parameters panel
(:mod:`tools.tune.foxglove`, docs/tune.md) through a client with a bus of its own that sends
ParamReq only, under the rule of :mod:`tools.foxglove_access` (a token off loopback); the bus the
view listens on stays :class:`ListenOnly`. A frame is decoded only while a
client is subscribed to its channel (``Channel.has_sinks``); ``max_rate_hz`` thins each channel to
at most that many messages per second (0: every frame). A live view shows now: a frame that waited
in this process's socket longer than ``max_lag_s`` (its kernel receive time against the clock) is
counted in ``late`` and not published, so a listener that falls behind (a lockstep run brings
40,000 frames/s to a shared machine) skips ahead instead of lagging further. Its socket keeps the
system's default receive buffer (unlike the recorder's 32 MiB): a listener that falls behind loses
the newest frames to the kernel (counted in ``kernel_drops``) rather than queueing seconds of
them, so what it shows is at most a buffer's worth (milliseconds) late. The run's nodes and the recorder have
sockets of their own and lose nothing by either. A complete record is ``twip export --mcap``'s.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from .export import RAW_SCHEMA, RAW_SCHEMA_NAME, RAW_TOPIC, BusSignals, raw_json

__all__ = ["ListenOnly", "LiveServer", "LiveStats", "serve", "spawn", "bus_options"]


class ListenOnly:
    """A python-can bus this process can only read from: ``recv`` and ``shutdown``, no ``send``."""

    __slots__ = ("_bus", "_drops0")

    def __init__(self, bus: can.BusABC) -> None:
        from hal.sockstat import kernel_drops, raw_socket

        self._bus = bus
        self._drops0 = kernel_drops(raw_socket(bus))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def rcvbuf(self) -> int | None:
        """The socket's receive buffer in bytes (udp_multicast, socketcan), None where unknown."""
        import socket

        from hal.sockstat import raw_socket

        sock = raw_socket(self._bus)
        return None if sock is None else sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def kernel_drops(self) -> int | None:
        from hal.sockstat import kernel_drops, raw_socket

        now = kernel_drops(raw_socket(self._bus))
        return None if now is None or self._drops0 is None else now - self._drops0

    @property
    def channel_info(self) -> str:
        return str(getattr(self._bus, "channel_info", ""))

    def shutdown(self) -> None:
        self._bus.shutdown()


@dataclass
class LiveStats:
    frames: int = 0  # frames heard
    published: int = 0  # messages handed to the server (all channels)
    decode_errors: int = 0  # frames of a DBC ID cantools refused (raw only)
    unknown: int = 0  # frames of IDs without a DBC entry (raw only)
    late: int = 0  # frames heard more than max_lag_s after they arrived: not published (catching up)
    lag_ms_max: float = 0.0  # the longest a published frame waited in this process's socket
    channels: int = 1  # advertised (raw included)
    kernel_drops: int | None = None
    per_channel: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class LiveServer:
    """Serve ``bus`` (a :class:`ListenOnly`) as Foxglove channels of ``signals`` on ``host:port``.

    ``start()`` opens the WebSocket server (``port`` 0: any free port, then ``.port``); ``run(stop)``
    reads the bus until the event ``stop`` is set; ``close()`` stops the server.
    """

    def __init__(
        self,
        bus: ListenOnly,
        signals: BusSignals,
        host: str = "127.0.0.1",
        port: int = 8765,
        max_rate_hz: float = 0.0,
        name: str = "twip live",
        max_lag_s: float = 0.25,
        tune: Any = None,
    ) -> None:
        import foxglove

        self.bus = bus
        self.signals = signals
        self.host = host
        self.want_port = int(port)
        self.min_gap_ns = int(1e9 / max_rate_hz) if max_rate_hz and max_rate_hz > 0 else 0
        self.name = name
        self.max_lag_ns = int(max_lag_s * 1e9) if max_lag_s and max_lag_s > 0 else 0
        self.stats = LiveStats()
        self._ctx = foxglove.Context()
        self._server = None
        self._chans: dict[str, Any] = {}
        self._last: dict[str, int] = {}
        self._raw = None
        self._dumps = json.JSONEncoder(separators=(",", ":")).encode
        self.tune = tune  # tools.tune.foxglove.TuneParameters (twip live --tune), or None: listen-only

    # ---------------------------------------------------------------- channels

    def _channel(self, topic: str, schema_name: str, schema: dict, metadata: dict[str, str]):
        import foxglove

        ch = foxglove.Channel(
            topic,
            schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=self._dumps(schema).encode()),
            message_encoding="json",
            context=self._ctx,
            metadata=metadata,
        )
        self._chans[topic] = ch
        self.stats.channels = len(self._chans)
        return ch

    def start(self) -> int:
        import foxglove

        self._raw = self._channel(RAW_TOPIC, RAW_SCHEMA_NAME, RAW_SCHEMA, {"description": "every frame heard"})
        kw: dict[str, Any] = {}
        if self.tune is not None:  # the parameters capability: the one way this server changes the robot
            kw = {
                "capabilities": self.tune.capabilities(),
                "server_listener": self.tune,
                "services": self.tune.services(),
                "supported_encodings": ["json"],
            }
        self._server = foxglove.start_server(
            name=self.name, host=self.host, port=self.want_port, context=self._ctx, **kw
        )
        if self.tune is not None:
            self.tune.attach(self._server)
        return self.port

    @property
    def port(self) -> int:
        return int(self._server.port) if self._server is not None else self.want_port

    # ---------------------------------------------------------------- the loop

    def handle(self, frame: can.Message) -> None:
        st = self.stats
        st.frames += 1
        entry = None if (frame.is_error_frame or frame.is_remote_frame) else self.signals.entry(frame)
        now_ns = time.time_ns()
        wall_ns = int(frame.timestamp * 1e9) if frame.timestamp else now_ns
        lag_ns = now_ns - wall_ns
        if self.max_lag_ns and lag_ns > self.max_lag_ns:
            # behind the bus: skip to the frames of now (a live view, not a record), but advertise
            st.late += 1
            if entry is not None and entry.topic not in self._chans:
                self._channel(entry.topic, entry.name, entry.schema, entry.metadata())
            return
        if lag_ns > st.lag_ms_max * 1e6:
            st.lag_ms_max = round(lag_ns / 1e6, 3)
        decoded = tried = False
        if entry is not None:
            ch = self._chans.get(entry.topic)
            if ch is None:
                ch = self._channel(entry.topic, entry.name, entry.schema, entry.metadata())
            if ch.has_sinks() and self._due(entry.topic, wall_ns):
                _, d = self.signals.decode(frame)
                tried = True
                if d is None:
                    st.decode_errors += 1
                else:
                    decoded = True
                    ch.log(self._dumps(d).encode(), log_time=wall_ns)
                    st.published += 1
                    st.per_channel[entry.topic] = st.per_channel.get(entry.topic, 0) + 1
        elif not (frame.is_error_frame or frame.is_remote_frame):
            st.unknown += 1
        raw = self._raw
        if raw.has_sinks() and self._due(RAW_TOPIC, wall_ns):
            if entry is not None and not tried:  # not decoded for a client: say whether it decodes
                decoded = self.signals.decode(frame)[1] is not None
            raw.log(raw_json(frame, entry, decoded), log_time=wall_ns)
            st.published += 1
            st.per_channel[RAW_TOPIC] = st.per_channel.get(RAW_TOPIC, 0) + 1

    def _due(self, topic: str, t_ns: int) -> bool:
        if not self.min_gap_ns:
            return True
        last = self._last.get(topic)
        if last is not None and t_ns - last < self.min_gap_ns:
            return False
        self._last[topic] = t_ns
        return True

    def run(self, stop: threading.Event, duration_s: float | None = None) -> LiveStats:
        t_end = None if duration_s is None else time.monotonic() + duration_s
        recv = self.bus.recv
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            frame = recv(0.2)
            if frame is not None:
                self.handle(frame)
        self.stats.kernel_drops = self.bus.kernel_drops()
        return self.stats

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None


def serve(
    bus_kwargs: dict,
    signals: BusSignals,
    host: str,
    port: int,
    max_rate_hz: float = 0.0,
    duration_s: float | None = None,
    out=None,
    err=None,
    max_lag_s: float = 0.25,
    tune: Any = None,
) -> LiveStats:
    """``twip live``: open the bus receive-only, serve until SIGINT/SIGTERM or ``duration_s``.

    Prints ``{"ready": {...}}`` (the URL, the bus) on ``out`` once the server listens, and
    ``{"live": {...}}`` (:class:`LiveStats`) when it ends. ``tune``: the parameters
    (:class:`tools.tune.foxglove.TuneParameters`, with its own bus to send on), or None.
    """
    import sys

    from hal.bus import open_bus

    out = out or sys.stdout
    err = err or sys.stderr
    bus = ListenOnly(open_bus(None, **bus_kwargs))
    stop = threading.Event()
    server = None
    old = {}

    def _stop(signum, frame):
        stop.set()

    try:
        buf = bus.rcvbuf()
        server = LiveServer(bus, signals, host, port, max_rate_hz, max_lag_s=max_lag_s, tune=tune)
        p = server.start()
        for s in (signal.SIGTERM, signal.SIGINT):
            old[s] = signal.signal(s, _stop)
        url = f"ws://{host}:{p}"
        where = " ".join(f"{k}={v}" for k, v in sorted(bus_kwargs.items())) or "python-can's configured bus"
        ready = {"ws": url, "port": p, "bus": where, "rcvbuf": buf, "dbc_messages": len(signals.entries)}
        if tune is not None:
            ready["tune"] = {"parameters": len(tune.cache), "token": tune.gate.token is not None}
        print(json.dumps({"ready": ready}), file=out, flush=True)
        print(
            f"twip live: serving {where} at {url} (Foxglove: Open connection, Foxglove WebSocket); "
            + ("the firmware's parameters in the Parameters panel" if tune is not None else "listening only")
            + "; Ctrl-C stops",
            file=err,
            flush=True,
        )
        stats = server.run(stop, duration_s)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if server is not None:
            server.close()
        bus.shutdown()
    end = {"live": stats.as_dict()}
    if tune is not None:
        end["tune"] = tune.stats()
    print(json.dumps(end), file=out, flush=True)
    return stats


def bus_options(cfg) -> list[str]:
    """``twip live``'s bus options for a ``hal.bus.BusConfig`` (the run's bus)."""
    out = []
    if cfg.interface is not None:
        out += ["--bus", str(cfg.interface)]
    if cfg.channel is not None:
        out += ["--channel", str(cfg.channel)]
    if cfg.kwargs.get("port") is not None:
        out += ["--bus-port", str(cfg.kwargs["port"])]
    if cfg.bitrate is not None:
        out += ["--bitrate", str(cfg.bitrate)]
    return out


def spawn(cfg, port: int = 0, extra=()):
    """Start ``twip live`` on the bus ``cfg`` as a process of its own; returns (Popen, its ready
    dict) once it serves. Stop it with ``terminate()``; its last stdout line is ``{"live": ...}``."""
    import subprocess
    import sys
    from pathlib import Path

    argv = [sys.executable, "-m", "tools.cli", "live", *bus_options(cfg), "--port", str(int(port)), *extra]
    root = Path(__file__).resolve().parent.parent
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root)
    line = p.stdout.readline()
    try:
        ready = json.loads(line)["ready"]
    except (json.JSONDecodeError, KeyError, TypeError):
        p.kill()
        err = p.communicate()[1]
        raise RuntimeError(f"twip live did not start: {(err or line).strip()[-400:]}") from None
    return p, ready
