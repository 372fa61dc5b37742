"""Robot files (``robot.toml``): one file describes a robot completely, for the firmware, the
simulator and the tools alike.

Tables (``docs/robot-file.md`` lists every key with its unit, range and default)::

    [robot]        physical parameters (firmware_py.params.RobotParams: the controller's model)
    [controller]   mode, observer, rate and gains, or design = "lqr" with q, r (twip gains)
    [safety]       watchdogs and plausibility limits (firmware_py.params.SafetyParams)
    [bus]          interface, channel, bitrate, port (udp_multicast), bus_limit
    [drives]       profile, model (cubemars-mit) and the drives' own cyclic rates;
                   [drives.right] / [drives.left]: profile, node_id, direction, gear, torque_limit_nm
    [imu]          profile, port, baud, rate_hz, mount
    [host]         the commanding host (DriveCmd): enable = "edge" | "level", timeout_s,
                   max_speed_mps, max_yaw_rate_rps
    [loop]         the computer's real-time options (realtime, rt_priority, cpu, mlock, ...)
    [sim]          the simulator only: the true robot where it differs from [robot] (model error)

This module reads the file (``tomllib``; ``tomli`` on Python 3.10) and checks every table it owns
(bus, drives, imu, host, loop) completely, and the others for their keys and types: the values of
``[robot]``, ``[controller]`` and ``[safety]`` are range-checked by the firmware's parameter classes
(``firmware_py.config``) and ``[sim]`` by the simulator's (``sim_bus.config``), each with
:func:`build`, which turns their errors into this module's form. Every error is one line that
names the file, the key path and the allowed range::

    robot.toml: drives.left.node_id: must be 0..63, got 99

Unknown tables and keys are errors (with the nearest known key when there is one). hal never
imports firmware_py or sim_bus: the physical key names are listed here once (:data:`ROBOT_KEYS`)
and tests check that both sides' classes have them.
"""

from __future__ import annotations

import difflib
import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .drives import DEFAULT_PROFILE, PROFILES, DriveConfig, check_ids, get_profile, profiles_with
from .imus import DEFAULT_IMU, IMU_PROFILES, imu_profile

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "ROBOT_KEYS",
    "TABLES",
    "IMU_PROFILES",
    "RobotFileError",
    "RobotFile",
    "BusSection",
    "ImuSection",
    "load",
    "build",
]

#: the physical parameters of ``[robot]`` (firmware_py.params.RobotParams; sim_bus.plant.PlantParams
#: has the same names for the true robot)
ROBOT_KEYS = (
    "m_body_kg",
    "m_wheel_kg",
    "l_com_m",
    "d_track_m",
    "r_wheel_m",
    "i1_kgm2",
    "i2_kgm2",
    "i3_kgm2",
    "k_wheel_kgm2",
    "j_wheel_kgm2",
    "g_mps2",
)
TABLES = ("robot", "controller", "safety", "bus", "drives", "imu", "host", "loop", "sim")
#: the output rate a serial IMU is configured for when the file does not say (docs/devices/serial-imu.md),
#: per IMU profile (hal.imus)
IMU_DEFAULT_RATE_HZ = {p: imu_profile(p).default_rate_hz for p in IMU_PROFILES}


class RobotFileError(ValueError):
    """A robot file is unreadable or a value in it is wrong. ``str``: ``FILE: KEY: what``."""

    def __init__(self, path: str | Path, key: str, message: str) -> None:
        self.path = str(path)
        self.key = key
        self.message = message
        super().__init__(f"{self.path}: {key}: {message}" if key else f"{self.path}: {message}")


# --------------------------------------------------------------------------------------------------
# value checks: each returns the value or raises _Bad(message)


class _Bad(Exception):
    pass


def _show(v: Any) -> str:
    return repr(v) if isinstance(v, str) else ("true" if v is True else "false" if v is False else str(v))


def _number(lo: float | None, hi: float | None, unit: str = "", integer: bool = False):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise _Bad(
                f"must be {'an integer' if integer else 'a number'}{' in ' + unit if unit else ''}, got {_show(v)}"
            )
        if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = (
                f"{lo:g}..{hi:g}"
                if lo is not None and hi is not None
                else (f">= {lo:g}" if lo is not None else f"<= {hi:g}")
            )
            raise _Bad(f"must be {rng}{' ' + unit if unit else ''}, got {_show(v)}")
        return int(v) if integer else float(v)

    return check


def _choice(*choices):
    def check(v):
        if v not in choices:
            near = difflib.get_close_matches(str(v), [str(c) for c in choices], n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise _Bad(f"must be one of {', '.join(map(repr, choices))}, got {_show(v)}{hint}")
        return v

    return check


def _text(v):
    if not isinstance(v, str) or not v:
        raise _Bad(f"must be a non-empty string, got {_show(v)}")
    return v


def _flag(v):
    if not isinstance(v, bool):
        raise _Bad(f"must be true or false, got {_show(v)}")
    return v


def _direction(v):
    if isinstance(v, bool) or v not in (1, -1):
        raise _Bad(f"must be 1 or -1 (-1: the drive's positive turn rolls the wheel backward), got {_show(v)}")
    return int(v)


def _mount(v):
    from .serial_imu import parse_mounting

    if not isinstance(v, str):
        raise _Bad(f'must be a string "ROLL,PITCH" such as "x+,y+", got {_show(v)}')
    try:
        parse_mounting(v)
    except ValueError as exc:
        raise _Bad(str(exc)) from None
    return v


#: table -> key -> check (the tables this module owns completely)
SCHEMA: dict[str, dict[str, Any]] = {
    "bus": {
        "interface": _text,
        "channel": _text,
        "bitrate": _number(10_000, 8_000_000, "bit/s", integer=True),
        "port": _number(1, 65535, integer=True),
        "bus_limit": _number(0.0, 1.0),
    },
    "drives": {
        "profile": _choice(*PROFILES),
        "model": _choice(*(m for p in profiles_with("model") for m in get_profile(p).models)),
        "control_mode_endpoint": _number(0, 65535, integer=True),
        "encoder_rate_ms": _number(1, 1000, "ms", integer=True),
        "heartbeat_rate_ms": _number(1, 10000, "ms", integer=True),
    },
    "drive": {
        "profile": _choice(*PROFILES),
        "node_id": _number(0, 127, integer=True),
        "direction": _direction,
        "gear": _number(0.01, 1000.0),
        "torque_limit_nm": _number(0.01, 1000.0, "N m"),
    },
    "imu": {
        "profile": _choice(*IMU_PROFILES),
        "port": _text,
        "baud": _number(1200, 4_000_000, "bit/s", integer=True),
        "rate_hz": _number(1.0, 2000.0, "Hz"),
        "mount": _mount,
    },
    "host": {
        "enable": _choice("edge", "level"),
        "timeout_s": _number(0.01, 60.0, "s"),
        "max_speed_mps": _number(0.0, 20.0, "m/s"),
        "max_yaw_rate_rps": _number(0.0, 20.0, "rad/s"),
        # twip host's own ramps (tools/host/logic.py); the firmware does not read them
        "max_accel_mps2": _number(0.01, 50.0, "m/s^2"),
        "max_decel_mps2": _number(0.01, 50.0, "m/s^2"),
        "max_yaw_accel_rps2": _number(0.01, 200.0, "rad/s^2"),
    },
    "loop": {
        "realtime": _flag,
        "status_every": _number(1, 1000, "ticks", integer=True),
        "rt_priority": _number(0, 99, integer=True),
        "cpu": _number(-1, 4095, integer=True),
        "mlock": _flag,
        "gc_freeze": _flag,
        "gc_disable": _flag,
        "spin_us": _number(0.0, 100_000.0, "us"),
        "cpu_dma_latency_us": _number(-1, 1_000_000, "us", integer=True),
        "device_timeout_s": _number(0.1, 3600.0, "s"),
        "lockstep_timeout_s": _number(0.01, 60.0, "s"),
    },
}
#: [host] keys -> firmware_py.params.SafetyParams fields
HOST_TO_SAFETY = {
    "timeout_s": "host_timeout_s",
    "max_speed_mps": "max_speed_mps",
    "max_yaw_rate_rps": "max_yaw_rate_rps",
}


def _unknown(path, where: str, key: str, known) -> RobotFileError:
    near = [k for k in known if k.startswith(key) or key.startswith(k)][:1]
    near = near or difflib.get_close_matches(key, list(known), n=1, cutoff=0.5)
    hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(known)})"
    return RobotFileError(path, f"{where}.{key}" if where else key, f"unknown {'key' if where else 'table'}{hint}")


def _table(path, doc: dict, name: str) -> dict:
    v = doc.get(name, {})
    if not isinstance(v, dict):
        raise RobotFileError(path, name, f"must be a table [{name}], got {_show(v)}")
    return v


def _checked(path, where: str, table: dict, schema: dict, skip=()) -> dict:
    out = {}
    for key, v in table.items():
        if key in skip:
            continue
        if key not in schema:
            raise _unknown(path, where, key, [k for k in schema if k not in skip] + list(skip))
        try:
            out[key] = schema[key](v)
        except _Bad as exc:
            raise RobotFileError(path, f"{where}.{key}", str(exc)) from None
    return out


@dataclass(frozen=True)
class BusSection:
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    port: int | None = None
    bus_limit: float | None = None  # None: the firmware's default (0.6)

    def kwargs(self) -> dict:
        """Keyword arguments for ``hal.bus.open_node_bus`` / ``can.Bus`` (only what is set)."""
        out: dict[str, Any] = {}
        for k in ("interface", "channel", "bitrate", "port"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out


@dataclass(frozen=True)
class ImuSection:
    profile: str = DEFAULT_IMU
    port: str | None = None
    baud: int | None = None
    rate_hz: float | None = None
    mount: str | None = None

    @property
    def serial(self) -> bool:
        return imu_profile(self.profile).serial


@dataclass(frozen=True)
class RobotFile:
    """A checked robot file. The dict tables hold what the file gives (missing keys: the defaults of
    the class that reads them)."""

    path: Path
    robot: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    safety: dict = field(default_factory=dict)
    host: dict = field(default_factory=dict)
    loop: dict = field(default_factory=dict)
    sim: dict = field(default_factory=dict)
    bus: BusSection = field(default_factory=BusSection)
    drives: tuple = (DriveConfig(), DriveConfig())
    drive_options: dict = field(default_factory=dict)
    imu: ImuSection = field(default_factory=ImuSection)

    @property
    def rate_hz(self) -> float:
        return float(self.controller.get("rate_hz", 500.0))

    @property
    def status_every(self) -> int:
        return int(self.loop.get("status_every", 5))

    @property
    def enable_edge(self) -> bool:
        """``[host] enable = "edge"``: after every start the firmware waits for the host's Enable to
        go 0 then 1 (no re-arm by itself after a restart)."""
        return self.host.get("enable", "level") == "edge"

    @property
    def imu_rate_hz(self) -> float | None:
        return self.imu.rate_hz if self.imu.rate_hz is not None else IMU_DEFAULT_RATE_HZ[self.imu.profile]

    def error(self, key: str, message: str) -> RobotFileError:
        return RobotFileError(self.path, key, message)

    def sim_args(self) -> list[str]:
        """The twip-sim options that give the simulator this file (it reads the file itself)."""
        return ["--config", str(self.path)]


def _read(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RobotFileError(path, "", "no such file") from None
    except OSError as exc:
        raise RobotFileError(path, "", exc.strerror or str(exc)) from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RobotFileError(path, "", f"not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotFileError(path, "", f"not valid TOML: {exc}") from None


def _drive(path, drives: dict, side: str, common: dict) -> tuple[dict, str]:
    """The checked [drives.<side>] table and its profile."""
    name = {"R": "right", "L": "left"}[side]
    where = f"drives.{name}"
    t = drives.get(name)
    if t is None:
        if get_profile(common.get("profile", DEFAULT_PROFILE)).node_range is None:
            t = {}
        else:
            raise RobotFileError(path, where, f"missing: a [{where}] table with node_id (and direction, gear)")
    if not isinstance(t, dict):
        raise RobotFileError(path, where, f"must be a table [{where}], got {_show(t)}")
    if "model" in t:
        raise RobotFileError(
            path,
            f"{where}.model",
            "the model is set once, in [drives] (both wheels have the same motor): move it there",
        )
    d = _checked(path, where, t, SCHEMA["drive"])
    prof = d.get("profile", common.get("profile", DEFAULT_PROFILE))
    if "profile" in d and "profile" in common and d["profile"] != common["profile"]:
        raise RobotFileError(
            path, f"{where}.profile", f"{d['profile']!r} differs from drives.profile {common['profile']!r}"
        )
    return d, prof


def load(path: str | Path) -> RobotFile:
    """Read and check a robot file. :raises RobotFileError: one line naming the file and key."""
    p = Path(path)
    doc = _read(p)
    for key in doc:
        if key not in TABLES:
            raise _unknown(p, "", key, TABLES)
    robot = _table(p, doc, "robot")
    for key in robot:
        if key not in ROBOT_KEYS:
            raise _unknown(p, "robot", key, ROBOT_KEYS)
    controller, safety, sim = (_table(p, doc, n) for n in ("controller", "safety", "sim"))
    bus = BusSection(**_checked(p, "bus", _table(p, doc, "bus"), SCHEMA["bus"]))
    drives_t = _table(p, doc, "drives")
    common = _checked(p, "drives", drives_t, SCHEMA["drives"], skip=("right", "left"))
    (dr, pr), (dl, pl) = _drive(p, drives_t, "R", common), _drive(p, drives_t, "L", common)
    if pr != pl:
        raise RobotFileError(
            p, "drives.left.profile", f"{pl!r} differs from drives.right's {pr!r}: both wheels need the same profile"
        )
    prof = get_profile(pr)
    models = tuple(prof.models)
    model = common.get("model")
    if models and model is None:
        raise RobotFileError(
            p, "drives.model", f"missing: {pr} needs the motors' model, one of {', '.join(map(repr, models))}"
        )
    if not models and model is not None:
        takers = ", ".join(profiles_with("model"))
        raise RobotFileError(p, "drives.model", f"only for {takers} drives (these are {pr}): remove it")
    if "control_mode_endpoint" in common and "control_mode_endpoint" not in prof.settings:
        takers = ", ".join(profiles_with("control_mode_endpoint"))
        raise RobotFileError(
            p, "drives.control_mode_endpoint", f"only for {takers} drives (RxSdo/TxSdo; these are {pr}): remove it"
        )
    default_limit = controller.get("torque_limit_nm", 12.0)
    configs = []
    for side, d, where in (("R", dr, "drives.right"), ("L", dl, "drives.left")):
        if prof.node_range is None:
            if "node_id" in d:
                raise RobotFileError(p, f"{where}.node_id", f"{prof.no_node_why}: remove it")
            for k, ok in prof.fixed.items():
                if k in d and d[k] != ok:
                    raise RobotFileError(p, f"{where}.{k}", f"{prof.fixed_why}: must be {ok:g}, got {d[k]:g}")
            node = None
        else:
            lo, hi = prof.node_range
            node = d.get("node_id", prof.default_nodes[0 if side == "R" else 1])
            if node is None or not lo <= node <= hi:
                raise RobotFileError(p, f"{where}.node_id", f"must be {lo}..{hi} for {pr}, got {node}")
        try:
            configs.append(
                DriveConfig(
                    pr,
                    node,
                    d.get("direction", 1),
                    d.get("gear", 1.0),
                    d.get("torque_limit_nm", default_limit),
                    model,
                    common.get("control_mode_endpoint"),
                )
            )
        except ValueError as exc:
            raise RobotFileError(p, where, str(exc)) from None
    if configs[0].node_id is not None and configs[0].node_id == configs[1].node_id:
        raise RobotFileError(
            p, "drives.left.node_id", f"{configs[1].node_id} is drives.right's too: each drive needs its own ID"
        )
    from .codec import CodecSet

    try:
        check_ids(configs, CodecSet.from_dbc())
    except ValueError as exc:
        side = "right" if "drive R" in str(exc) else "left"
        raise RobotFileError(p, f"drives.{side}.node_id", str(exc).split(": ", 1)[-1]) from None
    refused, why = prof.refused_options
    if common.keys() & set(refused):
        raise RobotFileError(p, "drives", why)
    options = {k: v for k, v in common.items() if k not in ("profile", "model", "control_mode_endpoint")}
    imu = ImuSection(**_checked(p, "imu", _table(p, doc, "imu"), SCHEMA["imu"]))
    if not imu.serial:
        for k in ("port", "baud", "rate_hz", "mount"):
            if getattr(imu, k) is not None:
                raise RobotFileError(p, f"imu.{k}", "only for a serial IMU (profile witmotion or bno08x-rvc)")
    host = _checked(p, "host", _table(p, doc, "host"), SCHEMA["host"])
    loop = _checked(p, "loop", _table(p, doc, "loop"), SCHEMA["loop"])
    return RobotFile(
        p, dict(robot), dict(controller), dict(safety), host, loop, dict(sim), bus, tuple(configs), options, imu
    )


def build(rf: RobotFile, where: str, cls, table: dict, allowed=None, **extra):
    """``cls(**table, **extra)`` with this module's errors: an unknown key (not a field of ``cls``,
    or not in ``allowed``), a wrong type, or the class's own range check (a ``ValueError`` whose
    message starts with ``ClassName.field:``) become :class:`RobotFileError` naming ``where.key``."""
    names = [f.name for f in fields(cls)]
    ok = list(allowed) if allowed is not None else names
    for key, v in table.items():
        if key not in ok:
            raise _unknown(rf.path, where, key, ok)
        ftype = str(next(f.type for f in fields(cls) if f.name == key))
        if "float" in ftype and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise rf.error(f"{where}.{key}", f"must be a number, got {_show(v)}")
        if ftype in ("int",) and (isinstance(v, bool) or not isinstance(v, int)):
            raise rf.error(f"{where}.{key}", f"must be an integer, got {_show(v)}")
        if ftype == "str" and not isinstance(v, str):
            raise rf.error(f"{where}.{key}", f"must be a string, got {_show(v)}")
        if ftype == "bool" and not isinstance(v, bool):
            raise rf.error(f"{where}.{key}", f"must be true or false, got {_show(v)}")
    try:
        return cls(**{**table, **extra})
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        head, _, rest = msg.partition(": ")
        if head.startswith(cls.__name__ + "."):
            fname = head.split(".", 1)[1]
            key = next((k for k, v in HOST_TO_SAFETY.items() if v == fname and where == "safety"), None)
            return_key = f"host.{key}" if key and key in rf.host else f"{where}.{fname}"
            raise rf.error(return_key, rest) from None
        raise rf.error(where, msg) from None
