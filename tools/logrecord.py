"""Record a run's bus with python-can's own loggers, and rebuild the run's Record from the log alone.

:class:`BusLogger` is a third node on the bus (it only listens): on udp_multicast and socketcan a
process of its own (:mod:`tools.capture`) that takes every frame off the socket during the run and
writes ``bus.log`` (candump ``-L`` text, ``can.CanutilsLogWriter``) and ``bus.blf``
(``can.BLFWriter``) when it is stopped; elsewhere (``virtual``) a ``can.Notifier`` thread. Either way
it reports what it recorded per ID and what the kernel dropped, which :mod:`tools.completeness`
compares with the nodes' own transmit counters (docs/record.md). Frames get the channel name
``vcan0``/``udp0``/... in the logs (udp_multicast groups are IPv6 addresses, which candump's format
and ``cantools decode`` do not expect as a channel).

:func:`record_from_log` reads a log with ``can.LogReader``, decodes it with cantools
(``hal.dbc.load_database()``) and builds one :class:`tools.record.Record` row per control tick
from the simulator's truth frames. How each frame is assigned to a tick k (docs/bus-protocol.md):

* tagged frames use their own tag: ``TruthVel_Tick``, ``TruthDist_Tick``, ``MotorCmd_*_Tick``,
  ``TelemDist_Tick`` (16 bit), ``MotorFb_*_Tick`` / ``ImuMotion_Tick`` (8 bit); short tags are
  widened to the value nearest the last ``Sync_Tick`` seen;
* untagged simulator frames (``TruthPose``, ``TruthTerrain``, ``TruthTorque``: its SimTime is
  k * dt only in lockstep; in real time it is the plant's clock) belong to the tick of the last
  tagged frame *the simulator* sent (frames of one sender keep their order in the log; another
  node's Sync(k+1) may overtake the tail of the simulator's answer to Sync(k));
* ``DriveCmd`` (answered on Sync before the feedback, at its 20 ms cycle and on change) belongs to
  the last Sync, and holds until the next one;
* untagged firmware telemetry (``TelemRef``, ``TelemTorque``) belongs to the last MotorCmd tick
  (the firmware sends it right after its commands).

Columns: t from TruthTorque_SimTime, s from TruthTerrain_S, x/theta/psi from TruthPose, v from
TruthVel_Vel, alpha from TruthTerrain_Slope, v_cmd from DriveCmd_VelRef, tau from MotorCmd_R/L
(the first command of the tick), theta_ref / d1..d3 / comp from the decimated telemetry held
(zero-order) until the next one. A frame missing for a tick (udp loss) holds the last value (the
first value seen, before any) and is counted in ``rec.missing[message]``; a missing TruthTorque
gives t = k * dt. ``rec.fell``: |pitch| beyond ``ControllerParams().tip_over_rad`` at any tick.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import can
import numpy as np

from hal.bus import BusConfig, open_bus
from hal.dbc import load_database

from .capture import DEFAULT_RCVBUF
from .procs import set_pdeathsig
from .record import FIELDS, Record

__all__ = ["BusLogger", "record_from_log", "LOG_NAMES", "log_channel_name", "PROCESS_INTERFACES"]

LOG_NAMES = {"candump": "bus.log", "blf": "bus.blf"}

TRUTH = ("TruthPose", "TruthVel", "TruthTerrain", "TruthTorque")
DRIVE_CYCLE_S = 0.02  # DriveCmd's GenMsgCycleTime in the DBC (sent on change as well)
_SIM_TAG8 = ("MotorFb_R", "MotorFb_L", "ImuMotion")
_NEEDED = ("Sync", "DriveCmd", "MotorCmd_R", "MotorCmd_L", "TelemRef", "TelemDist", "TelemTorque",
           "TruthDist") + TRUTH + _SIM_TAG8


def log_channel_name(config: BusConfig | None) -> str:
    """The channel name written into the logs: the SocketCAN device, else ``<interface>0``."""
    if config is None or config.interface is None:
        return "can0"
    if config.interface == "socketcan" and isinstance(config.channel, str) and config.channel.isalnum():
        return config.channel
    name = "".join(ch for ch in str(config.interface).split("_")[0] if ch.isalnum()) or "can"
    return f"{name}0"


# --------------------------------------------------------------------------------------------------
# logging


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
    """

    def __init__(self, config: BusConfig, out_dir: os.PathLike | str, rcvbuf: int | None = None,
                 ready_timeout_s: float = 120.0, stop_timeout_s: float = 600.0) -> None:
        self.config = config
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
        self._writers = [can.CanutilsLogWriter(self.paths["candump"], channel=self.channel),
                         can.BLFWriter(self.paths["blf"], channel=1)]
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
        self.summary = {"frames": self._tag.count, "captured": self._tag.count, "kernel_drops": None,
                        "per_id": {f"0x{i:X}": n for i, n in sorted(self._tag.per_id.items())},
                        "errors": self._tag.errors + errors, "recorder": "thread"}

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
        argv = [sys.executable, "-m", "tools.capture", "--out", str(self.out_dir), "--interface",
                str(cfg.interface), "--channel", str(cfg.channel), "--log-channel", self.channel,
                "--rcvbuf", str(self.rcvbuf)]
        port = cfg.kwargs.get("port")
        if port is not None:
            argv += ["--port", str(port)]
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True,
                                     preexec_fn=set_pdeathsig if sys.platform.startswith("linux") else None)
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
            summary = {"frames": 0, "per_id": {}, "kernel_drops": None,
                       "errors": [f"the bus recorder ended (exit code {proc.returncode}) without a summary"
                                  + (f": {tail}" if tail else "")]}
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


# --------------------------------------------------------------------------------------------------
# reading


def _widen(low: int, bits: int, ref: int | None) -> int:
    """The integer with the given low ``bits`` nearest to ``ref``."""
    if ref is None:
        return int(low)
    m = 1 << bits
    return ref + ((int(low) - ref + m // 2) % m) - m // 2


def record_from_log(path: os.PathLike | str, scenario=None, db=None,
                    tip_over_rad: float | None = None) -> Record:
    """Rebuild the run's :class:`Record` from a bus log (any format ``can.LogReader`` reads).

    ``scenario`` (optional) bounds the rows to its duration. Extra attributes on the result:
    ``missing`` (per message: ticks without it), ``frames`` (frames read), ``decode_errors``,
    ``first_tick``, ``period_s``.
    """
    if tip_over_rad is None:
        from firmware_py.params import ControllerParams
        tip_over_rad = ControllerParams().tip_over_rad
    db = db or load_database()
    by_id = {}
    for name in _NEEDED:
        m = db.get_message_by_name(name)
        by_id[m.frame_id] = (name, m)

    sync = None  # last Sync_Tick (full)
    sim_tick = None  # tick of the last tagged frame the simulator sent
    fw_tick = None  # tick of the last MotorCmd
    period_us = None
    truth: dict[str, dict[int, tuple]] = {n: {} for n in TRUTH}
    drive: dict[int, float] = {}
    cmd_r: dict[int, float] = {}
    cmd_l: dict[int, float] = {}
    t_ref: dict[int, float] = {}
    t_dist: dict[int, tuple] = {}
    t_comp: dict[int, tuple] = {}
    frames = 0
    errors = 0

    with can.LogReader(str(path)) as reader:
        for msg in reader:
            frames += 1
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            hit = by_id.get(msg.arbitration_id)
            if hit is None:
                continue
            name, m = hit
            try:
                d = m.decode(bytes(msg.data), decode_choices=False)
            except Exception:  # noqa: BLE001 - a corrupt frame is counted, not fatal
                errors += 1
                continue
            if name == "Sync":
                sync = int(d["Sync_Tick"])
                if d["Sync_PeriodUs"]:
                    period_us = int(d["Sync_PeriodUs"])
            elif name in _SIM_TAG8:
                sim_tick = _widen(d[f"{name}_Tick"], 8, sync)
            elif name == "TruthVel":
                sim_tick = k = _widen(d["TruthVel_Tick"], 16, sync)
                truth[name][k] = (d["TruthVel_Vel"],)
            elif name == "TruthTorque":
                pu = period_us or 2000
                us = _widen(d["TruthTorque_SimTime"], 32, None if sync is None else sync * pu)
                # the tick is the answer's (TruthVel precedes it); SimTime is only k*dt in lockstep
                k = sim_tick if sim_tick is not None else int(round(us / pu))
                truth[name][k] = (us * 1e-6,)
            elif name == "TruthDist":
                sim_tick = _widen(d["TruthDist_Tick"], 16, sync)
            elif name == "TruthPose":
                k = sim_tick if sim_tick is not None else sync
                if k is not None:
                    truth[name][k] = (d["TruthPose_X"], d["TruthPose_Pitch"], d["TruthPose_Yaw"])
            elif name == "TruthTerrain":
                k = sim_tick if sim_tick is not None else sync
                if k is not None:
                    truth[name][k] = (d["TruthTerrain_S"], d["TruthTerrain_Slope"])
            elif name == "DriveCmd":
                if sync is not None:
                    drive.setdefault(sync, d["DriveCmd_VelRef"])
            elif name in ("MotorCmd_R", "MotorCmd_L"):
                side = name[-1]
                fw_tick = k = _widen(d[f"MotorCmd_{side}_Tick"], 16, sync)
                (cmd_r if side == "R" else cmd_l).setdefault(k, d[f"MotorCmd_{side}_TorqueCmd"])
            elif name == "TelemDist":
                k = _widen(d["TelemDist_Tick"], 16, sync)
                t_dist[k] = (d["TelemDist_D1"], d["TelemDist_D2"], d["TelemDist_D3"])
            elif name == "TelemRef":
                if fw_tick is not None:
                    t_ref[fw_tick] = d["TelemRef_ThetaRef"]
            elif name == "TelemTorque":
                if fw_tick is not None:
                    t_comp[fw_tick] = (d["TelemTorque_CompR"], d["TelemTorque_CompL"])

    dt = (period_us or 2000) * 1e-6
    ticks = set()
    for n in TRUTH:
        ticks.update(truth[n])
    if scenario is not None:
        n_max = int(round(scenario.duration_s / dt))
        ticks = {k for k in ticks if 0 <= k < n_max}
    if not ticks:
        rec = Record(0)
        rec.missing, rec.frames, rec.decode_errors, rec.first_tick, rec.period_s = {}, frames, errors, None, dt
        return rec
    k0, k1 = min(ticks), max(ticks)
    n = k1 - k0 + 1
    cols = {f: np.zeros(n) for f in FIELDS}
    missing = {name: 0 for name in TRUTH + ("DriveCmd", "MotorCmd_R", "MotorCmd_L")}

    def first(d: dict, default):
        for k in sorted(d):
            if k >= k0:
                return d[k]
        return default

    def fill(series: dict, name: str | None, default, targets):
        last = first(series, default)
        for i in range(n):
            k = k0 + i
            v = series.get(k)
            if v is None:
                if name is not None:
                    missing[name] += 1
                v = last
            else:
                last = v
            for col, x in zip(targets, v if isinstance(v, tuple) else (v,)):
                cols[col][i] = x

    fill(truth["TruthPose"], "TruthPose", (0.0, 0.0, 0.0), ("x_m", "theta_rad", "psi_rad"))
    fill(truth["TruthVel"], "TruthVel", (0.0,), ("v_mps",))
    fill(truth["TruthTerrain"], "TruthTerrain", (0.0, 0.0), ("s_m", "alpha_rad"))
    tt = truth["TruthTorque"]
    for i in range(n):
        v = tt.get(k0 + i)
        if v is None:
            missing["TruthTorque"] += 1
            cols["t_s"][i] = (k0 + i) * dt
        else:
            cols["t_s"][i] = v[0]
    # DriveCmd comes at its DBC cycle time and on change, not every tick: held between frames; a
    # frame is missing where a gap is longer than the cycle
    fill(drive, None, 0.0, ("v_cmd_mps",))
    cycle = max(1, int(round(DRIVE_CYCLE_S / dt)))
    dk = sorted(k for k in drive if k0 <= k <= k1)
    missing["DriveCmd"] = sum((b - a - 1) // cycle for a, b in zip([k0 - 1] + dk, dk + [k1 + 1]))
    fill(cmd_r, "MotorCmd_R", 0.0, ("tau_r_nm",))
    fill(cmd_l, "MotorCmd_L", 0.0, ("tau_l_nm",))

    # decimated telemetry: zero-order hold from each report; zeros before the first one
    every = _decimation(list(t_dist) + list(t_ref) + list(t_comp))
    for series, name, targets, zero in ((t_ref, "TelemRef", ("theta_ref_rad",), 0.0),
                                        (t_dist, "TelemDist", ("d1_n", "d2_nm", "d3_nm"), (0.0,) * 3),
                                        (t_comp, "TelemTorque", ("comp_r_nm", "comp_l_nm"), (0.0,) * 2)):
        last = zero
        for k in sorted(kk for kk in series if kk < k0):
            last = series[k]
        lost = 0
        for i in range(n):
            k = k0 + i
            v = series.get(k)
            if v is None:
                if every and k % every == 0:
                    lost += 1
                v = last
            else:
                last = v
            for col, x in zip(targets, v if isinstance(v, tuple) else (v,)):
                cols[col][i] = x
        missing[name] = lost

    rec = Record.from_columns(cols)
    th = cols["theta_rad"]
    rec.fell = bool(n and np.nanmax(np.abs(th)) > tip_over_rad) or not np.all(np.isfinite(th))
    rec.missing = missing
    rec.frames = frames
    rec.decode_errors = errors
    rec.first_tick = k0
    rec.period_s = dt
    return rec


def _decimation(ticks: list[int]) -> int | None:
    """The telemetry's reporting interval in ticks (the most common spacing), None if unknown."""
    ks = sorted(set(ticks))
    if len(ks) < 2:
        return None
    gaps = np.diff(ks)
    vals, counts = np.unique(gaps, return_counts=True)
    g = int(vals[np.argmax(counts)])
    return g if g > 0 else None
