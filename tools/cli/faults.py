"""``twip faults``: the reliability report. A matrix of injected faults (sim_bus.faults), each at
several severities, on the climb and the standstill scenarios, in lockstep over the bus; the
firmware's reaction is read from the recorded log and its final status.

Columns: ``detected`` (a firmware counter rose or FAULT latched after the fault's onset),
``ticks_to_detect`` (from onset to the first FwStatus/FwCounters frame showing it; status frames
come every 5 ticks, so this is rounded up to 5), ``final_state``, ``fell`` (|pitch| beyond the
tip-over limit, from the truth frames), ``torque_out_of_limits`` (a MotorCmd beyond the torque
limit), ``bad_frames_used``: frame-level faults (corrupt, duplicate, replay, delay) count the
injected bad frames the firmware did not classify as bad (E2E counters and missed ticks against
the simulator's own injection counts); sensor-level faults (stuck, bias, encoder, driver) count
the ticks after detection on which torque was still commanded (a FAULT must zero it).
"""

from __future__ import annotations

import json
import sys
import time

from ..errors import UsageError, plain
from ..fault_matrix import (  # the library of this command
    KEYS,
    MATRIX,
    ONSET,
    QUICK,
    run_case,
)
from .options import add_transport_arg


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "faults",
        help="run the fault matrix in lockstep and print the reliability table",
        description=plain(__doc__),
    )
    p.add_argument("--quick", action="store_true", help="one severity per fault (about half the runs)")
    p.add_argument("--scenarios", default="climb,standstill", help="climb, standstill or both (default)")
    p.add_argument("--only", help="comma-separated fault kinds to run (default: all)")
    p.add_argument("--seed", type=int, default=0, help="scenario and fault seed (default 0)")
    p.add_argument("--out", default="runs/faults", help="directory for the runs' logs (default runs/faults)")
    add_transport_arg(
        p,
        "transport of the runs: udp (default: udp_multicast on loopback, a fresh group and port "
        "per run), socketcan (vcan0) or auto (vcan0 where it is up, else udp)",
        default="udp",
    )
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list")
    from hal.drives import add_drive_args, add_imu_arg

    add_drive_args(p)
    add_imu_arg(p)
    p.set_defaults(func=_do_faults)


def format_rows(rows) -> str:
    head = (
        "fault",
        "severity",
        "scenario",
        "detected",
        "ticks",
        "final state",
        "fell",
        "T>limit",
        "bad used",
        "record",
    )
    yes_no = lambda v, yes="yes": "-" if v is None else (yes if v else "no")  # noqa: E731
    body = [
        (
            r["fault"],
            r["severity"],
            r["scenario"],
            "-" if r["detected"] is None else ("yes" if r["detected"] else "NO"),
            "-" if r["ticks_to_detect"] is None else str(r["ticks_to_detect"]),
            f"{r['final_state'] or '-'}" + (f" ({r['fault_code']})" if r["final_state"] == "FAULT" else ""),
            yes_no(r["fell"]),
            yes_no(r["torque_out_of_limits"], "YES"),
            "-" if r["bad_frames_used"] is None else str(r["bad_frames_used"]),
            r["record"],
        )
        for r in rows
    ]
    w = [max(len(str(x[i])) for x in (head, *body)) for i in range(len(head))]

    def line(x):
        return "  ".join(str(c).ljust(wi) for c, wi in zip(x, w)).rstrip()

    return "\n".join([line(head), line(["-" * wi for wi in w]), *map(line, body)])


def _do_faults(args) -> int:
    from ..busrun import BusUnavailable, resolve_bus

    scen = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    bad = [s for s in scen if s not in ONSET]
    if bad or not scen:
        raise UsageError(f"--scenarios: choose from climb, standstill; got {args.scenarios!r}")
    cases = QUICK if args.quick else MATRIX
    if args.only:
        kinds = {k.strip() for k in args.only.split(",")}
        unknown = kinds - {c.fault for c in MATRIX}
        if unknown:
            raise UsageError(f"--only: unknown fault kind(s) {', '.join(sorted(unknown))}")
        cases = tuple(c for c in cases if c.fault in kinds or c.fault == "none")
    try:
        resolve_bus(args.bus)  # a transport that is not there: one clear line before any run
    except BusUnavailable as e:
        raise UsageError(str(e)) from None
    from hal.drives import configs_from_args

    try:
        drives = configs_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    from ..progress import Progress, say

    rows = []
    t0 = time.monotonic()
    with Progress(len(scen) * len(cases), desc="faults", unit="run", quiet=args.json) as bar:
        for s in scen:
            for c in cases:
                bar.note(f"{s}: {c.fault} {c.severity}")
                rows.append(
                    run_case(c, s, seed=args.seed, out_root=args.out, bus=args.bus, drives=drives, imu=args.imu)
                )
                bar.update(1)
                if not args.json:
                    say(bar, format_rows(rows[-1:]).splitlines()[-1])
    if args.json:
        print(
            json.dumps(
                [{k: r[k] for k in KEYS} | {"spec": r["spec"], "fault_code": r["fault_code"]} for r in rows], indent=2
            )
        )
    else:
        print()
        print(format_rows(rows))
        print(f"\n{len(rows)} runs in {time.monotonic() - t0:.0f} s; logs in {args.out}/")
    failed = [r for r in rows if r["record"] != "complete"]
    for r in failed:
        print(
            f"twip faults: error: {r['fault']} {r['severity']} ({r['scenario']}): "
            f"{r.get('error') or 'record incomplete'}",
            file=sys.stderr,
        )
    ok = not failed and all(
        r["bad_frames_used"] in (0, None) and not r["torque_out_of_limits"] and (r["detected"] is not False)
        for r in rows
    )
    return 0 if ok else 1
