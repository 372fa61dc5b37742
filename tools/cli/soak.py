"""``twip soak``: hours of the firmware against the simulator in lockstep over the bus (simulated
hours, real minutes): the climb and the standstill back to back, random faults from the fault
grammar injected and cleared, the host resetting after each FAULT; reports ticks, faults injected
and detected, resets, frames logged against frames sent, and the firmware's memory over time
(tools/soak.py, sim_bus/soak.py)."""

from __future__ import annotations

import json
import math

from ..errors import UsageError, plain
from .options import add_transport_arg


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "soak",
        help="hours of climb and standstill in lockstep with random faults; memory and record checked",
        description=plain(__doc__),
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--hours", type=float, help="simulated hours (default 1)")
    g.add_argument("--minutes", type=float, help="simulated minutes instead of hours (a short soak, as in CI)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenarios' noise and of the faults (default 0)")
    p.add_argument("--out", default="runs/soak", help="directory for the log and the report (default runs/soak)")
    p.add_argument(
        "--mem-every-ticks",
        type=int,
        default=50_000,
        help="the firmware's memory is sampled every N ticks (default 50000: 100 simulated s)",
    )
    add_transport_arg(
        p,
        "transport: udp (default: udp_multicast on loopback), socketcan (vcan0) or auto",
        default="udp",
    )
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_do_soak)


def _do_soak(args) -> int:
    from ..busrun import BusUnavailable, resolve_bus

    if args.minutes is not None:
        sim_s = args.minutes * 60.0
        what = "--minutes"
    else:
        sim_s = (1.0 if args.hours is None else args.hours) * 3600.0
        what = "--hours"
    if not (math.isfinite(sim_s) and 1.0 <= sim_s <= 1000 * 3600.0):
        raise UsageError(f"{what}: must give between 1 simulated s and 1000 h, got {sim_s:g} s")
    if args.mem_every_ticks < 100:
        raise UsageError(f"--mem-every-ticks: must be >= 100, got {args.mem_every_ticks}")
    try:
        resolve_bus(args.bus)
    except BusUnavailable as e:
        raise UsageError(str(e)) from None
    from ..progress import Progress
    from ..soak import format_report, run_soak

    with Progress(int(sim_s * 500), desc="soak", unit="tick", quiet=args.json) as bar:
        r = run_soak(sim_s, args.out, seed=args.seed, bus=args.bus, mem_every_ticks=args.mem_every_ticks, progress=bar)
    if args.json:
        print(json.dumps({k: v for k, v in r.items() if k != "memory_samples"}, indent=2))
    else:
        print(format_report(r))
        print(f"report: {args.out}/soak.json")
    ok = not r["errors"] and r["record_complete"] and r["frames_lost"] == 0 and r["ticks"] == r["ticks_planned"]
    return 0 if ok else 1
