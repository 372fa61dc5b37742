"""``twip scenarios``: list the seed's scenarios and the contact scenarios."""

from __future__ import annotations

import json

from sim_bus.scenarios import BUILDERS, CONTACT_BUILDERS


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the scenarios",
        description="List the scenarios: the paper's, which run on either world, then the contact "
        "scenarios (ice, split friction, kerbs, rough ground), which need --world mujoco (docs/worlds.md).",
    )
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.set_defaults(func=_do_scenarios)


def _row(name, build, world) -> dict:
    sc = build()
    return {
        "name": name,
        "figure": sc.figure,
        "description": sc.description,
        "duration_s": sc.duration_s,
        "slope_deg": sc.slope_deg,
        "speed_mps": sc.speed_mps,
        "world": world,
    }


def _do_scenarios(args) -> int:
    rows = [_row(n, b, "any") for n, b in BUILDERS.items()]
    contact = [_row(n, b, "mujoco") for n, b in CONTACT_BUILDERS.items()]
    if args.json:
        print(json.dumps(rows + contact, indent=2))
        return 0
    w = max(len(r["name"]) for r in rows + contact)
    fw = max(len(r["figure"]) for r in rows + contact)
    print("the paper's scenarios (either world: --world analytic, the default, or mujoco):")
    for r in rows:
        print(f"  {r['name']:<{w}}  {r['figure']:<{fw}}  {r['duration_s']:>5.1f} s  {r['description']}")
    print("contact scenarios (--world mujoco only, docs/worlds.md):")
    for r in contact:
        print(f"  {r['name']:<{w}}  {r['figure']:<{fw}}  {r['duration_s']:>5.1f} s  {r['description']}")
    return 0
