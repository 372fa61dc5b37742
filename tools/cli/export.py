"""``twip export``: a recorded run as MCAP for Foxglove and PlotJuggler (:mod:`tools.export`,
docs/visualize.md)."""

from __future__ import annotations

import json

from ..errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a recorded run as MCAP: decoded signals per DBC message, the raw frames, the run's metadata",
        description="Read RUN_DIR's bus log (bus.log, else bus.blf; or a log file given as RUN_DIR) and write "
        "an MCAP file: one channel per DBC message of the run's bus (/can/<Message>, JSON, its schema "
        "generated from the DBC: units, ranges, value tables as enums), /can/raw with every frame, and the "
        "run's metadata (scenario, controller, seed, robot file, versions) with info.json, the robot file "
        "and the DBC files attached. Open it in Foxglove or PlotJuggler (docs/visualize.md).",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (twip run --out, runs/...) or a bus log file")
    p.add_argument(
        "--mcap",
        nargs="?",
        const="",
        metavar="FILE",
        help="write MCAP to FILE (default: RUN_DIR/run.mcap); the only format so far, so required",
    )
    p.add_argument(
        "--clock",
        choices=("auto", "bus", "tick"),
        default="auto",
        help="log_time of each message: tick (the simulated time of the frame's control tick), bus (the "
        "recorder's receive time) or auto (default: tick for lockstep runs, bus for real-time runs and logs "
        "without info.json); publish_time is always the receive time",
    )
    p.add_argument(
        "--partial",
        action="store_true",
        help="export an interrupted run too (its folder holds PARTIAL: the log ends mid-run, no info.json); "
        "refused without it",
    )
    p.add_argument("--json", action="store_true", help="print what was written as one JSON object (and no progress)")
    p.set_defaults(func=_do_export)


def _do_export(args) -> int:
    from ..export import ExportError, export_mcap

    if args.mcap is None:
        raise UsageError("choose the output: --mcap [FILE] (MCAP, for Foxglove and PlotJuggler)")
    try:
        s = export_mcap(args.run_dir, args.mcap or None, clock=args.clock, quiet=args.json, partial_ok=args.partial)
    except ExportError as e:
        raise UsageError(str(e)) from None
    if args.json:
        print(json.dumps(s.as_dict(), indent=2))
    else:
        print(s.line())
    return 0
