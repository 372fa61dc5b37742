"""``twip host``: the operator's program. Sends DriveCmd (E2E protected) and Heartbeat_HOST at the
DBC's cycle from an input (keyboard, a plan; docs/host.md), with E-stop, dead-man and the robot
file's [host] limits; shows the firmware's state. The body is :mod:`tools.host.run`."""

from __future__ import annotations

from ..busopts import add_bus_args


def _positive(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0 s, got {text}")
    return v


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "host",
        help="drive the robot: DriveCmd from the keyboard or a plan, with E-stop, dead-man and limits",
        description="The operator's program: sends DriveCmd (CRC, alive counter) and the HOST heartbeat "
        "at the DBC's cycle time, with the robot file's [host] limits and ramps, a latched E-stop, "
        "enable as a deliberate action (the 0 -> 1 edge), FaultReset with Enable 0, a dead-man, "
        "and references to zero when the input is lost. docs/host.md.",
    )
    p.add_argument("--config", required=True, metavar="ROBOT.TOML", help="the robot file (docs/robot-file.md)")
    p.add_argument(
        "--input",
        nargs="+",
        default=["keyboard"],
        metavar="KIND",
        help="keyboard (default: this terminal's keys), foxglove (a Foxglove WebSocket server: the Teleop "
        "panel on /cmd_vel, services /host/*), gamepad (a pad through evdev), or plan FILE (a plan file of "
        "timed commands, hal/plan.py)",
    )
    g = p.add_argument_group("--input gamepad (docs/host.md)")
    g.add_argument(
        "--mapping",
        metavar="NAME|FILE",
        help="the pad's mapping: xbox, dualshock, 8bitdo (tools/host/pads/) or a mapping file "
        "(default: the one whose names match the pad's, else xbox)",
    )
    g.add_argument(
        "--pad", metavar="DEVICE", help="the pad's event device, e.g. /dev/input/event5 (default: the first pad)"
    )
    g.add_argument(
        "--list",
        action="store_true",
        help="list the pads connected with their axes and buttons, then print their events live (to make a "
        "mapping; Ctrl-C ends, or --duration)",
    )
    f = p.add_argument_group("--input foxglove (docs/host.md)")
    f.add_argument(
        "--foxglove-bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="the address the server listens on (default 127.0.0.1: this computer only; another address needs --token)",
    )
    f.add_argument(
        "--foxglove-port",
        type=int,
        default=8765,
        metavar="PORT",
        help="the server's TCP port (default 8765; 0: any free)",
    )
    f.add_argument(
        "--token",
        metavar="TOKEN",
        help="the secret a client gives to /host/login before it gets control (default: TWIP_HOST_TOKEN from "
        "the environment); required with a --foxglove-bind other than loopback",
    )
    p.add_argument(
        "--clock",
        choices=("wall", "sync"),
        default="wall",
        help="the sender's clock: wall (default: real time, a robot) or sync (the bus's Sync ticks: a "
        "simulator in lockstep, where sim time is not wall time)",
    )
    p.add_argument("--no-view", action="store_true", help="no terminal view (the view redraws 5 times a second)")
    p.add_argument("--duration", type=_positive, metavar="S", help="end after S seconds of the host's clock")
    p.add_argument(
        "--event-log",
        metavar="PATH",
        help="append the operator's actions (keys) and the host's start and stop, one JSON line each, "
        "with their time.time() (for latency measurements against a bus log)",
    )
    p.add_argument("--json", action="store_true", help="at the end print the host's counters as one JSON object")
    add_bus_args(p)
    p.set_defaults(func=_do_host)


def _do_host(args) -> int:
    from ..host.run import run_host

    return run_host(args)
