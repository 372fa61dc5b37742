"""``twip bringup``: the checks before the first balance, the robot on a stand (tools/bringup.py,
docs/bringup.md)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys

from ..busopts import add_bus_args, with_bus_options
from ..errors import UsageError
from .options import add_robot_file_arg


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "bringup",
        help="checks before the first balance, the robot on a stand: drives, wheel directions, gear, IMU mounting",
        description="With the robot on a stand (wheels off the ground) and no firmware running: waits for the "
        "devices, spins each wheel with a small torque (sign and scale: the gear ratio), asks the operator to tilt "
        "the robot forward (the IMU's pitch sign and axis) and to turn each wheel forward by hand (the drives' "
        "directions), and names every robot-file key to change with its new value. "
        "Exit 0: all checks passed; 1: one failed; 2: a bad file or options, a bus that cannot be opened, or a "
        "firmware is running. The bus options override the file's [bus] (e.g. --interface udp_multicast "
        "--channel GROUP --port PORT: a twip-sim --wheels-up started with the same file).",
    )
    add_robot_file_arg(p, metavar="FILE", required=True, help="the robot file (TOML, hal.robotfile)")
    add_bus_args(p)
    p.add_argument(
        "--torque",
        type=float,
        metavar="NM",
        help="wheel torque of the spin test (default 0.5 N m, or 10 %% of the drive's torque_limit_nm if smaller)",
    )
    p.add_argument(
        "--spin-s", type=float, default=0.4, metavar="S", help="how long the torque is applied (default 0.4 s)"
    )
    p.add_argument("--yes", action="store_true", help="no prompts: the operator acts without being asked to")
    p.add_argument("--json", action="store_true", help="the result as one JSON object on stdout (progress on stderr)")
    p.add_argument("--imu-port", metavar="PATH", help="the serial IMU's port, instead of the file's imu.port")
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="wall-clock ticks (a robot); --no-realtime: lockstep with twip-sim (default: the file's "
        "loop.realtime, else lockstep, as twip-fw)",
    )
    p.add_argument(
        "--device-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for the devices' heartbeats (default 10)",
    )
    p.add_argument(
        "--identify",
        nargs="?",
        const="wheels-up.log",
        metavar="LOG",
        help="after the checks, drive each wheel through the identification's torque steps and record them to "
        "LOG (default wheels-up.log), for twip identify (docs/identify.md)",
    )
    p.set_defaults(func=_do_bringup)


def _do_bringup(args) -> int:
    from hal.bus import BusOpenError, open_node_bus
    from hal.codec import CodecSet
    from hal.robotfile import RobotFileError, load

    from .. import bringup as B

    if not (math.isfinite(args.spin_s) and 0.0 < args.spin_s <= 2.0):
        raise UsageError(f"--spin-s: must be in (0, 2] s, got {args.spin_s:g}")
    if args.torque is not None and not (math.isfinite(args.torque) and args.torque > 0.0):
        raise UsageError(f"--torque: must be a number > 0 N m, got {args.torque:g}")
    try:
        rf = load(args.config)
    except RobotFileError as exc:
        raise UsageError(str(exc)) from None
    rf = with_bus_options(rf, args)
    out = sys.stderr if args.json else sys.stdout

    def say(line: str) -> None:
        print(line, file=out, flush=True)

    try:
        bus = open_node_bus(None, (), **rf.bus.kwargs())
    except BusOpenError as exc:  # one line, exit 2, before anything is sent (as twip-fw)
        raise UsageError(str(exc)) from None
    old = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    bu = None
    try:
        heard = B.other_master(bus, CodecSet.from_dbc())
        if heard:
            raise UsageError(
                f"{heard} heard on {bus.channel_info}: a firmware (or another bring-up) is running; stop it first"
            )
        realtime = args.realtime if args.realtime is not None else bool(rf.loop.get("realtime", False))
        try:
            bu = B.Bringup(
                rf,
                bus,
                imu_port=args.imu_port,
                torque_nm=args.torque,
                spin_s=args.spin_s,
                realtime=realtime,
                ask=None if args.yes else B.stdin_prompt(),
                say=say,
                device_timeout_s=args.device_timeout,
                identify=args.identify,
            )
        except RobotFileError as exc:
            raise UsageError(str(exc)) from None
        except ValueError as exc:  # a drive configuration make_drives refuses
            raise UsageError(f"{rf.path}: {exc}") from None
        checks = bu.run()
    finally:
        signal.signal(signal.SIGTERM, old)
        if bu is not None:
            bu.close()
        bus.shutdown()
    for line in B.summary_lines(checks):
        say(line)
    if args.json:
        print(json.dumps({"bringup": bu.report()}), flush=True)
    return B.exit_code(checks)
