"""``twip compare`` and ``twip demo``: the three controllers on the seed's scenarios."""

from __future__ import annotations

import json
import os
import sys
import time

from firmware_py.params import MODES
from hal.imus import DEFAULT_IMU
from sim_bus.scenarios import ALL_BUILDERS, BUILDERS, CONTACT_BUILDERS, build

from .busopts import RT_MAX_MISSED
from .errors import UsageError
from .progress import Progress

#: sim_bus.world.WORLDS (tests/test_cli_plain.py holds them equal), not imported here: sim_bus.world
#: loads the plant and its numba kernel, and building twip's parser imports no optional library.
#: The runs (tools.inprocess, tools.compare, tools.busrun) are imported by the commands that run them.
WORLDS = ("analytic", "mujoco")


def _scenario_options(p) -> None:
    p.add_argument("--slope", type=float, metavar="DEG", help="override the ramp's slope (negative: downhill)")
    p.add_argument("--speed", type=float, metavar="MPS", help="override the driving speed, in m/s")
    p.add_argument("--payload", type=float, metavar="KG", help="override the payload mass, in kg")
    p.add_argument(
        "--no-friction",
        action="store_true",
        help="switch the plant's axle friction and rolling resistance off (point contact)",
    )
    p.add_argument("--seed", type=int, metavar="N", help="seed of the sensor noise (default: 0)")


def add_world_arg(p) -> None:
    p.add_argument(
        "--world",
        choices=WORLDS,
        default="analytic",
        help="the simulator's physics: analytic (the plant of docs/model.md, default) or mujoco (MuJoCo with "
        "wheel contact, slip, friction patches, kerbs, rough ground: docs/worlds.md; the sim extra)",
    )


def check_world(world: str, sc) -> None:
    """UsageError where ``world`` cannot run ``sc``: mujoco not importable, contact ground on the plant."""
    if world == "mujoco":
        from sim_bus.mujoco_world import mujoco_available

        ok, why = mujoco_available()
        if not ok:
            raise UsageError(f"--world mujoco: {why}")
    elif sc.needs_contact:
        raise UsageError(f"scenario {sc.name!r} has contact ground (ice, kerbs, rough): give --world mujoco")


def add_runs_arg(p, default: str = "runs, or PLOT_DIR/runs with --plot") -> None:
    p.add_argument(
        "--runs",
        metavar="DIR",
        help=f"where each bus run's folder goes (its bus log, info.json, the programs' output; about 60 MB "
        f"a run; default {default}); the folders are listed at the end",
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
    _scenario_options(p)
    add_world_arg(p)
    p.add_argument("--controllers", default=",".join(MODES), help="comma-separated subset of " + ",".join(MODES))
    p.add_argument("--plot", metavar="DIR", help="write the scenario's figure (PNG) into DIR")
    p.add_argument(
        "--bus",
        choices=("inprocess", "udp", "socketcan", "auto"),
        default="auto",
        help="where each run happens: inprocess (one process, direct calls) or over a CAN bus with "
        "twip-sim + twip-fw (as twip run): udp (udp_multicast on loopback), socketcan (vcan0), "
        "auto (default: vcan0 where it is up, else udp)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_runs_arg(p)
    p.add_argument(
        "--mcap",
        action="store_true",
        help="also write each run as MCAP for Foxglove and PlotJuggler: run.mcap in its run directory "
        "(twip export, docs/visualize.md; over a bus)",
    )
    p.add_argument(
        "--config",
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
    d.add_argument(
        "--bus",
        choices=("inprocess", "udp", "socketcan", "auto"),
        default="auto",
        help="inprocess (direct calls, about 30 s in all) or over a CAN bus with twip-sim + twip-fw "
        "(default auto: vcan0 where it is up, else udp_multicast; about 10 s per run)",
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
    from . import metrics as M
    from .busrun import partial_reason
    from .compare import format_table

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


def _say(bar, text: str) -> None:
    """Print ``text`` on stdout, above the progress bar when one is drawn (tools/progress.py)."""
    if bar.shown:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stdout)
        sys.stdout.flush()
    else:
        print(text, flush=True)


def _modes(text: str) -> tuple:
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise UsageError(f"--controllers: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(MODES)}")
    return modes


class BusRunner:
    """A bus run per controller (fresh udp channel each) via busrun.run_over_bus, each run's logs
    in its own directory under ``runs_dir``; ``records`` keeps each run's record verdict (a run
    whose record is incomplete raises RunError: no figures from it, docs/record.md)."""

    def __init__(
        self,
        bus: str,
        runs_dir="runs",
        drives=None,
        imu: str = DEFAULT_IMU,
        config=None,
        realtime: bool = False,
        jitter: str | None = None,
        fixed_dt: bool = False,
        world: str = "analytic",
    ) -> None:
        from .busrun import BusUnavailable, resolve_bus

        try:
            resolve_bus(bus)  # an unavailable transport is bad input (exit 2) before any run
        except BusUnavailable as e:
            raise UsageError(str(e)) from None
        self.bus = bus
        self.runs_dir = runs_dir
        self.drives = drives
        self.imu = imu
        self.config = config
        self.realtime = realtime
        self.jitter = jitter
        self.fixed_dt = fixed_dt
        self.world = world
        self.records: list[dict] = []
        self.statuses: list[dict] = []
        self.out_dirs: list[str] = []  # every run's folder, in order (listed at the end)
        self.mcap = False  # also write each run's MCAP (twip export) into its run directory
        self.mcaps: list[str] = []

    def __call__(self, sc, mode):
        from .busrun import default_out_dir, run_over_bus

        out_dir = default_out_dir(sc.name, mode, self.runs_dir)
        self.out_dirs.append(str(out_dir))
        rec, info = run_over_bus(
            sc,
            mode,
            bus=self.bus,
            out_dir=out_dir,
            drives=self.drives,
            imu=self.imu,
            config=self.config,
            realtime=self.realtime,
            jitter=self.jitter,
            fixed_dt=self.fixed_dt,
            sim_args=("--world", self.world) if self.world != "analytic" else (),
            # real time: the firmware holds through a VM stall of up to 50 ms (as twip run --realtime)
            fw_args=("--max-missed", str(RT_MAX_MISSED)) if self.realtime else (),
        )
        self.records.append(info["record"])
        self.statuses.append(info.get("status") or {})
        if self.mcap:
            from .export import export_mcap

            self.mcaps.append(export_mcap(info["out_dir"]).path)
        return rec

    def timing_summary(self) -> str:
        """Real time: each run's loop figures, a line each, and what they mean (docs/realtime.md)."""
        from .legend import controller_name

        lines = ["real time, per run:"]
        for st in self.statuses:
            lat = st.get("lateness_us") or {}
            lines.append(
                f"  {controller_name(st.get('mode', '?'))}: ended in {st.get('state', '?')}, lateness p99/max "
                f"{lat.get('p99')}/{lat.get('max')} us, overruns {pct_of_ticks(st.get('overruns'), st.get('ticks'))}, "
                f"missed feedback {pct_of_ticks(st.get('missed_feedback'), st.get('ticks'))}, skipped ticks "
                f"{st.get('skipped_ticks')}"
            )
        lines.append(timing_hint())
        return "\n".join(lines)

    def summary(self, since: int = 0) -> str:
        """One line on the records of the runs since run ``since``."""
        rs = self.records[since:]
        logged = sum(r["logged"] for r in rs)
        drops = sum(r.get("kernel_drops") or 0 for r in rs)
        ok = sum(1 for r in rs if r["complete"])
        return (
            f"records: {ok} of {len(rs)} runs complete, {logged:,} frames logged = frames sent "
            f"(per message, against the nodes' counters), kernel drops {drops}"
        )


def timing_hint(max_missed: int = RT_MAX_MISSED) -> str:
    """What overruns, missed feedback and skipped ticks of a real-time run mean, and when they matter."""
    return (
        "  overruns: ticks whose work ran past the 2 ms period; missed feedback: ticks without a device's\n"
        "  answer in time (the last torques held); skipped: ticks let go to catch up. An idle machine with\n"
        "  real-time priority gives about 0; a busy or shared one tens to thousands, and the result drifts\n"
        "  from lockstep's (the same command without --realtime). The firmware faults after\n"
        f"  {max_missed} missed in a row here (5 on a robot: --max-missed); docs/realtime.md"
    )


def pct_of_ticks(n, ticks) -> str:
    """``n`` and its share of ``ticks`` (" (1.2 % of ticks)"), for the real-time counters."""
    if not n or not ticks:
        return f"{n}"
    return f"{n} ({100.0 * n / ticks:.1f} % of ticks)"


def _size_mb(d: str) -> float:
    total = 0
    for root, _, files in os.walk(d):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total / 1e6


def runs_line(out_dirs) -> str:
    """Where a command's run folders went, and the disk they take."""
    if not out_dirs:
        return ""
    parents = sorted({os.path.dirname(d) or "." for d in out_dirs})
    names = [os.path.basename(d) for d in out_dirs]
    listed = ", ".join(names) if len(names) <= 3 else f"{names[0]} ... {names[-1]}"
    mb = sum(_size_mb(d) for d in out_dirs)
    return (
        f"run folders: {len(names)} in {', '.join(p + '/' for p in parents)} ({listed}), {mb:.0f} MB "
        "on disk (make clean removes runs/ and out/)"
    )


def _runner(
    bus: str, runs_dir="runs", drives=None, imu: str = DEFAULT_IMU, checked=None, timing=None, world: str = "analytic"
):
    """inprocess.run, or a :class:`BusRunner`; ``checked``: a robot file (tools.robotfile.check);
    ``world``: the simulator's physics (sim_bus.world.WORLDS)."""
    if checked is not None:
        drives = checked.rf.drives
        imu = checked.rf.imu.profile
    timing = timing or {}
    if bus == "inprocess":
        from . import inprocess

        if any(timing.values()):
            raise UsageError(
                "--realtime/--lockstep-jitter/--fixed-dt: the timing of a bus run; choose --bus udp or socketcan"
            )
        from hal.drives import profile_args

        if (drives is not None and profile_args(drives)) or imu != DEFAULT_IMU:
            raise UsageError("--drives/--imu: a device profile is a bus protocol; choose --bus udp or socketcan")
        if checked is not None:
            fw = checked.fw
            return lambda sc, mode: inprocess.run(
                sc, mode, params=fw.controller, robot=fw.robot, plant_params=checked.plant, world=world
            )
        if world != "analytic":
            return lambda sc, mode: inprocess.run(sc, mode, world=world)
        return inprocess.run
    return BusRunner(
        bus, runs_dir, drives, imu, config=None if checked is None else checked.path, world=world, **timing
    )


def _do_compare(args) -> int:
    from .compare import compare, format_table

    sc = build(
        args.scenario,
        slope_deg=args.slope,
        speed_mps=args.speed,
        payload_kg=args.payload,
        friction=False if args.no_friction else None,
        seed=args.seed,
    )
    check_world(args.world, sc)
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
        from .robotfile import check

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
        return _compare_sets(args, sc, sets, runs_dir, timing)
    runner = _runner(args.bus, runs_dir, drives, args.imu, checked, timing, args.world)
    robot = None if checked is None else checked.fw.robot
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

    from .compare import format_table, run_modes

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
        runner = _runner(args.bus, os.path.join(runs_dir, label), None, DEFAULT_IMU, checked, timing, args.world)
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
        from . import plots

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
    from .compare import compare, format_table

    results = []
    runner = _runner(args.bus, args.runs or os.path.join(args.plot, "runs"))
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
            _say(bar, "\n".join(lines))
    from .compare import shown_headers
    from .legend import legend

    headers = list(dict.fromkeys(h for r in results for h in shown_headers(r)))
    print(legend(headers))
    print(f"figures in {args.plot}/")
    if isinstance(runner, BusRunner):
        print(runs_line(runner.out_dirs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0
