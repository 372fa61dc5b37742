"""``twip scenarios``: list the seed's scenarios."""

from __future__ import annotations

import json

from sim_bus.scenarios import BUILDERS


def add_subparser(sub) -> None:
    p = sub.add_parser("scenarios", help="list the scenarios", description=__doc__)
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.set_defaults(func=_do_scenarios)


def _do_scenarios(args) -> int:
    rows = []
    for name, build in BUILDERS.items():
        sc = build()
        rows.append(
            {
                "name": name,
                "figure": sc.figure,
                "description": sc.description,
                "duration_s": sc.duration_s,
                "slope_deg": sc.slope_deg,
                "speed_mps": sc.speed_mps,
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    w = max(len(r["name"]) for r in rows)
    for r in rows:
        print(f"{r['name']:<{w}}  {r['figure']:<10}  {r['duration_s']:>5.1f} s  {r['description']}")
    return 0
