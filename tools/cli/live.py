"""``twip live``: listen on the bus (never sending) and serve the decoded signals over Foxglove's
WebSocket protocol (:mod:`tools.live`, docs/visualize.md); with ``--tune`` (opt-in) the firmware's
parameters too, to Foxglove's Parameters panel (:mod:`tools.tune.foxglove`, docs/tune.md)."""

from __future__ import annotations

import argparse
import sys

from ..errors import UsageError
from .options import add_robot_file_arg


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {v}")
    return v


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


class _DeprecatedBus(argparse.Action):
    """``twip live --bus IFACE``: the interface, as --interface, with a one-line warning."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(
            "twip live: warning: --bus is deprecated here, give --interface (--bus names a transport in "
            "twip run, compare and faults)",
            file=sys.stderr,
        )
        setattr(namespace, self.dest, values)


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "live",
        help="serve the bus live to Foxglove (WebSocket): decoded signals per DBC message, listening only",
        description="Open the bus receive-only (as candump; no frame is ever sent) and serve what it hears "
        "with foxglove-sdk's WebSocket server: /can/<Message> decoded against the DBC (a channel is "
        "advertised when its message is first heard) and /can/raw, the channels of twip export --mcap. In "
        "Foxglove: Open connection, Foxglove WebSocket, ws://HOST:PORT; the layout docs/foxglove-layout.json "
        "has the tuner's panels. Bus options follow python-can (without them: CAN_INTERFACE / CAN_CHANNEL, "
        "python-can config files, else vcan0 where it is up, else the default udp_multicast group and port "
        'that twip-fw and twip-sim use when started by hand). Prints a {"ready": ...} JSON line on stdout '
        'when serving and a {"live": ...} line of counts when it ends (SIGINT, SIGTERM, --duration).',
    )
    b = p.add_argument_group("the bus (listened to, never sent on)")
    b.add_argument(
        "--interface", metavar="INTERFACE", help="python-can interface: socketcan, udp_multicast, virtual, slcan, ..."
    )
    # --bus is the transport of twip run, compare and faults: here it was the interface (kept, deprecated)
    b.add_argument("--bus", dest="interface", action=_DeprecatedBus, help=argparse.SUPPRESS)
    b.add_argument("--channel", help="can0 / vcan0 (socketcan), a multicast group (udp_multicast), a serial port")
    b.add_argument("--bus-port", type=_port, metavar="PORT", help="UDP port of a udp_multicast bus (twip-fw's --port)")
    b.add_argument("--bitrate", type=int, metavar="BPS", help="bit rate in bit/s (hardware interfaces)")
    add_robot_file_arg(
        b,
        metavar="ROBOT.TOML",
        help="the robot file: its [bus] (the options above override it) and its drives (which DBC messages)",
    )
    from hal.drives import add_drive_args

    add_drive_args(p)
    s = p.add_argument_group("the WebSocket server")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0: every one)")
    s.add_argument(
        "--port", type=_port, default=8765, help="TCP port (default 8765, Foxglove's; 0: any free port, printed)"
    )
    s.add_argument(
        "--max-rate",
        type=_nonneg,
        default=0.0,
        metavar="HZ",
        help="at most this many messages per second per channel (default 0: every frame; the bus carries "
        "500 Hz messages, a view rarely needs more than 50)",
    )
    s.add_argument(
        "--max-lag",
        type=_nonneg,
        default=0.25,
        metavar="S",
        help="a frame that waited longer than S seconds in this process's socket is skipped, not shown late "
        "(default 0.25; 0: show every frame however late)",
    )
    s.add_argument(
        "--nice",
        type=int,
        default=10,
        metavar="N",
        help="run at this scheduling niceness increment (default 10: the firmware, the simulator and the "
        "recorder come first on a shared machine; 0: as they are)",
    )
    s.add_argument(
        "--duration", type=_nonneg, metavar="S", help="stop after S seconds of wall time (default: until Ctrl-C)"
    )
    t = p.add_argument_group("the firmware's parameters (opt-in: without --tune nothing is ever sent)")
    t.add_argument(
        "--tune",
        action="store_true",
        help="also serve the firmware's parameters to Foxglove's Parameters panel: get and set through the "
        "requests of twip tune and the firmware's rules (docs/tune.md); this sends ParamReq frames",
    )
    t.add_argument(
        "--token",
        metavar="TOKEN",
        help="--tune: the secret a client gives to /tune/login before its gets and sets are served (default: "
        "TWIP_HOST_TOKEN from the environment); required with a --host other than loopback",
    )
    p.set_defaults(func=_do_live)


def _do_live(args) -> int:
    from hal.bus import BusOpenError

    from ..export import bus_signals
    from ..live import serve

    kw: dict = {}
    drives = None
    if args.config:
        from hal.robotfile import RobotFileError, load

        try:
            rf = load(args.config)
        except RobotFileError as e:
            raise UsageError(str(e)) from None
        kw.update(rf.bus.kwargs())
        drives = rf.drives
        if args.drives:
            raise UsageError("--config gives the drives: leave out --drives*")
    if args.drives:
        from hal.drives import drive_configs

        try:
            drives = drive_configs(
                args.drives, args.drive_nodes, args.drive_dirs, args.drive_gears, model=args.drive_model
            )
        except ValueError as e:
            raise UsageError(str(e)) from None
    for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate)):
        if v is not None:
            kw[k] = v
    if args.bus_port is not None:
        kw["port"] = args.bus_port
    if (kw.get("interface") or "") == "udp_multicast":
        kw.setdefault("hop_limit", 0)  # kept on this host, as every twip program does
    if "port" in kw and kw.get("interface") not in (None, "udp_multicast"):
        raise UsageError(f"--bus-port: a udp_multicast option, the interface is {kw['interface']}")
    if not 0 <= args.nice <= 19:
        raise UsageError(f"--nice: must be in 0..19, got {args.nice}")
    token = None
    if args.token is not None and not args.tune:
        raise UsageError("--token: with --tune (without it twip live changes nothing and asks for no token)")
    if args.tune:
        from ..foxglove_access import require_token, token_from

        token = token_from(args.token)
        try:
            require_token(args.host, token, "--host")
        except ValueError as exc:
            raise UsageError(f"--tune: {exc}") from None
    if args.nice:
        import os

        os.nice(args.nice)
    tune = None
    if args.tune:
        from ..tune.client import TuneError, open_client
        from ..tune.foxglove import TuneParameters

        try:
            client = open_client(kw)
        except BusOpenError as e:
            raise UsageError(f"cannot open the bus: {e}") from None
        try:
            client.connect()
            tune = TuneParameters(client, token)
            tune.load()
        except TuneError as e:
            client.close()
            print(f"twip live: error: --tune: {e}", file=sys.stderr)
            return e.code
    try:
        stats = serve(
            kw,
            bus_signals(drives),
            args.host,
            args.port,
            args.max_rate,
            args.duration,
            max_lag_s=args.max_lag,
            tune=tune,
        )
    except BusOpenError as e:
        raise UsageError(f"cannot open the bus: {e}") from None
    except RuntimeError as e:  # the server could not listen (port in use, ...)
        if "address" in str(e).lower() or "bind" in str(e).lower():
            raise UsageError(f"--port {args.port}: {e}") from None
        raise
    finally:
        if tune is not None:
            tune.client.close()
    return 0 if stats is not None else 1
