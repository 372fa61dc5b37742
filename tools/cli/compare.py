"""``twip compare`` and ``twip demo``: the three controllers on the seed's scenarios."""

from __future__ import annotations

import json
import os
import sys
import time

from firmware_py.params import MODES
from hal.imus import DEFAULT_IMU
from sim_bus.scenarios import ALL_BUILDERS, BUILDERS, CONTACT_BUILDERS, build

from ..errors import UsageError
from ..progress import Progress, say
from ..runner import BusRunner, make_runner, runs_line
from .options import (
    WHERE_CHOICES,
    add_robot_file_arg,
    add_runs_arg,
    add_scenario_options,
    add_transport_arg,
    add_world_arg,
    check_world,
    plan_from_args,
    scenario_from_args,
)


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "compare",
        help="run the three controllers on a scenario and print the table",
        description="Run pid, ndob and ndob-pitchref on SCENARIO and print their metrics.",
    )
    p.add_argument(
        "scenario",
        choices=list(ALL_BUILDERS),
        metavar="SCENARIO",
        help="one of: " + ", ".join(BUILDERS) + "; with --world mujoco also " + ", ".join(CONTACT_BUILDERS),
    )
    add_scenario_options(p)
    add_world_arg(p)
    p.add_argument("--controllers", default=",".join(MODES), help="comma-separated subset of " + ",".join(MODES))
    p.add_argument(
        "--plan",
        metavar="FILE",
        help="drive a plan file (hal/plan.py, docs/host.md) instead of the scenario's commands (the scenario's "
        "world stays; the simulator's commander plays it)",
    )
    p.add_argument("--plot", metavar="DIR", help="write the scenario's figure (PNG) into DIR")
    add_transport_arg(
        p,
        "where each run happens: inprocess (one process, direct calls) or over a CAN bus with "
        "twip-sim + twip-fw (as twip run): udp (udp_multicast on loopback), socketcan (vcan0), "
        "auto (default: vcan0 where it is up, else udp)",
        default="auto",
        choices=WHERE_CHOICES,
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_runs_arg(p)
    p.add_argument(
        "--mcap",
        action="store_true",
        help="also write each run as MCAP for Foxglove and PlotJuggler: run.mcap in its run directory "
        "(twip export, docs/visualize.md; over a bus)",
    )
    add_robot_file_arg(
        p,
        metavar="FILE",
        action="append",
        help="robot file (docs/robot-file.md): simulate that robot with its drives and IMU, the firmware "
        "with its gains (instead of --drives/--imu). Given more than once: every file's run side by side, "
        "one row per file and controller and one figure (e.g. the two gain sets of Fig. 4: "
        "--config examples/fig4-case1-pitch.toml --config examples/fig4-case2-velocity.toml)",
    )
    t = p.add_argument_group("timing (over a bus)")
    t.add_argument(
        "--realtime",
        action="store_true",
        help="every run on the wall clock (the firmware's deadlines, the simulator's physics), as on a "
        "robot; the table is then the real-time one (docs/realtime.md). Over udp or socketcan",
    )
    t.add_argument(
        "--lockstep-jitter",
        metavar="SPEC",
        help="lockstep with real time's timing drawn, deterministic: SEED[,scale=S][,latency_us=L][,loss=P]",
    )
    t.add_argument(
        "--fixed-dt",
        action="store_true",
        help="the firmware differences the wheel angles over the nominal period (before the real-time fix)",
    )
    from hal.drives import add_drive_args, add_imu_arg

    add_drive_args(p)
    add_imu_arg(p)
    p.set_defaults(func=_do_compare)

    d = sub.add_parser(
        "demo",
        help="every scenario, three controllers: tables and figures",
        description="Run every scenario with the three controllers, print the tables, write one PNG per scenario.",
    )
    d.add_argument("--plot", metavar="DIR", default="out", help="directory for the PNGs (default: out)")
    d.add_argument("--json", metavar="FILE", help="also write all results as JSON to FILE")
    add_transport_arg(
        d,
        "inprocess (direct calls, about 30 s in all) or over a CAN bus with twip-sim + twip-fw "
        "(default auto: vcan0 where it is up, else udp_multicast; about 10 s per run)",
        default="auto",
        choices=WHERE_CHOICES,
    )
    d.add_argument("--scenarios", help="comma-separated subset of the scenarios (default: all)")
    add_runs_arg(d, "PLOT_DIR/runs")
    d.set_defaults(func=_do_demo)


def _counted(runner, bar, done: list | None = None):
    """``runner`` that names each run on the progress bar and advances it when the run is done;
    ``done`` collects each finished run's (scenario, mode, record)."""

    def run(sc, mode):
        bar.note(f"{sc.name} {mode}")
        rec = runner(sc, mode)
        bar.update(1)
        if done is not None:
            done.append((sc, mode, rec))
        return rec

    return run


def _interrupted(args, sc, done, runner, robot, n_runs: int) -> None:
    """Ctrl-C: the rows of the runs that finished, and the interrupted run's folder (marked PARTIAL)."""
    from .. import metrics as M
    from ..busrun import partial_reason
    from ..compare import format_table

    res = {
        "scenario": sc.name,
        "slope_deg": sc.slope_deg,
        "speed_mps": sc.speed_mps,
        "friction": sc.friction,
        "seed": sc.seed,
        "world": args.world,
        "interrupted": True,
    }
    if args.config:
        res["config"] = args.config[0]
    by_slope: dict = {}
    for v, mode, rec in done:
        by_slope.setdefault(v.slope_deg, {})[mode] = M.compute(rec, v, robot)
    if sc.variants:
        res["variants"] = [{"slope_deg": k, "results": r} for k, r in by_slope.items()]
    else:
        res["results"] = by_slope.get(sc.slope_deg, {})
    partial = [d for d in getattr(runner, "out_dirs", []) if partial_reason(d) is not None]
    res["partial_runs"] = partial
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        if done:
            print(format_table(res))
        print(f"interrupted: {len(done)} of {n_runs} runs finished" + (", their rows above" if done else ""))
        for d in partial:
            print(f"partial run: {d} (marked PARTIAL: twip export refuses it without --partial)")
        if isinstance(runner, BusRunner):
            print(runs_line(runner.out_dirs))
    sys.stdout.flush()


def _n_runs(sc, n_modes: int) -> int:
    """How many runs tools.compare.compare makes of ``sc`` (fig3-slopes: one set per slope)."""
    if not sc.variants:
        return n_modes
    return n_modes * (len(sc.variants) + (0 if sc.slope_deg in sc.variants else 1))


def _modes(text: str) -> tuple:
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise UsageError(f"--controllers: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(MODES)}")
    return modes


def _do_compare(args) -> int:
    from ..compare import compare, format_table

    sc = scenario_from_args(args)
    check_world(args.world, sc)
    base_sc = sc
    if args.plan:
        from hal.plan import PlanError
        from sim_bus.scenarios import with_plan

        try:
            plan = plan_from_args(args.plan, (args.config or [None])[0])
            sc = with_plan(sc, plan)
        except PlanError as e:
            raise UsageError(str(e)) from None
    runs_dir = args.runs or (os.path.join(args.plot, "runs") if args.plot else "runs")
    from hal.drives import DRIVE_DESTS, configs_from_args

    try:
        drives = configs_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    checked = None
    configs = args.config or []
    if configs:
        if any(getattr(args, k) for k in DRIVE_DESTS) or args.imu != DEFAULT_IMU:
            raise UsageError("--config gives the drives and the IMU: leave out --drives* and --imu")
        from ..robotfile import check

        sets = [check(c) for c in configs]  # a bad file: RobotFileError (a ValueError: exit 2)
        checked = sets[0]
    if args.realtime and args.lockstep_jitter:
        raise UsageError("--lockstep-jitter: lockstep only (leave out --realtime)")
    if args.lockstep_jitter:
        from hal.jitter import parse_jitter

        try:
            parse_jitter(args.lockstep_jitter)
        except ValueError as e:
            raise UsageError(str(e)) from None
    timing = {"realtime": args.realtime, "jitter": args.lockstep_jitter, "fixed_dt": args.fixed_dt}
    if args.mcap and len(configs) > 1:
        raise UsageError("--mcap: with one --config at a time")
    if len(configs) > 1:
        if args.plan:
            raise UsageError("--plan: with one --config at a time")
        return _compare_sets(args, sc, sets, runs_dir, timing)
    runner = make_runner(args.bus, runs_dir, drives, args.imu, checked, timing, args.world)
    robot = None if checked is None else checked.fw.robot
    if args.plan and isinstance(runner, BusRunner):
        runner.plan, runner.base_sc = plan, base_sc
    if args.mcap:
        if not isinstance(runner, BusRunner):
            raise UsageError("--mcap: the MCAP is written from a run's bus log: choose --bus udp or socketcan")
        runner.mcap = True
    modes = _modes(args.controllers)
    done: list = []
    try:
        with Progress(_n_runs(sc, len(modes)), desc=f"compare {sc.name}", unit="run", quiet=args.json) as bar:
            res = compare(sc, _counted(runner, bar, done), modes, plot_dir=args.plot, robot=robot)
    except KeyboardInterrupt:
        _interrupted(args, sc, done, runner, robot, _n_runs(sc, len(modes)))
        raise
    res["world"] = args.world
    if args.mcap:
        res["mcap"] = runner.mcaps
    if checked is not None:
        res["config"] = str(checked.path)
    if isinstance(runner, BusRunner):
        res["records"] = runner.records
        res["timing"] = {**timing, "statuses": runner.statuses}
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(format_table(res))
        if isinstance(runner, BusRunner):
            print(runner.summary())
            if args.realtime:
                print(runner.timing_summary())
        if args.plot:
            print(f"figures in {args.plot}/")
        if args.mcap:
            print("mcap: " + ", ".join(runner.mcaps))
        if isinstance(runner, BusRunner):
            print(runs_line(runner.out_dirs))
    return 0


def _compare_sets(args, sc, sets, runs_dir, timing) -> int:
    """Several robot files on one scenario: a row per (file, controller), one overlaid figure."""
    from pathlib import Path

    from ..compare import format_table, run_modes

    labels = [Path(c.path).stem for c in sets]
    if len(set(labels)) != len(labels):
        raise UsageError("--config: two files with the same name; give each set its own file name")
    res = {
        "scenario": sc.name,
        "slope_deg": sc.slope_deg,
        "speed_mps": sc.speed_mps,
        "friction": sc.friction,
        "seed": sc.seed,
        "sets": [],
    }
    all_records = {}
    summaries = []
    out_dirs: list[str] = []
    for label, checked in zip(labels, sets):
        runner = make_runner(args.bus, os.path.join(runs_dir, label), None, DEFAULT_IMU, checked, timing, args.world)
        results, records = run_modes(sc, runner, _modes(args.controllers), robot=checked.fw.robot)
        entry = {"label": label, "config": str(checked.path), "results": results}
        if isinstance(runner, BusRunner):
            entry["records"] = runner.records
            summaries.append(f"[{label}] {runner.summary()}")
            out_dirs += runner.out_dirs
        res["sets"].append(entry)
        for mode, rec in records.items():
            all_records[f"{label}: {mode}"] = rec
    if args.plot:
        from .. import plots

        res["plot"] = str(plots.scenario_figure(sc, all_records, args.plot, suffix="-sets"))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(format_table(res))
        for line in summaries:
            print(line)
        if args.plot:
            print(f"figures in {args.plot}/")
        if out_dirs:
            print(runs_line(out_dirs))
    return 0


def _do_demo(args) -> int:
    from ..compare import compare, format_table

    results = []
    runner = make_runner(args.bus, args.runs or os.path.join(args.plot, "runs"))
    names = list(BUILDERS)
    if args.scenarios:
        names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
        bad = [n for n in names if n not in BUILDERS]
        if bad:
            raise UsageError(f"--scenarios: unknown {', '.join(bad)}; known: {', '.join(BUILDERS)}")
    where = "in one process" if args.bus == "inprocess" else "over the bus (twip-sim + twip-fw, lockstep)"
    print(f"twip demo: {len(names)} scenarios x {len(MODES)} controllers, {where}\n", flush=True)
    scenarios = [build(n) for n in names]
    with Progress(sum(_n_runs(sc, len(MODES)) for sc in scenarios), desc="demo", unit="run") as bar:
        for sc in scenarios:
            t0 = time.perf_counter()
            n0 = len(getattr(runner, "records", ()))
            res = compare(sc, _counted(runner, bar), MODES, plot_dir=args.plot)
            results.append(res)
            lines = [format_table(res, legend=False)]
            if isinstance(runner, BusRunner):
                res["records"] = runner.records[n0:]
                lines.append(runner.summary(n0))
            lines.append(f"({time.perf_counter() - t0:.1f} s)\n")
            say(bar, "\n".join(lines))
    from ..compare import shown_headers
    from ..legend import legend

    headers = list(dict.fromkeys(h for r in results for h in shown_headers(r)))
    print(legend(headers))
    print(f"figures in {args.plot}/")
    if isinstance(runner, BusRunner):
        print(runs_line(runner.out_dirs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0
