"""Drive profiles: which motor drive each wheel has, and the one factory that builds it.

A profile is one class with the loop's drive interface (``hal.devices.MotorDriver`` for ``twip``,
``hal.odrive.ODriveDrive`` for ``odrive-0.5``): ``read_ids``/``tx_ids``, ``take``, ``command``,
``disarm_now``, ``missed_tick``, ``armed`` and the feedback attributes. The loop never asks which
profile a drive has.

Configuration per wheel (:class:`DriveConfig`): profile, node ID, direction (+1: the drive's
positive turn rolls the wheel forward; -1: mirrored, as a left motor usually is), gear ratio (motor
turns per wheel turn), torque limit (wheel side, N m), and for ``cubemars-mit`` the motor's model
(``hal.cubemars.MODELS``: its MIT-mode ranges scale every value, so it is required; None for the
other profiles, which refuse one). The simulator's emulated drives take the same
configuration (``twip-sim --drives``), so the firmware and the emulation agree by construction; on a
robot the numbers must match the drives' own configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = [
    "PROFILES",
    "NODE_RANGE",
    "DriveConfig",
    "drive_configs",
    "drive_models",
    "make_drives",
    "check_ids",
    "profile_args",
]

PROFILES = ("twip", "odrive-0.5", "odrive-0.6", "cubemars-mit")
#: profile -> (firmware module, simulator module). A profile module other than twip provides, on
#: the firmware side: ``make_drive(side, config, max_wheel_rate_rps, rate_hz)``, ``bus_ids(config)``
#: (every ID it uses), ``bus_messages(config)`` (cantools messages named ``<prefix>_<message>``
#: for hal.busload), ``record_commands(config, side)`` ({frame ID: wheel torque from the payload,
#: or None for a frame that commands no torque}), ``DEFAULT_BITRATE``; on the simulator side
#: ``make_node(side, config, watchdog_s, options)`` (sim_bus.<module>)
MODULES = {
    "odrive-0.5": ("hal.odrive", "sim_bus.odrive"),
    "odrive-0.6": ("hal.odrive", "sim_bus.odrive"),
    "cubemars-mit": ("hal.cubemars", "sim_bus.cubemars"),
}


def profile_module(profile: str, side: str = "hal"):
    import importlib

    return importlib.import_module(MODULES[profile][0 if side == "hal" else 1])


#: default node IDs per profile (R, L): ODrive nodes 3 and 5 keep clear of every ID of the twip DBC
#: (nodes 0, 1, 2, 4 and 8 do not: Sync 0x10 is node 0's Start_Anticogging, MotorCmd_L 0x21 node
#: 1's Heartbeat, ImuMotion 0x40 node 2's NMT)
#: CubeMars motors 6 and 7 (master IDs 14 and 15): no twip ID shares their low 7 bits, which the
#: reference firmware's receive filter alone compares (hal.cubemars.filter_alias_ids)
DEFAULT_NODES = {"twip": (None, None), "odrive-0.5": (3, 5), "odrive-0.6": (3, 5), "cubemars-mit": (6, 7)}
#: node ID range per drive profile (ODrive CANSimple: a 6-bit node ID; CubeMars: 7-bit, and 0 is
#: the master ID the motors answer on by default): checked by DriveConfig, and so by every reader
NODE_RANGE = {"odrive-0.5": (0, 63), "odrive-0.6": (0, 63), "cubemars-mit": (1, 127)}
#: the profiles whose drives need their model named (hal.cubemars.MODELS)
MODEL_PROFILES = ("cubemars-mit",)


def drive_models(profile: str = "cubemars-mit") -> tuple[str, ...]:
    """The model names a profile takes (empty: the profile has no model setting)."""
    if profile not in MODEL_PROFILES:
        return ()
    # through the registry (MODULES), as every profile module is reached: the profile modules
    # import this module's DriveConfig for their types, so a direct import would be a cycle
    return tuple(profile_module(profile).MODELS)


@dataclass(frozen=True)
class DriveConfig:
    profile: str = "twip"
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
        """The node ID of a drive that has one (every profile but twip, checked at construction)."""
        if self.node_id is None:
            raise ValueError(f"a {self.profile} drive has no node ID")
        return self.node_id

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"drive profile: one of {', '.join(PROFILES)}, got {self.profile!r}")
        if self.direction not in (1, -1):
            raise ValueError(f"drive direction: +1 or -1, got {self.direction!r}")
        if not (self.gear_ratio > 0.0 and math.isfinite(self.gear_ratio)):
            raise ValueError(f"drive gear ratio: a finite number > 0, got {self.gear_ratio!r}")
        if not (self.torque_limit_nm > 0.0 and math.isfinite(self.torque_limit_nm)):
            raise ValueError(f"drive torque limit: a finite number > 0 N m, got {self.torque_limit_nm!r}")
        if self.profile == "twip" and (self.direction != 1 or self.gear_ratio != 1.0):
            raise ValueError("the twip drive reports the wheel itself: direction +1 and gear ratio 1 only")
        if self.profile in NODE_RANGE:
            lo, hi = NODE_RANGE[self.profile]
            if self.node_id is None or not lo <= self.node_id <= hi:
                what = "CubeMars motor ID" if self.profile == "cubemars-mit" else "ODrive node ID"
                raise ValueError(f"{what}: {lo}..{hi}, got {self.node_id!r}")
        ep = self.control_mode_endpoint
        if ep is not None and (self.profile != "odrive-0.6" or isinstance(ep, bool) or not 0 <= ep <= 0xFFFF):
            raise ValueError(
                f"drive control_mode_endpoint: an endpoint ID 0..65535, for odrive-0.6 only (0.5 has no RxSdo), "
                f"got {ep!r} for {self.profile}"
            )
        models = drive_models(self.profile)
        if not models and self.model is not None:
            raise ValueError(f"drive model: only for cubemars-mit, not for {self.profile} drives, got {self.model!r}")
        if models and self.model not in models:
            got = "none given" if self.model is None else f"got {self.model!r}"
            raise ValueError(f"{self.profile} drive model: one of {', '.join(models)} (the motor's), {got}")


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
    profile: str = "twip",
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
    models = drive_models(profile)
    if models and model is None:
        raise ValueError(f"--drives {profile} needs --drive-model, the motors' model: one of {', '.join(models)}")
    if models and model not in models:
        import difflib

        near = difflib.get_close_matches(str(model), models, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"--drive-model: one of {', '.join(models)}, got {model!r}{hint}")
    if not models and model is not None:
        raise ValueError(f"--drive-model: only for --drives cubemars-mit, not {profile}")
    node = _pair(nodes, lambda v: int(v, 0), "--drive-nodes")
    if node == (None, None):
        node = DEFAULT_NODES[profile]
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
    if r.profile == "twip" and l.profile == "twip":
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


def add_drive_args(parser) -> None:
    """``--drives``, ``--drive-nodes``, ``--drive-dirs``, ``--drive-gears``, ``--drive-model``:
    twip-fw and twip-sim take the same options (give both the same values)."""
    g = parser.add_argument_group("drives (the same options for twip-fw and twip-sim)")
    g.add_argument(
        "--drives",
        choices=PROFILES,
        help="drive profile of both wheels (default twip; odrive-0.5: ODrive CANSimple 0.5.x, docs/devices/odrive.md)",
    )
    defaults = "; ".join(f"{p} {r},{l}" for p, (r, l) in DEFAULT_NODES.items() if r is not None)
    g.add_argument("--drive-nodes", metavar="R,L", help=f"drive node IDs, right,left (defaults: {defaults})")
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
    parser.add_argument(
        "--imu",
        choices=("twip", "witmotion", "bno08x-rvc"),
        default="twip",
        help="IMU profile (default twip: ImuMotion on CAN; witmotion, bno08x-rvc: a serial IMU the "
        "simulator emulates on a pseudo-terminal, docs/devices/serial-imu.md)",
    )


#: the argparse dests of add_drive_args
DRIVE_DESTS = ("drives", "drive_nodes", "drive_dirs", "drive_gears", "drive_model", "drive_mode_endpoint")


def configs_from_args(args, torque_limit_nm: float = 12.0):
    return drive_configs(
        args.drives or "twip",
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
        from dataclasses import replace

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
        if c.profile == "twip":
            continue
        mod = profile_module(c.profile)
        ids = set(mod.bus_ids(c))
        # IDs the drive may take for its own (a receive filter that compares part of the ID)
        alias = set(mod.filter_alias_ids(c.node_id)) if hasattr(mod, "filter_alias_ids") else set()
        clash = sorted((ids | alias) & set(taken))
        if clash:
            which = ", ".join(f"0x{i:03X} {taken[i]}" for i in clash[:4])
            raise ValueError(
                f"drive {side}: {c.profile} ID {c.node_id} uses {which}, which the twip DBC already has: choose "
                f"another (the defaults are {DEFAULT_NODES[c.profile][0]} and {DEFAULT_NODES[c.profile][1]})"
            )
        both = sorted(ids & set(used))
        if both:
            raise ValueError(
                f"drive {side}: {c.profile} ID {c.node_id} shares 0x{both[0]:03X} with drive {used[both[0]]}: "
                "give each drive its own IDs"
            )
        used.update({i: side for i in ids})


#: the bit rate a drive family ships with (what twip-fw's bus budget assumes without --bitrate)
def default_bitrate(configs) -> int:
    """The lowest default bit rate of the configured drives (ODrive: 250 kbit/s)."""
    return min(1_000_000 if c.profile == "twip" else profile_module(c.profile).DEFAULT_BITRATE for c in configs)


def bus_database(configs, db: Any = None) -> Any:
    """The messages on a bus with these drives, for ``hal.busload``: the twip DBC without the
    twip drive frames of wheels that have another profile, plus those drives' own frames (named
    ``ODrive<node>_<message>``)."""
    import cantools

    from .dbc import load_database

    base = load_database() if db is None else db
    out = cantools.database.Database()
    drop = set()
    for side, c in zip("RL", configs):
        if c.profile != "twip":
            drop |= {f"MotorCmd_{side}", f"MotorFb_{side}", f"MotorStatus_{side}", f"Heartbeat_DRV_{side}"}
    for m in base.messages:
        if m.name not in drop:
            out.messages.append(m)
    for c in configs:
        if c.profile != "twip":
            out.messages.extend(profile_module(c.profile).bus_messages(c))
    out.refresh()
    return out


def make_drives(configs, codecs: Any, *, counts_per_rev: int = 16384, max_wheel_rate_rps: float = 300.0, rate_hz=500.0):
    """The firmware's two drive objects for ``configs`` (right, left)."""
    from .devices import MotorDriver

    check_ids(configs, codecs)
    out = []
    for side, c in zip("RL", configs):
        if c.profile == "twip":
            out.append(MotorDriver(codecs, side, counts_per_rev, max_wheel_rate_rps))
        else:
            out.append(profile_module(c.profile).make_drive(side, c, max_wheel_rate_rps, rate_hz))
    return tuple(out)


def record_commands(configs) -> dict:
    """{frame ID: (side, payload -> wheel torque in N m, or None)} of the drives' torque commands
    (tools/logparse.py); empty for twip drives (their MotorCmd is in the twip DBC)."""
    out = {}
    for side, c in zip("RL", configs or ()):
        if c.profile != "twip":
            for aid, fn in profile_module(c.profile).record_commands(c, side).items():
                out[aid] = (side, fn)
    return out
