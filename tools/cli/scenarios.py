"""``twip scenarios``: list the seed's scenarios and the contact scenarios, with the worlds each runs in."""

from __future__ import annotations

import json

from sim_bus.scenarios import BUILDERS, CONTACT_BUILDERS, worlds_of


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the scenarios and the worlds each runs in",
        description="List the scenarios with the worlds each runs in: the paper's, which run on either world, "
        "then the contact scenarios (ice, split friction, kerbs, rough ground), which need --world mujoco "
        "(docs/worlds.md). Every one is also a campaign scenario ([campaign] scenario, docs/campaign.md).",
    )
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.set_defaults(func=_do_scenarios)


def _row(name, build) -> dict:
    sc = build()
    return {
        "name": name,
        "figure": sc.figure,
        "description": sc.description,
        "duration_s": sc.duration_s,
        "slope_deg": sc.slope_deg,
        "speed_mps": sc.speed_mps,
        "world": "mujoco" if worlds_of(name) == ("mujoco",) else "any",  # as before: any or mujoco
        "worlds": list(worlds_of(name)),
        "campaign": True,
    }


def _do_scenarios(args) -> int:
    rows = [_row(n, b) for n, b in BUILDERS.items()]
    contact = [_row(n, b) for n, b in CONTACT_BUILDERS.items()]
    if args.json:
        print(json.dumps(rows + contact, indent=2))
        return 0
    w = max(len(r["name"]) for r in rows + contact)
    fw = max(len(r["figure"]) for r in rows + contact)
    ww = max(len(", ".join(r["worlds"])) for r in rows + contact)

    def line(r):
        worlds = ", ".join(r["worlds"])
        return f"  {r['name']:<{w}}  {worlds:<{ww}}  {r['figure']:<{fw}}  {r['duration_s']:>5.1f} s  {r['description']}"

    print(f"  {'scenario':<{w}}  {'worlds':<{ww}}  {'figure':<{fw}}  {'time':>7}  what")
    print("the paper's scenarios (either world: --world analytic, the default, or mujoco):")
    for r in rows:
        print(line(r))
    print("contact scenarios (--world mujoco only, docs/worlds.md):")
    for r in contact:
        print(line(r))
    print("(each is also a campaign scenario: [campaign] scenario = NAME; a contact one runs in the mujoco world)")
    return 0
