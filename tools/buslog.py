"""Record a run's bus with python-can's own loggers (:class:`BusLogger`).

:class:`BusLogger` is a third node on the bus (it only listens): on udp_multicast and socketcan a
process of its own (:mod:`tools.capture`) that takes every frame off the socket during the run and
writes ``bus.log`` (candump ``-L`` text, ``can.CanutilsLogWriter``) and ``bus.blf``
(``can.BLFWriter``) when it is stopped; elsewhere (``virtual``) a ``can.Notifier`` thread. Either way
it reports what it recorded per ID and what the kernel dropped, which :mod:`tools.completeness`
compares with the nodes' own transmit counters (docs/record.md). Frames get the channel name
``vcan0``/``udp0``/... in the logs (udp_multicast groups are IPv6 addresses, which candump's format
and ``cantools decode`` do not expect as a channel).

The log is read back into a Record by :func:`tools.logparse.record_from_log`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import can

from hal.bus import BusConfig, open_bus

from .capture import DEFAULT_RCVBUF
from .procs import set_pdeathsig

__all__ = ["BusLogger", "LOG_NAMES", "log_channel_name", "PROCESS_INTERFACES"]

LOG_NAMES = {"candump": "bus.log", "blf": "bus.blf"}


def log_channel_name(config: BusConfig | None) -> str:
    """The channel name written into the logs: the SocketCAN device, else ``<interface>0``."""
    if config is None or config.interface is None:
        return "can0"
    if config.interface == "socketcan" and isinstance(config.channel, str) and config.channel.isalnum():
        return config.channel
    name = "".join(ch for ch in str(config.interface).split("_")[0] if ch.isalnum()) or "can"
    return f"{name}0"


class _Tag(can.Listener):
    """First listener of the in-process recorder: counts frames per ID and gives them the log
    channel name."""

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.count = 0
        self.per_id: dict[int, int] = {}
        self.errors: list[str] = []

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = self.channel
        self.count += 1
        self.per_id[msg.arbitration_id] = self.per_id.get(msg.arbitration_id, 0) + 1

    def on_error(self, exc: Exception) -> None:
        self.errors.append(f"{type(exc).__name__}: {exc}")


def _pdeath_hup() -> None:  # in the recorder between fork and exec
    set_pdeathsig(signal.SIGHUP)


#: interfaces recorded by the recorder process (tools/capture.py); others in a thread here
PROCESS_INTERFACES = ("udp_multicast", "socketcan")


class BusLogger:
    """Record ``config``'s bus into ``out_dir``: ``bus.log`` (candump ``-L``), ``bus.blf``, and a
    summary of what was recorded (``summary``: ``frames``, ``per_id`` with hex ID keys,
    ``kernel_drops``, ``rcvbuf_bytes``, ``peak_queue_bytes``, ``errors``), which
    :func:`tools.completeness.check` compares with what the nodes say they sent (docs/record.md).

    udp_multicast and socketcan are recorded by a process of its own (``python -m
    tools.capture``): the receive loop only stores each frame, the logs are written when
    :meth:`stop` asks it to finish. :meth:`start` returns once that process is listening, so no
    node may send before. Other interfaces (python-can's ``virtual``, in one process) are recorded
    by a ``can.Notifier`` thread feeding python-can's writers directly (a virtual bus queues
    without limit). Use as a context manager, or call :meth:`start` / :meth:`stop` (idempotent).

    ``rcvbuf``: receive buffer to ask for, bytes (default: ``TWIP_CAPTURE_RCVBUF`` from the
    environment, else 32 MiB). ``ready_timeout_s``: how long the recorder may take to start (a
    slow first import on a loaded or emulated machine is waited for, never assumed fast).
    ``await_files``: the nodes' report files (``--report-file``, written after a node's last frame):
    if this process dies, the recorder process (told by SIGHUP, ``PR_SET_PDEATHSIG``) records until
    they all exist, so the nodes' last frames are in the log (docs/record.md).
    """

    def __init__(
        self,
        config: BusConfig,
        out_dir: os.PathLike | str,
        rcvbuf: int | None = None,
        ready_timeout_s: float = 120.0,
        stop_timeout_s: float = 600.0,
        ignore_ids=(),
        await_files=(),
    ) -> None:
        self.config = config
        self.await_files = tuple(str(f) for f in await_files)
        self.ignore_ids = tuple(int(i) for i in ignore_ids)
        if self.ignore_ids and config.interface != "socketcan":
            raise ValueError("ignore_ids: the recorder keeps IDs out in the kernel, on socketcan only")
        self.out_dir = Path(out_dir)
        if rcvbuf is None:
            rcvbuf = int(os.environ.get("TWIP_CAPTURE_RCVBUF") or DEFAULT_RCVBUF)
        self.rcvbuf = int(rcvbuf)
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.paths = {k: self.out_dir / v for k, v in LOG_NAMES.items()}
        self.channel = log_channel_name(config)
        self.in_process = config.interface not in PROCESS_INTERFACES
        self.summary: dict | None = None
        self.ready: dict | None = None
        self.bus = None
        self.notifier = None
        self.proc: subprocess.Popen | None = None
        self._writers: list = []
        self._tag = _Tag(self.channel)
        self._lines: list[str] = []
        self._stderr: list[str] = []
        self._first_line = threading.Event()
        self._threads: list[threading.Thread] = []

    @property
    def frames(self) -> int:
        """Frames recorded (live for the in-process recorder; after :meth:`stop` for the process)."""
        if self.summary is not None:
            return int(self.summary.get("frames", 0))
        return self._tag.count

    @property
    def errors(self) -> list[str]:
        if self.summary is not None:
            return list(self.summary.get("errors", []))
        return self._tag.errors

    @property
    def per_id(self) -> dict[str, int]:
        return dict((self.summary or {}).get("per_id", {}))

    @property
    def kernel_drops(self) -> int | None:
        return (self.summary or {}).get("kernel_drops")

    # -- in a thread (virtual and other one-process interfaces) --------------------------------
    def _start_thread(self) -> None:
        self.bus = open_bus(self.config)
        self._writers = [
            can.CanutilsLogWriter(self.paths["candump"], channel=self.channel),
            can.BLFWriter(self.paths["blf"], channel=1),
        ]
        self.notifier = can.Notifier(self.bus, [self._tag, *self._writers], timeout=0.05)

    def _stop_thread(self) -> None:
        notifier, self.notifier = self.notifier, None
        writers, self._writers = self._writers, []
        errors = []
        if notifier is not None:
            try:
                notifier.stop(timeout=5.0)  # also calls stop() on every listener (writers)
            except Exception as exc:  # noqa: BLE001 - still close the files below
                errors.append(f"notifier: {exc}")
        for w in writers:  # idempotent: closing a closed writer is a no-op
            try:
                w.stop()
            except Exception as exc:  # noqa: BLE001
                errors.append(f"writer: {exc}")
        bus, self.bus = self.bus, None
        if bus is not None:
            bus.shutdown()
        self.summary = {
            "frames": self._tag.count,
            "captured": self._tag.count,
            "kernel_drops": None,
            "per_id": {f"0x{i:X}": n for i, n in sorted(self._tag.per_id.items())},
            "errors": self._tag.errors + errors,
            "recorder": "thread",
        }

    # -- in its own process (udp_multicast, socketcan) -----------------------------------------
    def _read_stdout(self, stream) -> None:
        for line in stream:
            self._lines.append(line)
            self._first_line.set()
        self._first_line.set()

    def _read_stderr(self, stream) -> None:
        for line in stream:
            self._stderr.append(line)

    def _start_process(self) -> None:
        cfg = self.config
        argv = [
            sys.executable,
            "-m",
            "tools.capture",
            "--out",
            str(self.out_dir),
            "--interface",
            str(cfg.interface),
            "--channel",
            str(cfg.channel),
            "--log-channel",
            self.channel,
            "--rcvbuf",
            str(self.rcvbuf),
        ]
        port = cfg.kwargs.get("port")
        if port is not None:
            argv += ["--port", str(port)]
        for i in self.ignore_ids:
            argv += ["--ignore-id", f"0x{i:X}"]
        for f in self.await_files:
            argv += ["--await-file", f]
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            # SIGHUP, not SIGTERM: "the parent died" is told apart from our stop (SIGTERM) by the signal,
            # never by getppid(), which still names a parent whose threads are exiting (tools/procs.py)
            preexec_fn=_pdeath_hup if sys.platform.startswith("linux") else None,
        )
        for target, stream in ((self._read_stdout, self.proc.stdout), (self._read_stderr, self.proc.stderr)):
            th = threading.Thread(target=target, args=(stream,), daemon=True, name="twip-recorder-io")
            th.start()
            self._threads.append(th)
        if not self._first_line.wait(self.ready_timeout_s):
            raise RuntimeError(f"the bus recorder did not start within {self.ready_timeout_s:g} s")
        msg = _json_line(self._lines[0]) if self._lines else None
        if not msg or "ready" not in msg:
            self.proc.wait(10)
            why = (msg or {}).get("error") or "".join(self._stderr[-5:]).strip() or "no reason given"
            raise RuntimeError(f"the bus recorder could not listen on {cfg.describe()}: {why}")
        self.ready = msg["ready"]

    def _stop_process(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        errors = []
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(self.stop_timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            errors.append(f"the bus recorder did not finish within {self.stop_timeout_s:g} s (killed)")
        for th in self._threads:
            th.join(5.0)
        summary = None
        for line in reversed(self._lines):
            msg = _json_line(line)
            if msg and "summary" in msg:
                summary = msg["summary"]
                break
        if summary is None:
            tail = "".join(self._stderr[-5:]).strip()
            summary = {
                "frames": 0,
                "per_id": {},
                "kernel_drops": None,
                "errors": [
                    f"the bus recorder ended (exit code {proc.returncode}) without a summary"
                    + (f": {tail}" if tail else "")
                ],
            }
        summary["errors"] = list(summary.get("errors", [])) + errors
        summary["recorder"] = "process"
        self.summary = summary

    # -- both ------------------------------------------------------------------------------------
    def start(self) -> "BusLogger":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        try:
            if self.in_process:
                self._start_thread()
            else:
                self._start_process()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Finish the record: the recorder drains the bus, writes and closes both files."""
        if self.in_process:
            if self.notifier is not None or self.bus is not None or self._writers:
                self._stop_thread()
        else:
            self._stop_process()

    def __enter__(self) -> "BusLogger":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _json_line(line: str) -> dict | None:
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        obj = json.loads(line)
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None
