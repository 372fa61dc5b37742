"""``twip busload``: the CAN bus load of a configuration, per message and per bit rate."""

from __future__ import annotations

import json
import math

from hal import busload as BL

from ..errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "busload",
        help="bus load of a control rate: frames and bits per second per message, load per bit rate",
        description="Frames per second of every DBC message at the control rate (docs/bus-protocol.md: per tick "
        "Sync, MotorCmd_R/L, MotorFb_R/L, ImuMotion, DriveCmd; every 5th tick ImuAccel, MotorStatus_R/L; "
        "every --status-every ticks the six status/telemetry frames; heartbeats at 10 Hz), bits per "
        "frame with worst-case bit stuffing (135 for 8 bytes; 111 without), the load at 125k, 250k, "
        "500k and 1M bit/s and the highest control rate under --limit.",
    )
    p.add_argument("--rate", type=float, default=500.0, metavar="HZ", help="control rate in Hz (default 500)")
    p.add_argument(
        "--status-every",
        type=int,
        default=5,
        metavar="N",
        help="status and telemetry every N ticks (default 5, as twip-fw)",
    )
    p.add_argument(
        "--limit",
        type=float,
        default=BL.DEFAULT_LIMIT,
        metavar="FRACTION",
        help=f"bus load limit as a fraction (default {BL.DEFAULT_LIMIT:g})",
    )
    p.add_argument(
        "--with-sim",
        action="store_true",
        help="include the simulator's frames (truth 0x600-0x604 every tick, Heartbeat_SIM)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    from hal.drives import add_drive_args

    add_drive_args(p)
    p.set_defaults(func=_do_busload)


def format_summary(s: dict) -> str:
    lines = [
        f"control rate {s['rate_hz']:g} Hz, status every {s['status_every']} ticks, "
        f"simulator frames {'included' if s['include_sim'] else 'excluded'}"
    ]
    w = max(len(m["name"]) for m in s["messages"])
    lines.append(
        f"{'message':<{w}}  {'id':>5}  {'rule':>8}  {'frames/s':>9}  {'bits':>4}  {'bits/s':>10}  {'dbc ms':>6}"
    )
    for m in s["messages"]:
        lines.append(
            f"{m['name']:<{w}}  0x{m['frame_id']:03X}  {m['rule']:>8}  {m['frames_per_s']:>9.1f}  "
            f"{m['bits_per_frame']:>4d}  {m['bits_per_s']:>10.0f}  {m['dbc_cycle_ms'] if m['dbc_cycle_ms'] else '-':>6}"
        )
    lines.append(
        f"{'total':<{w}}  {'':>5}  {'':>8}  {s['frames_per_s']:>9.1f}  {'':>4}  {s['bits_per_s']:>10.0f}"
        f"   ({s['bits_per_s_nominal']:.0f} bit/s without stuffing)"
    )
    lines.append("")
    lim = 100.0 * s["limit"]
    lines.append(
        f"{'bit rate':>10}  {'load':>7}  {'no stuff':>8}  {'fits ' + format(lim, 'g') + ' %':>9}  "
        f"{'max rate':>10}  {'(no stuff)':>10}"
    )
    for b in s["bitrates"]:
        lines.append(
            f"{b['bitrate'] // 1000:>6} kbit  {100 * b['load']:>6.1f}%  {100 * b['load_nominal']:>7.1f}%  "
            f"{'yes' if b['fits'] else 'NO':>9}  {b['max_rate_hz']:>7.1f} Hz  {b['max_rate_hz_nominal']:>7.1f} Hz"
        )
    lines.append(
        "load and max rate with worst-case bit stuffing (135 bits per 8-byte frame); "
        "'no stuff': 111 bits per frame; 'dbc ms': the DBC's GenMsgCycleTime (for 500 Hz)"
    )
    return "\n".join(lines)


def _do_busload(args) -> int:
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise UsageError(f"--rate: must be a positive number of Hz, got {args.rate:g}")
    if args.status_every < 1:
        raise UsageError(f"--status-every: must be >= 1, got {args.status_every}")
    if not (0.0 < args.limit <= 1.0):
        raise UsageError(f"--limit: must be a fraction in (0, 1], got {args.limit:g}")
    from hal.drives import bus_database, configs_from_args

    try:
        drives = configs_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    db = bus_database(drives)
    s = BL.summary(args.rate, args.limit, args.status_every, args.with_sim, db=db)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(format_summary(s))
    return 0
