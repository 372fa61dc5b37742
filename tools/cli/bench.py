"""``twip bench``: performance figures of the controller, the firmware tick, the simulator and the bus runs."""

from __future__ import annotations

import json
import shlex
import sys

from ..bench.sections import SECTIONS
from ..errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="performance figures: controller step, firmware tick, allocation, plant, lockstep and real-time runs",
        description="Measure the controller step per mode, the firmware's full tick compute (bus calls excluded) "
        "against the same tick done with cantools and numpy, allocation and gc across the ticks, the "
        "plant's RK4 substeps per second, the lockstep real-time factor of ramp-climb per transport "
        "and the wall-clock loop at 500 Hz and 1 kHz over udp_multicast with a time.sleep baseline. "
        "Figures are printed, never judged. A full run takes a few minutes; --quick about a minute.",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="smaller counts (20,000 steps and ticks), the climb's first 4 s, 3 s real-time runs",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--rt-options",
        default="",
        metavar="'OPTS'",
        help='extra twip-fw options for the real-time runs, e.g. "--gc-freeze --spin-us 200": each '
        "real-time case runs without and with them (a single option: --rt-options=--gc-freeze)",
    )
    p.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        metavar="LIST",
        help=f"comma-separated subset of {','.join(SECTIONS)} (default: all)",
    )
    p.add_argument(
        "--realtime-s",
        type=float,
        metavar="S",
        help="duration of each real-time case and of the sleep baseline (default 20 s, --quick 3 s)",
    )
    p.set_defaults(func=_do_bench)


def _steps(sections, rt_options) -> int:
    """How many times tools.bench.suite.run_all reports progress (one per step) for ``sections``."""
    from ..bench.lockstep import LOCKSTEP_CASES

    n = 1 if {"step", "tick", "alloc"} & set(sections) else 0  # recording the feedback
    n += sum(1 for s in ("step", "tick", "alloc", "plant") if s in sections)
    if "lockstep" in sections:
        n += len(LOCKSTEP_CASES)
    if "realtime" in sections:
        n += 1 + 2 * (2 if rt_options else 1)  # the sleep baseline, then 500 Hz and 1 kHz (without and with)
    return max(1, n)


def _do_bench(args) -> int:
    from ..bench.report import format_report
    from ..bench.suite import run_all

    sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise UsageError(f"--sections: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(SECTIONS)}")
    try:
        opts = shlex.split(args.rt_options)
    except ValueError as e:
        raise UsageError(f"--rt-options: {e}") from None
    if args.realtime_s is not None and not (0.0 < args.realtime_s <= 3600.0):
        raise UsageError(f"--realtime-s: must be in (0, 3600] s, got {args.realtime_s:g}")

    from ..progress import Progress

    with Progress(_steps(sections, opts), desc="bench", unit="step", quiet=args.json) as bar:
        started = [False]

        def progress(msg: str) -> None:
            if started[0]:
                bar.update(1)  # the step before this one is done
            started[0] = True
            if bar.shown:
                bar.note(msg)
            else:
                print(f"twip bench: {msg} ...", file=sys.stderr, flush=True)

        res = run_all(
            quick=args.quick, rt_options=opts, sections=sections, progress=progress, realtime_s=args.realtime_s
        )
        bar.update(1)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        print(format_report(res))
    return 0
