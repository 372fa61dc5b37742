"""Drive profiles: which motor drive each wheel has, the registry of the profiles, and the one
factory that builds a drive.

A profile is one object (:class:`DriveProfile`, registered by name in :data:`REGISTRY`) that
supplies everything about its drive family: its configuration checks, the firmware's drive object
(:class:`Drive`: the loop's interface, ``hal.devices.MotorDriver`` for ``twip``,
``hal.odrive.ODriveDrive`` for ``odrive-0.5``), its IDs and frames, and the doctor's view of it. No
module outside a profile asks which profile a drive has: the loop, the tools and the simulator
ask the profile (``DriveConfig.kind``, :func:`get_profile`). hal/README.md says what a new drive
needs.

Configuration per wheel (:class:`DriveConfig`): profile, node ID, direction (+1: the drive's
positive turn rolls the wheel forward; -1: mirrored, as a left motor usually is), gear ratio (motor
turns per wheel turn), torque limit (wheel side, N m), and for ``cubemars-mit`` the motor's model
(``hal.cubemars.MODELS``: its MIT-mode ranges scale every value, so it is required; None for the
other profiles, which refuse one). The simulator's emulated drives take the same
configuration (``twip-sim --drives``), so the firmware and the emulation agree by construction; on a
robot the numbers must match the drives' own configuration.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Callable, Iterable, Protocol

if TYPE_CHECKING:
    from .catalogue import DeviceSpec, MsgSpec

__all__ = [
    "PROFILES",
    "REGISTRY",
    "Drive",
    "DriveProfile",
    "DriveConfig",
    "DoctorContext",
    "DriveEnv",
    "get_profile",
    "drive_configs",
    "drive_models",
    "make_drives",
    "check_ids",
    "profile_args",
]

#: the drive profiles: name -> (module, attribute) of the profile object (a :class:`DriveProfile`),
#: imported when first asked for (python-can's interface table is the model). One line per
#: profile; the simulator's emulated drives register under the same names in sim_bus/drives.py.
REGISTRY: dict[str, tuple[str, str]] = {
    "twip": ("hal.twip_drive", "PROFILE"),
    "odrive-0.5": ("hal.odrive", "PROFILE_05"),
    "odrive-0.6": ("hal.odrive", "PROFILE_06"),
    "cubemars-mit": ("hal.cubemars", "PROFILE"),
}
PROFILES = tuple(REGISTRY)
#: the profile a wheel has when nothing names one
DEFAULT_PROFILE = PROFILES[0]


class Drive(Protocol):
    """The loop's interface to one wheel's drive (``hal.devices.MotorDriver``,
    ``hal.odrive.ODriveDrive``, ``hal.cubemars.CubeMarsWheel``): the IDs it reads and sends, one
    received frame (``take``), the tick's command, the arming and disarming frames, and its
    feedback attributes (wheel angle relative to the body [rad], rate [rad/s], measured torque
    [N m], state, error), read by the loop as plain attributes."""

    side: str
    armed: bool
    read_ids: frozenset
    tx_ids: frozenset
    #: its feedback comes on its own clock (cyclic), not in answer to each Sync
    feedback_cyclic: bool
    #: why it may not be balanced on (0: it may; a drive that can refuse says why in refusal_text())
    refused: int
    # the feedback, wheel side: angle relative to the body [rad], rate [rad/s], measured torque
    # [N m], the twip DriveState, and the counters the firmware's status reports
    position_rad: float
    velocity_rps: float
    torque_meas_nm: float
    state: int
    faults: int
    updates: int
    status_updates: int
    rejected: int
    out_of_range: int
    stale: int
    #: its E2E receive counters (``count(status)``; hal.e2e.NoE2E for a drive without E2E)
    checker: Any

    def reset(self) -> None: ...
    def take(self, aid: int, data: Any, k8: int) -> int: ...
    def command(self, torque_nm: float, tick: int, on: bool, arm: bool = False) -> Any: ...
    def disarm_now(self, tick: int) -> Any: ...
    def missed_tick(self) -> None: ...
    def wait_frame(self, now: float) -> Any: ...
    def describe(self) -> str: ...
    def rate_hint(self, period_ms: float) -> str: ...


@dataclass(frozen=True)
class DriveEnv:
    """What building a drive needs besides its configuration: the twip DBC's codecs, the twip
    drive's encoder counts per revolution, the plausible wheel rate [rad/s] and the control rate [Hz]."""

    codecs: Any
    counts_per_rev: int = 16384
    max_wheel_rate_rps: float = 300.0
    rate_hz: float = 500.0


class DoctorContext(Protocol):
    """What ``twip doctor``'s catalogue gives a profile that describes its drive (:meth:`DriveProfile.doctor_device`):
    the firmware's device (the commands it sends are listed there), ``add(device, message)`` and
    the drive options of the robot file (``[drives]`` encoder_rate_ms, ...)."""

    fw: DeviceSpec
    options: dict

    def add(self, dev: DeviceSpec, spec: MsgSpec) -> None: ...


class DriveProfile(Protocol):
    """Everything about one drive family, in one object per profile name (:data:`REGISTRY`).

    Checked configuration (:class:`DriveConfig` asks its profile), the firmware's drive object, the
    IDs and frames it puts on the bus (ID check, bus budget, record), and the doctor's view of it
    (its catalogue entry, the verdicts on what was heard, the hint for an unknown ID). Its emulated
    node and how the simulator's faults reach it are the simulator's side (sim_bus/drives.py)."""

    name: str
    #: the node IDs (R, L) it takes when none are given; (None, None): the profile has no node ID
    default_nodes: tuple[int | None, int | None]
    #: the node ID range (inclusive); None: the drive has no node ID (fixed IDs)
    node_range: tuple[int, int] | None
    #: what its node ID is called in an error ("ODrive node ID")
    node_what: str
    #: the bit rate the drive ships with (what twip-fw's bus budget assumes without --bitrate)
    default_bitrate: int
    #: the motor models it takes (empty: no model setting)
    models: tuple[str, ...]
    #: the DriveConfig fields and [drives] keys that only this profile takes ("control_mode_endpoint")
    settings: tuple[str, ...]
    #: the robot file's [drives] options (the drives' own cyclic rates) it refuses, with the reason
    refused_options: tuple[tuple[str, ...], str]
    #: a profile without node IDs: why a robot file may not give one
    no_node_why: str
    #: robot-file keys of [drives.<side>] whose value is fixed ({"direction": 1}), and why
    fixed: dict[str, float]
    fixed_why: str

    def check(self, config: DriveConfig) -> None:
        """Refuse (ValueError, one line) what this profile cannot be configured as."""

    def make_drive(self, side: str, config: DriveConfig, env: DriveEnv) -> Drive: ...

    def bus_ids(self, config: DriveConfig) -> Iterable[int]:
        """Every ID this drive uses that the twip DBC does not define for it."""

    def filter_alias_ids(self, config: DriveConfig) -> Iterable[int]:
        """IDs the drive may take for its own (a receive filter that compares part of the ID)."""

    def twip_frames(self, side: str) -> tuple[str, ...]:
        """The twip DBC's messages this profile's drive on ``side`` sends or receives (the twip
        drive's own; empty for a drive with a DBC of its own)."""

    def bus_messages(self, config: DriveConfig) -> list:
        """Its own frames as cantools messages named ``<prefix>_<message>`` (hal.busload)."""

    def record_commands(self, config: DriveConfig, side: str) -> dict[int, Callable[[Any], float] | None]:
        """{frame ID: payload -> wheel torque in N m, or None for a frame that commands no torque}."""

    def dbc_name(self) -> str:
        """The DBC file of its own frames (export's channel sources)."""

    def doctor_device(self, config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec | None:
        """The doctor's catalogue entry for this drive (None: its frames are the twip DBC's nodes)."""


def get_profile(name: str) -> DriveProfile:
    """The profile object registered as ``name`` (:data:`REGISTRY`)."""
    import importlib

    try:
        module, attr = REGISTRY[name]
    except KeyError:
        raise ValueError(f"drive profile: one of {', '.join(PROFILES)}, got {name!r}") from None
    return getattr(importlib.import_module(module), attr)


class BaseProfile:
    """Defaults for a :class:`DriveProfile` (a profile with a node ID and a DBC of its own)."""

    name = ""
    default_nodes: tuple[int | None, int | None] = (None, None)
    node_range: tuple[int, int] | None = None
    node_what = "node ID"
    default_bitrate = 1_000_000
    models: tuple[str, ...] = ()
    settings: tuple[str, ...] = ()
    refused_options: tuple[tuple[str, ...], str] = ((), "")
    no_node_why = ""
    fixed: dict[str, float] = {}
    fixed_why = ""

    def check(self, config: DriveConfig) -> None:
        pass

    def filter_alias_ids(self, config: DriveConfig) -> Iterable[int]:
        return ()

    def twip_frames(self, side: str) -> tuple[str, ...]:
        return ()

    def doctor_device(self, config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec | None:
        return None


def drive_models(profile: str = "cubemars-mit") -> tuple[str, ...]:
    """The model names a profile takes (empty: the profile has no model setting)."""
    return tuple(get_profile(profile).models)


def profiles_with(setting: str) -> tuple[str, ...]:
    """The profiles that take ``setting`` (a DriveConfig field only some have: "model",
    "control_mode_endpoint"), for the one-line errors that say where it belongs."""
    if setting == "model":
        return tuple(p for p in PROFILES if get_profile(p).models)
    return tuple(p for p in PROFILES if setting in get_profile(p).settings)


@dataclass(frozen=True)
class DriveConfig:
    profile: str = DEFAULT_PROFILE
    node_id: int | None = None
    direction: int = 1
    gear_ratio: float = 1.0
    torque_limit_nm: float = 12.0
    #: the motor's model (cubemars-mit: a name of hal.cubemars.MODELS, required); None otherwise
    model: str | None = None
    #: odrive-0.6 only: the endpoint ID of axis0.controller.config.control_mode in the firmware
    #: version's flat_endpoints.json, to read the control mode back while arming (RxSdo/TxSdo);
    #: None: not read back (docs/devices/odrive.md says what that leaves unverified)
    control_mode_endpoint: int | None = None

    @property
    def node(self) -> int:
        """The node ID of a drive that has one (checked at construction)."""
        if self.node_id is None:
            raise ValueError(f"a {self.profile} drive has no node ID")
        return self.node_id

    @property
    def kind(self) -> DriveProfile:
        """This drive's profile object (:func:`get_profile`)."""
        return get_profile(self.profile)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"drive profile: one of {', '.join(PROFILES)}, got {self.profile!r}")
        prof = get_profile(self.profile)
        if self.direction not in (1, -1):
            raise ValueError(f"drive direction: +1 or -1, got {self.direction!r}")
        if not (self.gear_ratio > 0.0 and math.isfinite(self.gear_ratio)):
            raise ValueError(f"drive gear ratio: a finite number > 0, got {self.gear_ratio!r}")
        if not (self.torque_limit_nm > 0.0 and math.isfinite(self.torque_limit_nm)):
            raise ValueError(f"drive torque limit: a finite number > 0 N m, got {self.torque_limit_nm!r}")
        if prof.node_range is not None:
            lo, hi = prof.node_range
            if self.node_id is None or not lo <= self.node_id <= hi:
                raise ValueError(f"{prof.node_what}: {lo}..{hi}, got {self.node_id!r}")
        ep = self.control_mode_endpoint
        if ep is not None and "control_mode_endpoint" not in prof.settings:
            raise ValueError(
                f"drive control_mode_endpoint: an endpoint ID 0..65535, for "
                f"{', '.join(profiles_with('control_mode_endpoint'))} only, got {ep!r} for {self.profile}"
            )
        prof.check(self)
        models = tuple(prof.models)
        if not models and self.model is not None:
            raise ValueError(
                f"drive model: only for {', '.join(profiles_with('model'))}, not for {self.profile} drives, "
                f"got {self.model!r}"
            )
        if models and self.model not in models:
            got = "none given" if self.model is None else f"got {self.model!r}"
            raise ValueError(f"{self.profile} drive model: one of {', '.join(models)} (the motor's), {got}")


def default_configs() -> tuple[DriveConfig, DriveConfig]:
    """The configuration of both wheels when nothing names one (twip-fw's and twip-sim's default)."""
    return (DriveConfig(), DriveConfig())


def _pair(text: str | None, cast, what: str) -> tuple:
    if text is None:
        return (None, None)
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2:
        raise ValueError(f"{what}: two values R,L (e.g. 1,3), got {text!r}")
    try:
        return tuple(cast(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what}: two values R,L, got {text!r}") from None


def drive_configs(
    profile: str = DEFAULT_PROFILE,
    nodes: str | None = None,
    directions: str | None = None,
    gears: str | None = None,
    torque_limit_nm: float = 12.0,
    model: str | None = None,
    mode_endpoint: int | None = None,
) -> tuple[DriveConfig, DriveConfig]:
    """(right, left) from the command-line forms: ``--drives P --drive-nodes R,L --drive-dirs
    R,L --drive-gears R,L --drive-model NAME`` (one model for both wheels; cubemars-mit needs it,
    the other profiles refuse it)."""
    if profile not in PROFILES:
        raise ValueError(f"--drives: one of {', '.join(PROFILES)}, got {profile!r}")
    prof = get_profile(profile)
    models = tuple(prof.models)
    if models and model is None:
        raise ValueError(f"--drives {profile} needs --drive-model, the motors' model: one of {', '.join(models)}")
    if models and model not in models:
        import difflib

        near = difflib.get_close_matches(str(model), models, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"--drive-model: one of {', '.join(models)}, got {model!r}{hint}")
    if not models and model is not None:
        raise ValueError(f"--drive-model: only for --drives {', '.join(profiles_with('model'))}, not {profile}")
    node = _pair(nodes, lambda v: int(v, 0), "--drive-nodes")
    if node == (None, None):
        node = prof.default_nodes
    dirs = _pair(directions, int, "--drive-dirs")
    gear = _pair(gears, float, "--drive-gears")
    out = []
    for i in range(2):
        out.append(
            DriveConfig(
                profile,
                node[i],
                1 if dirs[i] is None else dirs[i],
                1.0 if gear[i] is None else gear[i],
                torque_limit_nm,
                model,
                mode_endpoint,
            )
        )
    r, l = out
    if r.node_id is not None and r.node_id == l.node_id:
        raise ValueError(f"--drive-nodes: the two drives need different node IDs, got {r.node_id} twice")
    return r, l


def profile_args(configs: tuple[DriveConfig, DriveConfig]) -> list[str]:
    """The command-line form of ``configs`` (what tools pass to twip-fw and twip-sim alike)."""
    r, l = configs
    # the defaults need no options (the torque limit is not one of them: the robot's controller's)
    if all(replace(c, torque_limit_nm=d.torque_limit_nm) == d for c, d in zip(configs, default_configs())):
        return []
    args = ["--drives", r.profile]
    if r.node_id is not None:
        args += ["--drive-nodes", f"{r.node_id},{l.node_id}"]
    args += ["--drive-dirs", f"{r.direction},{l.direction}", "--drive-gears", f"{r.gear_ratio:g},{l.gear_ratio:g}"]
    if r.model is not None:
        if l.model != r.model:
            raise ValueError(f"both drives need the same model, got {r.model!r} and {l.model!r}")
        args += ["--drive-model", r.model]
    if r.control_mode_endpoint is not None:
        args += ["--drive-mode-endpoint", str(r.control_mode_endpoint)]
    return args


def _nodes_help() -> str:
    nodes = {p: get_profile(p).default_nodes for p in PROFILES}
    defaults = "; ".join(f"{p} {r},{l}" for p, (r, l) in nodes.items() if r is not None)
    return f"drive node IDs, right,left (defaults: {defaults})"


class _NodesAction(argparse._StoreAction):
    """``--drive-nodes``, whose help lists every profile's default node IDs: written when the help
    is, so that building a parser imports no profile module (python-can, cantools)."""

    @property
    def help(self) -> str:
        return _nodes_help()

    @help.setter
    def help(self, value: str | None) -> None:
        pass


def add_drive_args(parser) -> None:
    """``--drives``, ``--drive-nodes``, ``--drive-dirs``, ``--drive-gears``, ``--drive-model``:
    twip-fw and twip-sim take the same options (give both the same values)."""
    g = parser.add_argument_group("drives (the same options for twip-fw and twip-sim)")
    g.add_argument(
        "--drives",
        choices=PROFILES,
        help="drive profile of both wheels (default twip; odrive-0.5: ODrive CANSimple 0.5.x, docs/devices/odrive.md)",
    )
    g.add_argument("--drive-nodes", metavar="R,L", action=_NodesAction, help="drive node IDs, right,left")
    g.add_argument("--drive-dirs", metavar="R,L", help="+1 or -1 each: -1 for a mirrored motor (default 1,1)")
    g.add_argument("--drive-gears", metavar="R,L", help="motor turns per wheel turn (default 1,1)")
    g.add_argument(
        "--drive-mode-endpoint",
        type=int,
        metavar="ID",
        help="odrive-0.6: the endpoint ID of axis0.controller.config.control_mode in your firmware's "
        "flat_endpoints.json; the firmware reads the mode back while arming and refuses to balance on "
        "anything but TORQUE_CONTROL (robot file: [drives] control_mode_endpoint)",
    )
    g.add_argument(
        "--drive-model",
        metavar="NAME",
        help="the motors' model, both wheels (cubemars-mit: required, one of hal.cubemars.MODELS such as "
        "AK80-9 or AK60-6, docs/devices/cubemars.md section 3; refused for the other profiles)",
    )


def add_imu_arg(parser) -> None:
    """``--imu`` for the tools that start both programs (twip run, compare, faults): the simulator
    emulates the sensor on a pty and the firmware reads it (twip-fw and twip-sim have their own)."""
    from .imus import DEFAULT_IMU, IMU_PROFILES

    parser.add_argument(
        "--imu",
        choices=IMU_PROFILES,
        default=DEFAULT_IMU,
        help="IMU profile (default twip: ImuMotion on CAN; witmotion, bno08x-rvc: a serial IMU the "
        "simulator emulates on a pseudo-terminal, docs/devices/serial-imu.md)",
    )


#: the argparse dests of add_drive_args
DRIVE_DESTS = ("drives", "drive_nodes", "drive_dirs", "drive_gears", "drive_model", "drive_mode_endpoint")


def configs_from_args(args, torque_limit_nm: float = 12.0):
    return drive_configs(
        args.drives or DEFAULT_PROFILE,
        args.drive_nodes,
        args.drive_dirs,
        args.drive_gears,
        torque_limit_nm,
        getattr(args, "drive_model", None),
        getattr(args, "drive_mode_endpoint", None),
    )


def configs_with_file(file_configs, args, torque_limit_nm: float = 12.0):
    """The drives of a program that read a robot file (``file_configs``) and took add_drive_args:
    the file's when no drive option is given; with ``--drive-model`` alone, the file's with that
    model (twip-sim emulating another motor than the file names); else the options' alone."""
    given = [k for k in DRIVE_DESTS if getattr(args, k, None) is not None]
    if not given:
        return tuple(file_configs)
    if given == ["drive_model"]:
        return tuple(replace(c, model=args.drive_model) for c in file_configs)
    return configs_from_args(args, torque_limit_nm)


def check_ids(configs, codecs: Any) -> None:
    """Refuse a configuration where a drive's IDs collide with a frame of the twip DBC or with the
    other drive's: an ODrive at node 0 would take the firmware's Sync (0x10) for Start_Anticogging.
    Every twip ID counts, also those of the twip drives that are not on the bus with other drives:
    the bus tools (record, completeness, busload) decode every frame with the twip DBC."""
    taken = {m.frame_id: m.name for m in codecs}
    used: dict[int, str] = {}
    for side, c in zip("RL", configs):
        prof = get_profile(c.profile)
        ids = set(prof.bus_ids(c))
        # IDs the drive may take for its own (a receive filter that compares part of the ID)
        alias = set(prof.filter_alias_ids(c))
        clash = sorted((ids | alias) & set(taken))
        if clash:
            which = ", ".join(f"0x{i:03X} {taken[i]}" for i in clash[:4])
            r, l = prof.default_nodes
            raise ValueError(
                f"drive {side}: {c.profile} ID {c.node_id} uses {which}, which the twip DBC already has: choose "
                f"another (the defaults are {r} and {l})"
            )
        both = sorted(ids & set(used))
        if both:
            raise ValueError(
                f"drive {side}: {c.profile} ID {c.node_id} shares 0x{both[0]:03X} with drive {used[both[0]]}: "
                "give each drive its own IDs"
            )
        used.update({i: side for i in ids})


def default_bitrate(configs) -> int:
    """The lowest default bit rate of the configured drives (ODrive: 250 kbit/s): what twip-fw's
    bus budget assumes without --bitrate."""
    return min(get_profile(c.profile).default_bitrate for c in configs)


def bus_database(configs, db: Any = None) -> Any:
    """The messages on a bus with these drives, for ``hal.busload``: the twip DBC without the
    twip drive frames of wheels whose profile does not use them, plus those drives' own frames
    (named ``<prefix><node>_<message>``)."""
    import cantools

    from .dbc import load_database

    base = load_database() if db is None else db
    out = cantools.database.Database()
    # every twip frame some profile's drive claims, less those the configured drives use
    claimed = {n for p in PROFILES for side in "RL" for n in get_profile(p).twip_frames(side)}
    used = {n for side, c in zip("RL", configs) for n in get_profile(c.profile).twip_frames(side)}
    drop = claimed - used
    own = [m for c in configs for m in get_profile(c.profile).bus_messages(c)]
    if not own and not drop & {m.name for m in base.messages}:
        return base  # the twip DBC as it is
    for m in base.messages:
        if m.name not in drop:
            out.messages.append(m)
    out.messages.extend(own)
    out.refresh()
    return out


def make_drives(
    configs, codecs: Any, *, counts_per_rev: int = 16384, max_wheel_rate_rps: float = 300.0, rate_hz=500.0
) -> tuple[Drive, ...]:
    """The firmware's two drive objects for ``configs`` (right, left)."""
    check_ids(configs, codecs)
    env = DriveEnv(codecs, counts_per_rev, max_wheel_rate_rps, rate_hz)
    return tuple(get_profile(c.profile).make_drive(side, c, env) for side, c in zip("RL", configs))


def record_commands(configs) -> dict:
    """{frame ID: (side, payload -> wheel torque in N m, or None)} of the drives' torque commands
    (tools/logparse.py); empty for twip drives (their MotorCmd is in the twip DBC)."""
    out = {}
    for side, c in zip("RL", configs or ()):
        for aid, fn in get_profile(c.profile).record_commands(c, side).items():
            out[aid] = (side, fn)
    return out
