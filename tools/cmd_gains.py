"""``twip gains``: design the nominal PID gains by LQR on the flat-ground linearisation."""

from __future__ import annotations

import json

from .errors import UsageError
from .gains import lqr, pid_gains


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "gains",
        help="LQR design of the nominal PID gains (offline)",
        description="LQR on [x, x', theta, theta'] of the upright flat-ground model; prints K, "
        "the closed-loop poles and the ControllerParams gains it maps to.",
    )
    p.add_argument("--q", default="3,30,300,1", help="diagonal of Q for x, x', theta, theta' (default 3,30,300,1)")
    p.add_argument("--r", type=float, default=1.0, help="R weight on the torque sum (default 1)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_do_gains)


def _do_gains(args) -> int:
    try:
        q = tuple(float(x) for x in args.q.split(","))
    except ValueError:
        raise UsageError(f"--q: four comma-separated numbers, got {args.q!r}") from None
    if len(q) != 4 or min(q) < 0 or args.r <= 0:
        raise UsageError("--q: four non-negative weights; --r: positive")
    K, poles = lqr(q, args.r)
    gains = {k: round(float(v), 4) for k, v in pid_gains(K).items()}
    if args.json:
        print(
            json.dumps(
                {"K": [float(k) for k in K], "poles": [[p.real, p.imag] for p in poles], "gains": gains}, indent=2
            )
        )
        return 0
    print("K (u = -K [x, x', theta, theta']):", " ".join(f"{k:.4f}" for k in K))
    print(
        "closed-loop poles (rad/s):",
        ", ".join(f"{p.real:.3f}{p.imag:+.3f}j" for p in sorted(poles, key=lambda z: z.real)),
    )
    for k, v in gains.items():
        print(f"  {k} = {v}")
    return 0
