"""``twip doctor``: listen to the robot's bus and say which devices are there, healthy, at their rates.

Exit codes: 0 every device the robot file expects is present and healthy; 1 a problem (each one named:
missing, silent, in error, wrong rate, the bus in error); 2 a bad robot file (its loader's one line),
bad options, or a bus that cannot be opened (one line, before any listening, as twip-fw).
``--interface/--channel/--port/--bitrate`` override the file's [bus] (:mod:`tools.busopts`).
The listening and the verdicts are :mod:`tools.doctor`; ``docs/doctor.md`` the user's page.
"""

from __future__ import annotations

import argparse
import json

from ..busopts import add_bus_args, with_bus_options
from ..errors import UsageError
from .options import add_robot_file_arg


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 < v <= 3600.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 3600] s, got {text}")
    return v


def add_subparser(sub) -> None:
    from ..doctor import DEFAULT_LISTEN_S, TOLERANCE

    p = sub.add_parser(
        "doctor",
        help="listen to the robot's bus (never sending) and check its devices against the robot file",
        description="Opens the bus of the robot file (receive only: no frame is sent) and, for a serial IMU, its "
        "port (read only), listens for --listen seconds and prints every node heard: its profile (twip "
        "DRV_R/DRV_L/IMU/HOST/FW/SIM, ODrive node N, CubeMars motor N), its state and errors by their DBC "
        "names, and the rate of each message against what the file expects (per Sync tick when the "
        f"firmware's Sync is on the bus, else per wall second; tolerance +-{100 * TOLERANCE:g} %). "
        "Unknown IDs are listed as unknown. Exit 0: every expected device present and healthy; 1: problems "
        "(missing, silent, in error, wrong rate, bus in error), each named; 2: a bad robot file or options, or a "
        "bus that cannot be opened. The bus options override the file's [bus] (e.g. --interface udp_multicast "
        "--channel GROUP --port PORT: a twip-sim started with the same file).",
    )
    add_robot_file_arg(p, required=True, metavar="ROBOT.TOML", help="the robot file (docs/robot-file.md)")
    add_bus_args(p)
    p.add_argument(
        "--listen",
        type=_positive,
        default=DEFAULT_LISTEN_S,
        metavar="S",
        help=f"how long to listen, in s of wall time (default {DEFAULT_LISTEN_S:g})",
    )
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_do_doctor)


def _do_doctor(args) -> int:
    from hal.bus import BusOpenError
    from hal.robotfile import RobotFileError, load

    from ..doctor import diagnose, format_text, open_listener

    try:
        rf = load(args.config)
    except RobotFileError as exc:
        raise UsageError(str(exc)) from None
    rf = with_bus_options(rf, args)
    try:
        bus = open_listener(rf)
    except BusOpenError as exc:  # before any device is listed: nothing could be heard
        raise UsageError(str(exc)) from None
    try:
        rep = diagnose(rf, args.listen, bus=bus)
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps(rep, default=str))
    else:
        print(format_text(rep))
    return int(rep["exit"])
