"""The frontier again (docs/identify.md): a campaign's rows with the nominal model against the same
spec's with ``[campaign] model = "identified"``, side by side::

    python -m tools.identify_frontier OUT/nominal OUT/identified [--spec campaigns/frontier.toml]
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["frontier_lines"]


def frontier_lines(nominal_dir, identified_dir, spec_path="campaigns/frontier.toml") -> list[str]:
    """The frontier side by side: a campaign's rows with the nominal model against the same spec's with
    ``model = "identified"``, on the cases both finished with every controller."""
    from dataclasses import replace

    from . import campaign as C

    def complete(rows):
        by: dict = {}
        for r in rows:
            by.setdefault(r["index"], set()).add(r["controller"])
        return {i for i, got in by.items() if len(got) == len(C.MODES)}

    nom = C.read_rows(Path(nominal_dir) / "runs.jsonl")
    idf = C.read_rows(Path(identified_dir) / "runs.jsonl")
    both = complete(nom) & complete(idf)
    if not both:
        return ["no case finished in both"]
    nom = [r for r in nom if r["index"] in both]
    idf = [r for r in idf if r["index"] in both]
    spec = C.load_spec(spec_path)
    out = [f"{len(both)} cases (indices {min(both)}..{max(both)}), seed {spec.seed}, each with {', '.join(C.MODES)}"]
    ta, tb = C.controller_table(nom, C.MODES), C.controller_table(idf, C.MODES)
    fa, fb = C.frontier(nom, C.MODES, spec.frontier), C.frontier(idf, C.MODES, spec.frontier)
    out.append(
        f"{'controller':30} {'falls nominal':>14} {'falls identified':>17} {'success nominal':>16} "
        f"{'success identified':>19} {'frontier nominal':>17} {'frontier identified':>20}"
    )
    for a, b, x, y in zip(ta, tb, fa, fb):
        out.append(
            f"{C.CONTROLLER_NAMES[a['controller']]:30} {a['fell']:>8}/{a['runs']:<5} {b['fell']:>11}/{b['runs']:<5} "
            f"{a['success']:>10}/{a['runs']:<5} {b['success']:>13}/{b['runs']:<5} {str(x['frontier_slope_deg']):>17} "
            f"{str(y['frontier_slope_deg']):>20}"
        )
    coarse = replace(spec.frontier, bin_deg=5.0)
    out += ["", f"the same rows, 5 deg bins (>= {coarse.success_pct} % success, >= {coarse.min_runs} runs):"]
    for x, y in zip(C.frontier(nom, C.MODES, coarse), C.frontier(idf, C.MODES, coarse)):
        out.append(
            f"{C.CONTROLLER_NAMES[x['controller']]:30} frontier nominal {x['frontier_slope_deg']}  "
            f"identified {y['frontier_slope_deg']}"
        )
        for lab, f in (("nominal   ", x), ("identified", y)):
            bins = " ".join(
                f"{b['slope_deg'][0]:g}-{b['slope_deg'][1]:g}:{b['success']}/{b['runs']}" for b in f["bins"]
            )
            out.append(f"   {lab} bins (success/runs): {bins}")
    return out


def _main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m tools.identify_frontier", description=__doc__.split("\n\n")[0])
    p.add_argument("nominal", help="the nominal campaign's --out directory")
    p.add_argument("identified", help="the identified campaign's --out directory")
    p.add_argument("--spec", default="campaigns/frontier.toml", help="the spec (its frontier rule)")
    a = p.parse_args(argv)
    print("\n".join(frontier_lines(a.nominal, a.identified, a.spec)))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
