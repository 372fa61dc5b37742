"""``twip worlds``: the analytic plant against the MuJoCo world (docs/worlds.md).

Prints, from runs made there and then (in one process, ``tools.inprocess``):

- the cross-check on high-friction ground (``--crosscheck``): open loop, one torque sequence replayed for
  1 s from the same state in both worlds (flat, 10 deg, across the 10 deg slope), the largest state
  differences against the tolerances of ``OPEN_LOOP_TOL``; closed loop, ramp-climb and ramp-standstill
  metrics of the three controllers in both worlds against ``CLOSED_LOOP_REL_TOL``; MuJoCo's static pitch
  on 10 deg against Eq. 3;
- the contact scenarios (``--scenarios``): the three controllers on each of
  ``sim_bus.scenarios.CONTACT_SCENARIOS`` in the MuJoCo world, with wheel slip; ``--plot DIR`` writes one
  figure per scenario (velocity, pitch and theta_ref, the observer's estimates, wheel slip);
- the real-time factor (``--rtf``): ramp-climb in one process in each world, one after the other;
- determinism (``--determinism``): one seed twice in the MuJoCo world, identical metrics;
- the slip hold (``--slip-hold``, ``firmware_py/slip.py``): the sweep's cases, rough ground
  and ramp-climb / ramp-standstill, each controller with the hold off and on (``SLIP_HOLD_THRESHOLD_MPS``).

Needs the ``mujoco`` package (the sim extra). ``tests/test_mujoco_world.py`` runs the same functions.
"""

from __future__ import annotations

import json
import os
import time

from ..errors import UsageError, plain
from ..worlds import (  # the library of this command
    closed_loop_crosscheck,
    determinism,
    format_closed_loop,
    format_open_loop,
    format_scenarios,
    format_slip_hold,
    format_static,
    format_sweep,
    open_loop_crosscheck,
    rtf,
    scenario_table,
    slip_hold,
    static_pitch_deg,
    sweep,
)


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "worlds",
        help="the analytic plant against the MuJoCo world: cross-check, contact scenarios, speed",
        description=plain(__doc__) + " With no part named, all of them.",
    )
    p.add_argument("--crosscheck", action="store_true", help="open- and closed-loop cross-check, static pitch")
    p.add_argument("--scenarios", action="store_true", help="the contact scenarios, three controllers")
    p.add_argument("--rtf", action="store_true", help="real-time factor of ramp-climb in each world")
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        metavar="N",
        help="--rtf: the two runs N times, alternating; the best of each world (default 1)",
    )
    p.add_argument("--determinism", action="store_true", help="one seed twice in the MuJoCo world")
    p.add_argument(
        "--sweep", action="store_true", help="the contact scenarios' friction and kerb height stepped: where each falls"
    )
    p.add_argument(
        "--slip-hold",
        action="store_true",
        help="the slip hold (firmware_py/slip.py) off and on, on the sweep's cases and rough ground: what it saves",
    )
    p.add_argument("--only", metavar="NAMES", help="--scenarios: comma-separated subset")
    p.add_argument("--seed", type=int, metavar="N", help="--scenarios: seed (sensor noise, rough ground)")
    p.add_argument("--plot", metavar="DIR", help="--scenarios: one PNG per scenario into DIR (e.g. docs/img)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_do_worlds)


def _do_worlds(args) -> int:
    from sim_bus.mujoco_world import mujoco_available
    from sim_bus.scenarios import CONTACT_SCENARIOS

    ok, why = mujoco_available()
    if not ok:
        raise UsageError(f"the MuJoCo world: {why}")
    parts = [k for k in ("crosscheck", "scenarios", "rtf", "determinism", "sweep", "slip_hold") if getattr(args, k)]
    parts = parts or ["crosscheck", "scenarios", "rtf", "determinism"]
    names = None
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        bad = [n for n in names if n not in CONTACT_SCENARIOS]
        if bad:
            raise UsageError(f"--only: unknown {', '.join(bad)}; known: {', '.join(CONTACT_SCENARIOS)}")
    res: dict = {}
    all_ok = True
    for part in parts:
        t0 = time.perf_counter()
        if part == "crosscheck":
            res["open_loop"] = ol = open_loop_crosscheck()
            res["closed_loop"] = cl = closed_loop_crosscheck()
            res["static_pitch"] = st = static_pitch_deg()
            all_ok &= all(r["ok"] for r in ol) and all(r["ok"] for r in cl) and st["ok"]
            text = "\n\n".join((format_open_loop(ol), format_closed_loop(cl), format_static(st)))
        elif part == "scenarios":
            res["scenarios"] = rows = scenario_table(names, seed=args.seed, plot_dir=args.plot)
            text = format_scenarios(rows) + (f"\nfigures in {args.plot}/" if args.plot else "")
        elif part == "rtf":
            if args.repeat < 1:
                raise UsageError(f"--repeat: at least 1, got {args.repeat}")
            res["rtf"] = r = rtf(repeat=args.repeat)
            best = f"best of {args.repeat}, " if args.repeat > 1 else ""
            text = (
                f"real-time factor, {r['scenario']} {r['controller']} in one process (controller included): "
                f"analytic {r['analytic']['rtf']:.1f}x ({r['analytic']['wall_s']:.2f} s), "
                f"mujoco {r['mujoco']['rtf']:.1f}x ({r['mujoco']['wall_s']:.2f} s); mujoco / analytic "
                f"{r['ratio']:.2f} ({best}wall time; CPU time: analytic {r['analytic']['rtf_cpu']:.1f}x, "
                f"mujoco {r['mujoco']['rtf_cpu']:.1f}x, {r['ratio_cpu']:.2f}; load average "
                f"{os.getloadavg()[0]:.2f})"
            )
        elif part == "sweep":
            res["sweep"] = sw = sweep()
            text = format_sweep(sw)
        elif part == "slip_hold":
            res["slip_hold"] = sh = slip_hold()
            text = format_slip_hold(sh)
        else:
            res["determinism"] = d = determinism()
            all_ok &= d["identical"]
            text = (
                f"determinism: {d['scenario']} {d['controller']} seed {d['seed']} twice in the mujoco world: "
                f"metrics identical {d['identical']} (v RMSE {d['first']['velocity_rmse_mps']}, "
                f"slip peak {d['first']['peak_slip_mps']})"
            )
        if not args.json:
            print(text + f"\n({time.perf_counter() - t0:.1f} s)\n", flush=True)
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    return 0 if all_ok else 1
