"""``twip campaign``: a robustness campaign (tools/campaign.py, docs/campaign.md)."""

from __future__ import annotations

import json
import os
import sys
import time

from firmware_py.params import MODES

from ..errors import UsageError
from ..progress import Progress


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="a robustness campaign: many seeded runs over terrain, payload and model error",
        description="Run the campaign of SPEC (TOML, docs/campaign.md): runs cases drawn from its distributions, "
        "each with every controller; writes a row per run as it finishes (runs.jsonl, runs.csv), then the "
        "tables, the ten worst runs, the frontier and the figures into --out. A run that raises is an error "
        "row (its traceback's last line and its re-run command), counted in the report; the campaign goes on "
        "and exits 1 at the end if any row is an error.",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the campaign spec, e.g. campaigns/frontier.toml")
    p.add_argument("--runs", type=int, metavar="N", help="number of cases (default: the spec's runs)")
    p.add_argument("--controllers", help="comma-separated subset of " + ",".join(MODES) + " (default: the spec's)")
    p.add_argument(
        "--world",
        choices=("analytic", "mujoco"),
        help="the plant: analytic (sim_bus.plant) or mujoco (where this build has it; default: the spec's)",
    )
    p.add_argument("--seed", type=int, metavar="S", help="campaign seed (default: the spec's); case i: [S, i]")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local process pool (default) or Ray")
    p.add_argument("--address", metavar="ADDR", help="Ray: an existing cluster's address (default: a local one)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="K", help="processes (Ray: CPUs)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: campaign-out/SPEC_NAME)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the campaign in --out: only the runs not done (an error row counts as done)",
    )
    p.add_argument(
        "--retry-errors",
        action="store_true",
        help="with --resume: run the error rows' tasks again (their rows replaced)",
    )
    p.add_argument("--only", type=int, metavar="INDEX", help="run case INDEX alone and print its rows (no --out)")
    p.add_argument("--report", action="store_true", help="no runs: the report (tables, frontier, PNGs) of --out")
    p.add_argument(
        "--bench",
        action="store_true",
        help="measure: runs/s with 1 and 2 workers over the first --runs cases, and the per-run overhead "
        "against tools.inprocess.run (what twip compare --bus inprocess runs) of case 0",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON (no progress bar)")
    p.set_defaults(func=_do_campaign)


def _spec(args):
    from .. import campaign as C

    controllers = None
    if args.controllers:
        controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
        bad = [c for c in controllers if c not in MODES]
        if bad or not controllers:
            raise UsageError(f"--controllers: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(MODES)}")
    try:
        spec = C.with_overrides(C.load_spec(args.spec), args.runs, args.seed, controllers, args.world)
    except C.SpecError as e:
        raise UsageError(str(e)) from None
    if spec.world == "mujoco" and not C.mujoco_available():
        raise UsageError("--world mujoco: the mujoco package does not import (pip install 'twip[sim]'); use analytic")
    if args.address and args.backend != "ray":
        raise UsageError("--address: the address of a Ray cluster; it needs --backend ray")
    if args.workers < 1:
        raise UsageError(f"--workers: at least 1, got {args.workers}")
    if args.retry_errors and not args.resume:
        raise UsageError("--retry-errors: runs a campaign's error rows again; it needs --resume (and --out)")
    return spec


def _out_dir(args, spec) -> str:
    from pathlib import Path

    return args.out or os.path.join("campaign-out", Path(spec.path).stem)


def _do_campaign(args) -> int:
    from .. import campaign as C

    spec = _spec(args)
    if args.only is not None:
        return _only(args, spec)
    if args.bench:
        return _bench(args, spec)
    out = _out_dir(args, spec)
    if args.report:
        path = os.path.join(out, "runs.jsonl")
        if not os.path.exists(path):
            raise UsageError(f"--report: no campaign in {out} (runs.jsonl)")
        want = {(i, c) for i in range(spec.runs) for c in spec.controllers}
        rows = [r for r in C.read_rows(path) if (r["index"], r["controller"]) in want]
        return _print_report(args, spec, rows, out, None)
    try:
        total = spec.runs * len(spec.controllers)
        jsonl = os.path.join(out, "runs.jsonl")
        if args.resume and os.path.exists(jsonl):  # the bar counts the runs still to do
            want = {(i, c) for i in range(spec.runs) for c in spec.controllers}
            old = C.read_rows(jsonl)
            if args.retry_errors:
                old = [r for r in old if not C.is_error(r)]
            total -= len({(r["index"], r["controller"]) for r in old} & want)
        bar = Progress(total, desc=f"campaign {os.path.basename(spec.path)}", unit="run", quiet=args.json)
        fell = [0]
        errors = [0]

        def progress(row):
            fell[0] += bool(row["fell"])
            errors[0] += C.is_error(row)
            bar.update(1)
            bar.note(f"fell {fell[0]}" + (f", errors {errors[0]}" if errors[0] else ""))

        with bar:
            res = C.run_campaign(
                spec,
                out,
                args.backend,
                args.workers,
                args.address,
                args.resume,
                progress,
                retry_errors=args.retry_errors,
            )
    except C.SpecError as e:
        raise UsageError(str(e)) from None
    except KeyboardInterrupt:
        again = f"twip campaign {spec.path} --out {out} --resume"
        print(
            f"twip campaign: interrupted; the finished runs are in {out}/runs.jsonl; continue with: {again}",
            file=sys.stderr,
        )
        return 130
    timing = {
        "backend": args.backend,
        "workers": args.workers,
        "runs_this_call": res["ran"],
        "wall_s": round(res["wall_s"], 3),
        "runs_per_s": round(res["ran"] / res["wall_s"], 3) if res["wall_s"] > 0 else None,
    }
    return _print_report(args, spec, res["rows"], out, timing)


def _print_report(args, spec, rows, out, timing) -> int:
    from .. import campaign as C

    rep = C.report(rows, spec, out)
    if timing:
        rep["timing"] = timing
    rep["out"] = out
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(C.format_report(rep))
        if timing:
            print(
                f"\n{timing['runs_this_call']} runs in {timing['wall_s']:.1f} s ({timing['runs_per_s']} runs/s, "
                f"{timing['backend']}, {timing['workers']} workers); rows in {out}/runs.csv, runs.json; "
                f"figures: {', '.join(os.path.basename(p) for p in rep.get('plots', []))}"
            )
    if rep["errors"]:
        print(
            f"twip campaign: {rep['errors']} of {rep['rows']} runs raised (error rows in {out}/runs.jsonl; "
            f"again: twip campaign {spec.path} --out {out} --resume --retry-errors)",
            file=sys.stderr,
        )
        return 1
    return 0


def _only(args, spec) -> int:
    from .. import campaign as C

    if not 0 <= args.only:
        raise UsageError(f"--only: an index >= 0, got {args.only}")
    rows = [C.run_task(spec, args.only, c) for c in spec.controllers]
    if args.json:
        print(json.dumps({"case": C.draw_case(spec, args.only), "rows": rows}, indent=2))
        return 0
    case = C.draw_case(spec, args.only)
    varied = ", ".join(f"{k}={case[k]:.4g}" for k, _ in spec.vary)
    print(f"== case {args.only} of {spec.path} (seed {spec.seed}): {varied or 'no variation'}")
    keys = ("fell", "recovered", "velocity_rmse_mps", "max_velocity_drop_mps", "recovery_time_s", "standstill_drift_m")
    body = [[r["controller"]] + ["-" if r[k] is None else str(r[k]) for k in keys] for r in rows]
    print(C._table(["controller", *keys], body))
    return 0


def _bench(args, spec) -> int:
    """Throughput with 1 and 2 workers over the first --runs cases (into a scratch directory), and
    the per-run cost of the campaign's task against inprocess.run + metrics of case 0."""
    import tempfile

    from .. import campaign as C
    from .. import inprocess
    from .. import metrics as M

    out = {}
    tasks = C.tasks_of(spec)
    n_tasks = len(tasks)
    # what twip compare --bus inprocess runs per controller (inprocess.run, metrics.compute), for
    # the same cases (the campaign's true robot and sensors; no control delay)
    t0 = time.perf_counter()
    for i, c in tasks:
        case = C.draw_case(spec, i)
        sc = C.case_scenario(spec, case)
        rec = inprocess.run(
            sc, c, plant_params=C.case_plant(case), sensor_params=C.case_sensors(case), world=spec.world
        )
        M.compute(rec, sc)
    t_inproc = time.perf_counter() - t0
    out["tasks"] = n_tasks
    out["inprocess_wall_s"] = round(t_inproc, 3)
    with tempfile.TemporaryDirectory(prefix="twip-campaign-bench-") as tmp:
        for k in (1, 2):
            res = C.run_campaign(spec, os.path.join(tmp, f"w{k}"), args.backend, k, args.address, pool=True)
            out[f"wall_s_{k}_workers"] = round(res["wall_s"], 3)
            out[f"runs_per_s_{k}_workers"] = round(n_tasks / res["wall_s"], 3)
    out["ratio_2_to_1"] = round(out["runs_per_s_2_workers"] / out["runs_per_s_1_workers"], 3)
    out["inprocess_per_run_s"] = round(t_inproc / n_tasks, 4)
    out["campaign_per_run_s_1_worker"] = round(out["wall_s_1_workers"] / n_tasks, 4)
    out["overhead_per_run_s"] = round((out["wall_s_1_workers"] - t_inproc) / n_tasks, 4)
    # the pool's start (processes, imports, the compiled kernel loaded) is in that: fixed, not per run;
    # two --bench runs of different --runs separate the two
    out["cpus"] = os.cpu_count()
    out["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0
