"""A recorded run as MCAP, for Foxglove, PlotJuggler and the ROS 2 tools (``twip export --mcap``).

Every frame of the run's bus log (``bus.log``, else ``bus.blf``) becomes two MCAP messages:

* on ``/can/<Message>``, the frame decoded by cantools against the DBC (one channel per DBC
  message of the run's bus: ``dbc/twip.dbc``, with the drives' own DBC messages in place of the
  twip drive frames of a wheel that has another profile, as :func:`hal.drives.bus_database`
  builds it); its JSON schema is generated from the DBC: each signal with its unit, range and
  comment, and each value table as an enum (the signal's number, plus ``<signal>_name``: the
  table's name for it);
* on ``/can/raw``, the frame as it was on the bus (ID, flags, DLC, payload in hex, the DBC name).

A frame with no DBC entry (another program on the bus, an injected flood) or one cantools cannot
decode (a wrong length) is on ``/can/raw`` only: decoded messages + undecodable frames = frames
in the log, and ``/can/raw`` carries every frame. The run's metadata (``info.json``: scenario,
controller, seed, bus, robot file, record verdict; the versions of the programs and libraries;
the git commit) is an MCAP metadata record ``twip.run``; ``info.json``, the robot file and the
DBC files used are attachments, so the file explains itself.

Time: ``log_time`` is the frame's time on the chosen clock, ``publish_time`` always the recorder's
receive time. ``--clock tick`` (the default for lockstep runs, which run faster than real time)
stamps each frame with the simulated time of the control tick of the last ``Sync`` before it
(``Sync_Tick`` x ``Sync_PeriodUs``, from the first Sync's receive time), keeping the frame's
offset after its Sync up to one period; ``--clock bus`` (real-time runs, logs without
``info.json``) keeps the receive time.

Written with the ``mcap`` package (zstd chunks, with the summary and index Foxglove seeks by);
decoding is cantools', at export time: nothing of this runs in the firmware.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

__all__ = [
    "RAW_TOPIC",
    "TOPIC_PREFIX",
    "BusSignals",
    "ExportError",
    "bus_signals",
    "export_mcap",
    "find_log",
    "raw_json",
    "run_metadata",
]

TOPIC_PREFIX = "/can/"
RAW_TOPIC = "/can/raw"
RAW_SCHEMA_NAME = "twip.CanFrame"
CLOCKS = ("auto", "bus", "tick")

RAW_SCHEMA: dict[str, Any] = {
    "title": RAW_SCHEMA_NAME,
    "description": "One CAN frame as it was on the bus (every frame of the log, decoded or not).",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "description": "arbitration ID"},
        "id_hex": {"type": "string", "description": "arbitration ID in hex, as candump prints it"},
        "extended": {"type": "boolean", "description": "29-bit ID"},
        "remote": {"type": "boolean", "description": "remote transmission request"},
        "error": {"type": "boolean", "description": "error frame"},
        "fd": {"type": "boolean", "description": "CAN FD frame"},
        "dlc": {"type": "integer", "description": "data length [byte]"},
        "data": {"type": "string", "description": "payload, hex, first byte first"},
        "name": {"type": ["string", "null"], "description": "the DBC message of this ID (null: none)"},
        "decoded": {"type": "boolean", "description": "false: no DBC entry, or cantools could not decode it"},
    },
}


class ExportError(ValueError):
    """Bad input for an export (no log in the run directory, an unreadable log): exit 2."""


# --------------------------------------------------------------------------------------------------
# the DBC as channels


def _signal_schema(sig) -> tuple[dict, dict | None]:
    """(schema of the signal's number, schema of its ``_name`` or None) from the DBC signal."""
    unit = sig.unit or ""
    desc = (sig.comment or sig.name).strip()
    lo, hi = sig.minimum, sig.maximum
    rng = f"; DBC range {lo:g} .. {hi:g}" if lo is not None and hi is not None else ""
    num: dict[str, Any] = {"title": f"{sig.name} [{unit}]" if unit else sig.name}
    if sig.choices:
        table = {int(k): str(v) for k, v in sig.choices.items()}
        num["type"] = "integer"
        num["description"] = f"{desc} Value table: " + ", ".join(f"{k} {v}" for k, v in sorted(table.items()))
        name = {
            "title": f"{sig.name}_name",
            "description": f"{sig.name} by its DBC value table (null: a value outside the table)",
            "type": ["string", "null"],
            "enum": [*table.values(), None],
        }
        return num, name
    num["type"] = "number"
    num["description"] = desc + (f" [{unit}]" if unit else "") + rng
    if unit:
        num["unit"] = unit  # an annotation keyword (JSON Schema ignores unknown ones)
    return num, None


def message_schema(msg) -> dict:
    """The JSON schema of one DBC message's decoded channel: its signals, units, value tables."""
    props: dict[str, Any] = {}
    for sig in msg.signals:
        num, name = _signal_schema(sig)
        props[sig.name] = num
        if name is not None:
            props[f"{sig.name}_name"] = name
    return {
        "title": msg.name,
        "description": (msg.comment or msg.name).strip(),
        "type": "object",
        "properties": props,
    }


@dataclass
class Entry:
    """One DBC message as a channel."""

    message: Any  # cantools Message
    topic: str
    schema: dict
    dbc: str  # the DBC file it comes from
    choices: dict[str, dict[int, str]] = field(default_factory=dict)
    name_json: str = ""  # the name as a JSON string, for /can/raw

    def __post_init__(self) -> None:
        self.name_json = json.dumps(self.message.name)

    @property
    def name(self) -> str:
        return self.message.name

    def metadata(self) -> dict[str, str]:
        m = self.message
        return {
            "frame_id": f"0x{m.frame_id:X}",
            "extended": str(bool(m.is_extended_frame)).lower(),
            "dbc": self.dbc,
            "senders": ",".join(m.senders or ()),
            "cycle_time_ms": "" if m.cycle_time is None else str(m.cycle_time),
            "length_bytes": str(m.length),
        }


class BusSignals:
    """The decoded view of one bus: an :class:`Entry` per DBC message (in the DBC's order), frame
    decoding by ID with cantools."""

    def __init__(self, db, sources: dict[str, str] | None = None) -> None:
        sources = sources or {}
        self.entries: list[Entry] = []
        self._by_id: dict[tuple[int, bool], Entry] = {}
        for m in db.messages:
            e = Entry(
                m,
                TOPIC_PREFIX + m.name,
                message_schema(m),
                sources.get(m.name, "twip.dbc"),
                {s.name: {int(k): str(v) for k, v in s.choices.items()} for s in m.signals if s.choices},
            )
            self.entries.append(e)
            self._by_id.setdefault((m.frame_id, bool(m.is_extended_frame)), e)  # first of a shared ID

    def entry(self, frame: can.Message) -> Entry | None:
        return self._by_id.get((frame.arbitration_id, bool(frame.is_extended_id)))

    def decode(self, frame: can.Message) -> tuple[Entry | None, dict | None]:
        """(entry, signals) of a frame; signals None when it has no entry or does not decode."""
        if frame.is_error_frame or frame.is_remote_frame:
            return None, None
        e = self.entry(frame)
        if e is None:
            return None, None
        try:
            d = e.message.decode(bytes(frame.data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a frame cantools refuses is kept raw, not fatal
            return e, None
        for sig, table in e.choices.items():
            if sig in d:
                d[f"{sig}_name"] = table.get(d[sig])
        return e, d


_TF = ("false", "true")
_RAW_FMT = (
    '{"id":%d,"id_hex":"%03X","extended":%s,"remote":%s,"error":%s,"fd":%s,"dlc":%d,"data":"%s","name":%s,"decoded":%s}'
)


def raw_json(frame: can.Message, entry: Entry | None, decoded: bool) -> bytes:
    """The ``/can/raw`` message of a frame (:data:`RAW_SCHEMA`), as JSON bytes."""
    aid = frame.arbitration_id
    return (
        _RAW_FMT
        % (
            aid,
            aid,
            _TF[bool(frame.is_extended_id)],
            _TF[bool(frame.is_remote_frame)],
            _TF[bool(frame.is_error_frame)],
            _TF[bool(frame.is_fd)],
            frame.dlc,
            bytes(frame.data).hex(),
            "null" if entry is None else entry.name_json,
            _TF[decoded],
        )
    ).encode()


def bus_signals(drives=None) -> BusSignals:
    """The channels of a bus with these drives (``hal.drives.DriveConfig`` pair; None: twip)."""
    from hal.dbc import load_database

    base = load_database()
    from hal.drives import bus_database, get_profile

    db = base if drives is None else bus_database(drives, base)
    if db is base:
        return BusSignals(base)
    sources = {}
    for c in drives:
        prof = get_profile(c.profile)
        for m in prof.bus_messages(c):
            sources[m.name] = prof.dbc_name()
    return BusSignals(db, sources)


# --------------------------------------------------------------------------------------------------
# the run


def find_log(run: str | os.PathLike) -> tuple[Path, Path | None]:
    """(the bus log, the run directory or None) of RUN_DIR, or of a log file given directly."""
    p = Path(run)
    if p.is_file():
        return p, (p.parent if (p.parent / "info.json").is_file() else None)
    if not p.is_dir():
        raise ExportError(f"RUN_DIR: {p} is not a run directory (or a bus log)")
    for name in ("bus.log", "bus.blf"):
        if (p / name).is_file():
            return p / name, p
    raise ExportError(
        f"RUN_DIR: {p} holds no bus log (bus.log or bus.blf): a run directory of twip run, twip compare "
        "--bus udp|socketcan or twip faults"
    )


def _read_info(run_dir: Path | None) -> dict:
    if run_dir is None or not (run_dir / "info.json").is_file():
        return {}
    try:
        return json.loads((run_dir / "info.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ExportError(f"{run_dir / 'info.json'}: unreadable ({e})") from None


def _argv_options(argv: list[str]) -> dict:
    """The options of a recorded twip-fw / twip-sim command line that say what ran."""
    import argparse

    from hal.drives import add_drive_args

    p = argparse.ArgumentParser(add_help=False)
    add_drive_args(p)
    p.add_argument("--config")
    p.add_argument("--imu")
    p.add_argument("--seed", type=int)
    p.add_argument("--slope", type=float)
    p.add_argument("--speed", type=float)
    p.add_argument("--payload", type=float)
    p.add_argument("--no-friction", action="store_true")
    p.add_argument("--fault", action="append", default=[])
    p.add_argument("--lockstep-jitter")
    ns, _ = p.parse_known_args(argv)
    return vars(ns)


def run_drives(info: dict):
    """The (right, left) drive configuration of a recorded run from its command lines (None: twip)."""
    opts = _argv_options(list((info.get("argv") or {}).get("fw") or ()))
    if opts.get("config"):
        from hal.robotfile import load

        try:
            rf = load(opts["config"])
        except Exception as e:  # noqa: BLE001 - a robot file moved since the run: say so
            raise ExportError(f"the run's robot file {opts['config']}: {e}") from None
        return rf.drives
    if not opts.get("drives"):
        return None
    from hal.drives import drive_configs

    return drive_configs(
        opts["drives"],
        opts.get("drive_nodes"),
        opts.get("drive_dirs"),
        opts.get("drive_gears"),
        model=opts.get("drive_model"),
    )


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def _git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return "not a git checkout"
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head or "unknown") + (" (with uncommitted changes)" if dirty else "")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_metadata(info: dict, log_path: Path, clock: str) -> dict[str, str]:
    """The ``twip.run`` metadata record: what ran (from ``info.json``), with what versions."""
    sim = _argv_options(list((info.get("argv") or {}).get("sim") or ()))
    fw = _argv_options(list((info.get("argv") or {}).get("fw") or ()))
    st = info.get("status") or {}
    rec = info.get("record") or {}
    robot = fw.get("config") or sim.get("config")
    out = {
        "scenario": str(info.get("scenario", "")),
        "controller": str(info.get("controller", "")),
        "seed": "" if sim.get("seed") is None else str(sim["seed"]),
        "slope_deg": "" if sim.get("slope") is None else f"{sim['slope']:g}",
        "speed_mps": "" if sim.get("speed") is None else f"{sim['speed']:g}",
        "payload_kg": "" if sim.get("payload") is None else f"{sim['payload']:g}",
        "friction": "" if not info else str(not sim.get("no_friction")).lower(),
        "faults": " ".join(sim.get("fault") or ()),
        "lockstep_jitter": fw.get("lockstep_jitter") or "",
        "realtime": "" if "realtime" not in info else str(bool(info["realtime"])).lower(),
        "ticks": str(info.get("ticks", "")),
        "robot_file": robot or "",
        "robot_file_sha256": _sha256(Path(robot)) if robot and Path(robot).is_file() else "",
        "drives": fw.get("drives") or ("from the robot file" if robot else "twip"),
        "imu": fw.get("imu") or ("from the robot file" if robot else "twip"),
        "bus": json.dumps(info.get("bus") or {}),
        "record_complete": str((rec or {}).get("complete", "")),
        "record_logged_frames": str((rec or {}).get("logged", "")),
        "fw_state": str(st.get("state", "")),
        "fw_fault": str(st.get("fault", "")),
        "rtf": str(info.get("rtf", "")),
        "log": str(log_path),
        "clock": clock,
        "twip_version": _version("twip"),
        "git_commit": _git_commit(),
        "python": platform.python_version(),
        "python_can_version": _version("python-can"),
        "cantools_version": _version("cantools"),
        "numpy_version": _version("numpy"),
        "mcap_version": _version("mcap"),
        "platform": platform.platform(),
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    return out


def _count_frames(path: Path, info: dict) -> int | None:
    if info.get("frames") is not None and path.name == "bus.log":
        return int(info["frames"])
    if path.suffix == ".log":
        with open(path, "rb") as f:
            return sum(1 for line in f if line.strip())
    return None


class _TickClock:
    """log_time from the control tick of the last Sync (see the module docstring)."""

    def __init__(self, sync_message) -> None:
        self.sync = sync_message
        self.anchor_ns: int | None = None
        self.k0 = 0
        self.period_ns = 2_000_000
        self.tick_ns: int | None = None  # simulated time of the current tick
        self.sync_wall_ns = 0
        self.last = 0

    def __call__(self, frame: can.Message, wall_ns: int) -> int:
        if self.sync is not None and frame.arbitration_id == self.sync.frame_id and not frame.is_extended_id:
            try:
                d = self.sync.decode(bytes(frame.data), decode_choices=False)
            except Exception:  # noqa: BLE001 - a corrupt Sync: keep the last tick
                d = None
            if d is not None:
                k = int(d["Sync_Tick"])
                if d.get("Sync_PeriodUs"):
                    self.period_ns = int(d["Sync_PeriodUs"]) * 1000
                if self.anchor_ns is None:
                    self.anchor_ns, self.k0 = wall_ns, k
                self.tick_ns = self.anchor_ns + (k - self.k0) * self.period_ns
                self.sync_wall_ns = wall_ns
        if self.tick_ns is None:
            t = wall_ns  # before the first Sync: the bus clock
        else:
            t = self.tick_ns + min(max(0, wall_ns - self.sync_wall_ns), self.period_ns - 1000)
        self.last = t = max(t, self.last)  # MCAP readers like monotonic log times
        return t


@dataclass
class ExportSummary:
    path: str
    log: str
    frames: int = 0
    decoded: int = 0
    undecodable: int = 0
    unknown_ids: dict[str, int] = field(default_factory=dict)
    per_channel: dict[str, int] = field(default_factory=dict)
    channels: int = 0
    decoded_channels: int = 0
    clock: str = "bus"
    wall_s: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def line(self) -> str:
        unk = sum(self.unknown_ids.values())
        return (
            f"{self.path}: {self.frames} frames -> {self.decoded} decoded on {self.decoded_channels} DBC message "
            f"channels + {self.frames} on {RAW_TOPIC} ({self.undecodable} raw only"
            + (f", {unk} of IDs without a DBC entry" if unk else "")
            + f"); {self.channels} channels, clock {self.clock}, {self.wall_s:.1f} s"
        )


def export_mcap(
    run: str | os.PathLike,
    out: str | os.PathLike | None = None,
    clock: str = "auto",
    quiet: bool = False,
    drives: Any = "run",
    partial_ok: bool = False,
) -> ExportSummary:
    """Write the run's MCAP (default ``<RUN_DIR>/run.mcap``); returns what was written.

    ``drives``: ``"run"`` (from the run's command lines), None (twip) or a DriveConfig pair.
    ``partial_ok``: export a partial run too (an interrupted run's PARTIAL marker; refused otherwise).
    :raises ExportError: no log, an unreadable log, a partial run or bad options.
    """
    from mcap.writer import CompressionType, Writer

    from .progress import Progress

    if clock not in CLOCKS:
        raise ExportError(f"--clock: one of {', '.join(CLOCKS)}, got {clock!r}")
    log_path, run_dir = find_log(run)
    if run_dir is not None and not partial_ok:
        from .busrun import PARTIAL_NAME, partial_reason

        why = partial_reason(run_dir)
        if why is not None:
            raise ExportError(
                f"RUN_DIR: {run_dir} is a partial run ({PARTIAL_NAME}: {why}); give --partial to export what it logged"
            )
    info = _read_info(run_dir)
    if run_dir is not None and not info and not quiet:
        print(
            f"twip export: warning: {run_dir} has no info.json (not a finished run of twip run or twip compare): "
            "no metadata, the bus clock",
            file=sys.stderr,
        )
    if clock == "auto":
        clock = "tick" if info and info.get("realtime") is False else "bus"
    if drives == "run":
        drives = run_drives(info)
    sig = bus_signals(drives)
    out_path = Path(out) if out else (run_dir or log_path.parent) / "run.mcap"
    summary = ExportSummary(str(out_path), str(log_path), clock=clock)
    t0 = time.perf_counter()
    sync = next((e.message for e in sig.entries if e.name == "Sync"), None)
    stamp = _TickClock(sync) if clock == "tick" else None
    total = _count_frames(log_path, info)
    tmp = out_path.with_name(out_path.name + ".part")
    dumps = json.JSONEncoder(separators=(",", ":")).encode
    try:
        reader = can.LogReader(str(log_path))
    except Exception as e:  # noqa: BLE001 - a format python-can does not read: bad input
        raise ExportError(f"{log_path}: not a bus log python-can reads ({e})") from None
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        f = open(tmp, "wb")  # closed by the with below
    except OSError as e:
        raise ExportError(f"--mcap {out_path}: cannot write it ({e.strerror or e})") from None
    with f, Progress(total, desc="export", unit="frame", quiet=quiet) as bar:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"twip export (mcap {_version('mcap')})")
        raw_sid = w.register_schema(RAW_SCHEMA_NAME, "jsonschema", dumps(RAW_SCHEMA).encode())
        raw_cid = w.register_channel(RAW_TOPIC, "json", raw_sid, {"description": "every frame of the log"})
        cids: dict[str, int] = {}
        for e in sig.entries:
            sid = w.register_schema(e.name, "jsonschema", dumps(e.schema).encode())
            cids[e.name] = w.register_channel(e.topic, "json", sid, e.metadata())
        summary.decoded_channels = len(cids)
        summary.channels = len(cids) + 1
        seq: dict[str, int] = dict.fromkeys(cids, 0)
        per = summary.per_channel
        n = 0
        try:
            with reader:
                for frame in reader:
                    wall_ns = int(round(frame.timestamp * 1e9))
                    t = stamp(frame, wall_ns) if stamp is not None else wall_ns
                    entry, d = sig.decode(frame)
                    if d is not None:
                        name = entry.name
                        seq[name] += 1
                        w.add_message(
                            cids[name], log_time=t, data=dumps(d).encode(), publish_time=wall_ns, sequence=seq[name]
                        )
                        per[name] = per.get(name, 0) + 1
                        summary.decoded += 1
                    else:
                        summary.undecodable += 1
                        if entry is None and not (frame.is_error_frame or frame.is_remote_frame):
                            key = f"0x{frame.arbitration_id:X}"
                            summary.unknown_ids[key] = summary.unknown_ids.get(key, 0) + 1
                    n += 1
                    w.add_message(
                        raw_cid,
                        log_time=t,
                        data=raw_json(frame, entry, d is not None),
                        publish_time=wall_ns,
                        sequence=n,
                    )
                    if n % 4096 == 0:
                        bar.update(4096)
        except Exception as e:  # noqa: BLE001 - a truncated or corrupt log: bad input, named
            f.close()
            tmp.unlink(missing_ok=True)
            raise ExportError(f"{log_path}: cannot read frame {n + 1} ({type(e).__name__}: {e})") from None
        bar.update(n % 4096)
        summary.frames = n
        per[RAW_TOPIC] = n
        meta = run_metadata(info, log_path, clock)
        meta.update({"frames": str(n), "decoded": str(summary.decoded), "undecodable": str(summary.undecodable)})
        w.add_metadata("twip.run", meta)
        now = time.time_ns()
        if run_dir is not None and (run_dir / "info.json").is_file():
            w.add_attachment(now, now, "info.json", "application/json", (run_dir / "info.json").read_bytes())
        robot = meta.get("robot_file")
        if robot and Path(robot).is_file():
            w.add_attachment(now, now, Path(robot).name, "application/toml", Path(robot).read_bytes())
        from hal.dbc import dbc_path

        for name in sorted({e.dbc for e in sig.entries}):
            p = dbc_path(name)
            if p.is_file():
                w.add_attachment(now, now, name, "text/plain", p.read_bytes())
        w.finish()
    os.replace(tmp, out_path)
    summary.wall_s = round(time.perf_counter() - t0, 2)
    return summary


# --------------------------------------------------------------------------------------------------
# the Foxglove layout (docs/foxglove-layout.json)

#: the tuner's panels: (title, y-axis label, [(message, signal, label, dashed, right axis)])
_PLOTS = (
    (
        "velocity and command",
        "m/s",
        [
            ("DriveCmd", "DriveCmd_VelRef", "host command", False, False),
            ("TelemRef", "TelemRef_VelRef", "controller reference", False, False),
            ("TelemRef", "TelemRef_VelEst", "firmware estimate", False, False),
            ("TruthVel", "TruthVel_Vel", "truth (simulator)", True, False),
        ],
    ),
    (
        "pitch and theta_ref",
        "rad",
        [
            ("TelemRef", "TelemRef_ThetaRef", "theta_ref (lean into the slope)", False, False),
            ("TelemRef", "TelemRef_PitchEst", "pitch, firmware estimate", False, False),
            ("ImuMotion", "ImuMotion_Pitch", "pitch, IMU", False, False),
            ("TruthPose", "TruthPose_Pitch", "pitch, truth", True, False),
            ("TruthTerrain", "TruthTerrain_Slope", "slope under the robot, truth", True, False),
        ],
    ),
    (
        "disturbance estimates d1 [N] (right axis), d2 d3 [N m]",
        "N m",
        [
            ("TelemDist", "TelemDist_D2", "d2 estimate", False, False),
            ("TelemDist", "TelemDist_D3", "d3 estimate", False, False),
            ("TruthDist", "TruthDist_D2", "d2 truth", True, False),
            ("TruthDist", "TruthDist_D3", "d3 truth", True, False),
            ("TelemDist", "TelemDist_D1", "d1 estimate", False, True),
            ("TruthDist", "TruthDist_D1", "d1 truth", True, True),
        ],
    ),
    (
        "torques",
        "N m",
        [
            ("MotorCmd_R", "MotorCmd_R_TorqueCmd", "command R", False, False),
            ("MotorCmd_L", "MotorCmd_L_TorqueCmd", "command L", False, False),
            ("TelemTorque", "TelemTorque_CompR", "compensation R", True, False),
            ("TelemTorque", "TelemTorque_CompL", "compensation L", True, False),
            ("MotorStatus_R", "MotorStatus_R_TorqueMeas", "measured R", False, False),
            ("MotorStatus_L", "MotorStatus_L_TorqueMeas", "measured L", False, False),
        ],
    ),
    (
        "loop health counters",
        "count",
        [
            ("FwStatus", "FwStatus_Overruns", "overruns", False, False),
            ("FwStatus", "FwStatus_MissedFb", "missed feedback", False, False),
            ("FwCounters", "FwCounters_CrcErrors", "CRC errors", False, False),
            ("FwCounters", "FwCounters_SeqErrors", "sequence errors", False, False),
            ("FwCounters", "FwCounters_Timeouts", "timeouts", False, False),
            ("FwCounters", "FwCounters_BadFrames", "bad frames", False, False),
        ],
    ),
)
#: the state panel: value-table signals, shown by their DBC names
_STATES = (
    ("FwStatus", "FwStatus_State", "firmware state"),
    ("FwStatus", "FwStatus_Fault", "latched fault"),
    ("FwStatus", "FwStatus_Mode", "controller mode"),
    ("DriveCmd", "DriveCmd_Mode", "host mode"),
    ("MotorFb_R", "MotorFb_R_State", "drive R"),
    ("MotorFb_L", "MotorFb_L_State", "drive L"),
    ("ImuMotion", "ImuMotion_Status", "IMU"),
)


def foxglove_layout(db=None) -> dict:
    """The Foxglove layout of docs/foxglove-layout.json, built with foxglove-sdk's layout types from
    the DBC's names (a signal that is not in the DBC is an error, so the layout cannot go stale)."""
    import foxglove.layouts as fl

    from hal.dbc import load_database

    db = db or load_database()

    def path(msg: str, sig: str, suffix: str = "") -> str:
        db.get_message_by_name(msg).get_signal_by_name(sig)  # KeyError if the DBC has no such signal
        return f"{TOPIC_PREFIX}{msg}.{sig}{suffix}"

    def plot(title, unit, series):
        right = [s for s in series if s[4]]
        cfg = fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    value=path(m, s),
                    label=label,
                    line_style="dashed" if dashed else None,
                    use_right_y_axis=True if r else None,
                )
                for m, s, label, dashed, r in series
            ],
            y_axis_label=unit,
            show_legend=True,
            legend_display="top",
            is_synced=True,
            right_y_axis=fl.PlotRightAxis(label="N") if right else None,
        )
        return fl.PlotPanel(title=title, config=cfg)

    plots = [plot(*p) for p in _PLOTS]
    states = fl.StateTransitionsPanel(
        title="state and faults",
        config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value=path(m, s, "_name"), label=label) for m, s, label in _STATES],
            is_synced=True,
            show_legend=True,
        ),
    )
    status = fl.RawMessagesPanel(title="FwStatus", config=fl.RawMessagesConfig(topic_path=f"{TOPIC_PREFIX}FwStatus"))
    # the firmware's gains and limits, get and set (twip live --tune, docs/tune.md; empty without it)
    params = fl.ParametersPanel(title="parameters (twip live --tune)")

    def row(*items):
        return fl.SplitContainer(direction="row", items=[fl.SplitItem(content=x) for x in items])

    content = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=row(plots[0], plots[1])),
            fl.SplitItem(content=row(plots[2], plots[3])),
            fl.SplitItem(content=row(states, plots[4], status, params)),
        ],
    )
    return json.loads(fl.Layout(content=content).to_json())


def main(argv=None) -> int:
    """``python -m tools.export --layout FILE``: write the Foxglove layout (docs/foxglove-layout.json)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tools.export", description=main.__doc__)
    p.add_argument("--layout", required=True, metavar="FILE", help="where to write the layout JSON ('-': stdout)")
    a = p.parse_args(argv)
    text = json.dumps(foxglove_layout(), indent=2) + "\n"
    if a.layout == "-":
        print(text, end="")
    else:
        Path(a.layout).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
