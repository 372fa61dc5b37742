"""The bus options of the ``twip`` commands that open a robot file's bus (``twip doctor``, ``twip
bringup``): ``--interface``, ``--channel``, ``--port``, ``--bitrate``, as twip-fw and twip-sim take
them, over the file's [bus] table.

So one robot file serves the robot and the simulator: ``twip doctor --config
examples/table2-odrive-0.6.toml --interface udp_multicast --channel GROUP --port PORT`` listens to a
``twip-sim ... --config examples/table2-odrive-0.6.toml`` started on that group and port, without a
robot file written for it. An interface other than the file's drops the file's channel and port
(they belong to its own interface: socketcan can0's channel is no multicast group), as twip-fw does
(``firmware_py.main.parse_args``).

Also the transports and defaults of the commands that start twip-sim and twip-fw on a bus (``twip
run``, ``compare``, ``faults``, ``soak``; the runs themselves are :mod:`tools.busrun`). Light at
import (argparse only): ``twip``'s parser uses it, and imports neither python-can nor numpy.
"""

from __future__ import annotations

import argparse
from typing import Any

#: the options, in the order the other programs give them
BUS_OPTIONS = ("interface", "channel", "port", "bitrate")

#: ``--bus`` of the commands that run over a bus (tools.busrun.resolve_bus)
BUS_CHOICES = ("auto", "udp", "socketcan")
#: twip-sim's start-up: imports, and a first numba compile on a slow machine, in s
SIM_START_TIMEOUT_S = 300.0
#: --realtime runs of twip run and twip compare against the simulator: the firmware holds through
#: 100 missed ticks (200 ms at 500 Hz) before its IMU timeout. The simulated devices are a Python
#: process on a shared 2-core VM: a stall of its vCPU (50-140 ms) leaves its answers that late,
#: and catching up takes as long again (docs/realtime.md: a climb faulted with 26 in a row
#: at --max-missed 25). A robot's devices are hardware: its robot file keeps its own limit.
RT_MAX_MISSED = 100


def _udp_port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 1..65535, got {v}")
    return v


def _bitrate(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a bit rate in bit/s: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0 bit/s, got {v}")
    return v


def add_bus_args(p: argparse.ArgumentParser, title: str = "bus (default: the robot file's [bus])") -> None:
    """``--interface``, ``--channel``, ``--port``, ``--bitrate`` in a group of ``p`` (default None:
    the robot file's value)."""
    b = p.add_argument_group(title)
    b.add_argument("--interface", help="python-can interface: socketcan, udp_multicast, virtual, slcan, ...")
    b.add_argument(
        "--channel", help="channel: can0 / vcan0 (socketcan), a multicast group (udp_multicast), a serial port (slcan)"
    )
    b.add_argument("--port", type=_udp_port, metavar="PORT", help="UDP port (udp_multicast only)")
    b.add_argument("--bitrate", type=_bitrate, metavar="BPS", help="bit rate in bit/s (hardware interfaces)")


def given(args: Any) -> dict:
    """The bus options given on the command line (option -> value)."""
    return {k: getattr(args, k) for k in BUS_OPTIONS if getattr(args, k, None) is not None}


def with_bus_options(rf: Any, args: Any) -> Any:
    """The robot file ``rf`` (``hal.robotfile.RobotFile``) with its [bus] overridden by the options
    in ``args``. :raises tools.errors.UsageError: ``--port`` on an interface other than udp_multicast."""
    from dataclasses import replace

    from .errors import UsageError

    over = given(args)
    if not over:
        return rf
    bus = rf.bus
    if "interface" in over and over["interface"] != bus.interface:
        bus = replace(bus, channel=None, port=None)
    bus = replace(bus, **over)
    if "port" in over and bus.interface != "udp_multicast":
        raise UsageError(f"--port: a udp_multicast option, the interface is {bus.interface or '(unset)'}")
    return replace(rf, bus=bus)
