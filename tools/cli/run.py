"""``twip run``: one scenario with one controller over a real bus (twip-sim, a bus logger and
twip-fw; the run itself is :func:`tools.busrun.run_over_bus`), its metrics and the run's report.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

from firmware_py.params import MODES
from hal.imus import DEFAULT_IMU
from sim_bus.scenarios import ALL_BUILDERS, BUILDERS, CONTACT_BUILDERS

from ..busopts import RT_MAX_MISSED, SIM_START_TIMEOUT_S
from ..errors import UsageError
from .options import (
    add_robot_file_arg,
    add_scenario_options,
    add_transport_arg,
    add_world_arg,
    check_world,
    plan_from_args,
    scenario_from_args,
)


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run one controller on a scenario over the CAN bus (twip-sim + twip-fw)",
        description="Start twip-sim, a bus logger and twip-fw on one bus, run SCENARIO with "
        "the controller, compute the metrics from the recorded log.",
    )
    p.add_argument(
        "scenario",
        choices=list(ALL_BUILDERS),
        metavar="SCENARIO",
        help="one of: " + ", ".join(BUILDERS) + "; with --world mujoco also " + ", ".join(CONTACT_BUILDERS),
    )
    add_world_arg(p)
    p.add_argument("--controller", required=True, choices=MODES, metavar="MODE", help="one of: " + ", ".join(MODES))
    add_transport_arg(
        p,
        "transport: socketcan (vcan0), udp (udp_multicast on loopback, fresh group and port) "
        "or auto (default: socketcan vcan0 where it is up, else udp)",
        default="auto",
    )
    p.add_argument("--channel", help="socketcan device (default vcan0) or udp multicast group")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="wall-clock 500 Hz loop and physics (default: lockstep, as fast as possible)",
    )
    add_scenario_options(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/<scenario>-<mode>-<timestamp>)")
    p.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="wall-clock limit for the firmware process (default: 2 x duration + 30 s in "
        "--realtime, else max(120, 20 x duration))",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=SIM_START_TIMEOUT_S,
        metavar="S",
        help="how long twip-sim may take to be ready (bus open, plant loaded) before twip-fw is started "
        f"(default {SIM_START_TIMEOUT_S:g} s: a first numba compile on a slow or emulated machine takes a while)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault in the simulator (repeatable), e.g. drop:msg=feedback,rate=0.05 or "
        "silence:node=IMU,at=10,duration=0.1 (see twip-sim --help)",
    )
    p.add_argument(
        "--max-missed",
        type=int,
        metavar="N",
        help="--realtime: consecutive ticks of missing feedback the firmware tolerates (holding the "
        f"last torques) before FAULT (default here {RT_MAX_MISSED}: the simulator shares the CPUs "
        "with the firmware and virtual machines stall for tens of ms; twip-fw's own default, "
        "for a robot, is 5 = 10 ms at 500 Hz)",
    )
    f = p.add_argument_group("lockstep speed (docs/performance.md)")
    f.add_argument(
        "--lockstep-poll-us",
        type=float,
        default=0.0,
        metavar="US",
        help="twip-fw and twip-sim busy-poll this long before blocking (default 0); give them a CPU each with --cpus",
    )
    f.add_argument("--cpus", metavar="SIM,FW", help="pin twip-sim and twip-fw to these CPUs (--cpu of each), e.g. 0,1")
    f.add_argument(
        "--cpu-dma-latency-us",
        type=int,
        default=None,
        metavar="US",
        help="twip-fw holds this PM QoS CPU wake-up latency limit while it runs (0: idle "
        "CPUs poll instead of halting; needs root, a warning otherwise)",
    )
    p.add_argument(
        "--host",
        choices=("scenario", "external"),
        default="scenario",
        help="with --plan, who plays it: scenario (default: twip-sim's commander) or external (twip host "
        "--input plan, a process of its own; twip-sim --host external)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--mcap",
        nargs="?",
        const="",
        metavar="FILE",
        help="also write the run as MCAP for Foxglove and PlotJuggler (twip export, docs/visualize.md; default "
        "FILE: run.mcap in the run directory)",
    )
    p.add_argument(
        "--live",
        type=int,
        metavar="PORT",
        help="also serve the run live over Foxglove's WebSocket protocol on this TCP port (twip live on the "
        "run's bus, a process of its own that only listens; docs/visualize.md), e.g. --live 8765 --realtime",
    )
    add_robot_file_arg(
        p,
        metavar="FILE",
        help="robot file (docs/robot-file.md) for both programs: that robot simulated, the firmware with "
        "its gains, drives and IMU (instead of --drives/--imu)",
    )
    p.add_argument(
        "--lockstep-jitter",
        metavar="SPEC",
        help="lockstep with real time's timing drawn, deterministic: SEED[,scale=S][,latency_us=L][,loss=P] "
        "(docs/realtime.md)",
    )
    p.add_argument(
        "--plan",
        metavar="FILE",
        help="a plan file (hal.plan; e.g. twip identify --plan): the simulator's host sends its commands "
        "instead of the scenario's, for the plan's duration (checked against the robot file's [host] limits)",
    )
    p.add_argument(
        "--fixed-dt",
        action="store_true",
        help="the firmware differences the wheel angles over the nominal period (the behaviour before the "
        "real-time fix, for comparison)",
    )
    p.add_argument(
        "--fw-command",
        metavar="CMD",
        help="the firmware program to start (default: this install's twip-fw), e.g. the twip-fw of a "
        "firmware-only install: /opt/twip/venv/bin/twip-fw",
    )
    from hal.drives import add_drive_args, add_imu_arg

    add_drive_args(p)
    add_imu_arg(p)
    p.set_defaults(func=_do_run)


def record_line(info: dict) -> str:
    """The record's verdict and the recorder's headroom, one line."""
    r = info.get("record") or {}
    rc = info.get("recorder") or {}
    line = r.get("message", "not checked")
    peak, buf = rc.get("peak_queue_bytes"), rc.get("rcvbuf_bytes")
    if peak is not None and buf:
        line += f"; recorder queue peak {peak / 1024:.0f} KiB of {buf / 1024:.0f} KiB"
    return line


def _fmt(v, unit="") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:g}{unit}"
    return f"{v}{unit}"


def status_lines(st: dict | None, realtime: bool, max_missed: int | None = None) -> list[str]:
    if not st:
        return ["firmware: no status (see fw.stderr.log)"]
    lat = st.get("lateness_us") or {}
    jit = st.get("period_jitter_us") or {}
    comp = st.get("compute_us") or {}
    e2e = st.get("e2e") or {}
    rej = sum(int(d.get("rejected", 0)) for d in e2e.values() if isinstance(d, dict))
    crc = sum(int(d.get("wrong_crc", 0)) for d in e2e.values() if isinstance(d, dict))
    from ..runner import pct_of_ticks

    fault = st.get("fault")
    lines = [
        f"firmware: {st.get('ticks')} ticks ({st.get('clock')}), ended in {st.get('state')}, "
        + ("no fault" if fault in (None, "none") else f"fault {fault}")
        + f", overruns {pct_of_ticks(st.get('overruns'), st.get('ticks'))}, missed feedback "
        f"{pct_of_ticks(st.get('missed_feedback'), st.get('ticks'))}, "
        f"e2e rejected {rej} (crc {crc})"
    ]
    if realtime or lat.get("n"):
        lines.append(
            f"timing: lateness p50/p99/p99.9/max {_fmt(lat.get('p50'))}/{_fmt(lat.get('p99'))}/"
            f"{_fmt(lat.get('p999'))}/{_fmt(lat.get('max'))} us, period jitter p99 "
            f"{_fmt(jit.get('p99'))} us, compute p99 {_fmt(comp.get('p99'))} us"
        )
    if realtime:
        from ..runner import timing_hint

        lines.append(timing_hint() if max_missed is None else timing_hint(max_missed))
    sh = st.get("slip_hold")
    if sh:
        lines.append(
            f"slip hold: slip declared {sh['episodes']} times, {sh['declared_s']} s in all, encoder check skipped "
            f"{sh['encoder_check_skipped_ticks']} ticks; ImuAccel {sh['imu_accel_frames']} frames read, "
            f"{sh['imu_accel_rejected']} rejected"
        )
    return lines


def _start_live(args, cfg):
    """--live PORT: ``twip live`` on this run's bus (a process of its own, listening only), or None."""
    if args.live is None:
        return None
    if not 0 <= args.live <= 65535:
        raise UsageError(f"--live: a TCP port 0..65535, got {args.live}")
    from ..live import spawn

    try:
        p, ready = spawn(cfg, args.live)
    except RuntimeError as e:
        raise UsageError(f"--live {args.live}: {e}") from None
    print(f"twip run: serving the run live at {ready['ws']} (twip live; Foxglove: Open connection)", file=sys.stderr)
    return p


def _do_run(args) -> int:
    from .. import metrics as M
    from ..busrun import BusUnavailable, RunError, resolve_bus, run_over_bus, speed_args
    from ..compare import format_table

    sc = scenario_from_args(args)
    check_world(args.world, sc)
    if args.host == "external" and not args.plan:
        raise UsageError("--host external: give the --plan that twip host drives")
    plan = plan_from_args(args.plan, args.config) if args.plan else None  # PlanError: one line, exit 2
    run_sc = sc  # the scenario twip-sim builds; with a plan, its commands and duration are the plan's
    if plan is not None:
        from sim_bus.scenarios import with_plan

        sc = with_plan(sc, plan)
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"--timeout: must be a positive number of seconds, got {args.timeout}")
    try:
        cfg = resolve_bus(args.bus, args.channel)
    except BusUnavailable as e:
        raise UsageError(str(e)) from None
    from hal.drives import DRIVE_DESTS, configs_from_args

    try:
        drives = configs_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    robot = None
    if args.config:
        if any(getattr(args, k) for k in DRIVE_DESTS) or args.imu != DEFAULT_IMU:
            raise UsageError("--config gives the drives and the IMU: leave out --drives* and --imu")
        from ..robotfile import check

        robot = check(args.config).fw.robot  # a bad file: exit 2 before anything starts
    if args.lockstep_jitter:
        from hal.jitter import parse_jitter

        if args.realtime:
            raise UsageError("--lockstep-jitter: lockstep only (leave out --realtime)")
        try:
            parse_jitter(args.lockstep_jitter)
        except ValueError as e:
            raise UsageError(str(e)) from None
    fw_cmd = None
    if args.fw_command:
        import shlex
        import shutil

        fw_cmd = shlex.split(args.fw_command)
        if not fw_cmd or shutil.which(fw_cmd[0]) is None:
            raise UsageError(f"--fw-command: {args.fw_command!r} is not an executable")
    try:
        if not (math.isfinite(args.start_timeout) and args.start_timeout > 0):
            raise UsageError(f"--start-timeout: must be a positive number of seconds, got {args.start_timeout}")
        if args.max_missed is not None and args.max_missed < 0:
            raise UsageError(f"--max-missed: must be >= 0, got {args.max_missed}")
        missed = args.max_missed if args.max_missed is not None else RT_MAX_MISSED
        fw_args = ("--max-missed", str(missed)) if args.realtime else ()
        from sim_bus.faults import parse_fault

        for spec in args.fault:
            try:
                parse_fault(spec)
            except ValueError as e:
                raise UsageError(f"--fault {spec}: {e}") from None
        sim_args = tuple(a for spec in args.fault for a in ("--fault", spec))
        try:
            sim_speed, fw_speed = speed_args(args.lockstep_poll_us, args.cpus, args.cpu_dma_latency_us)
        except ValueError as e:
            raise UsageError(str(e)) from None
        sim_args += sim_speed
        if args.world != "analytic":
            sim_args += ("--world", args.world)  # the simulator's physics; the firmware is the same
        fw_args += fw_speed
        live = _start_live(args, cfg)
        try:
            rec, info = run_over_bus(
                run_sc,
                args.controller,
                bus=cfg,
                realtime=args.realtime,
                out_dir=args.out,
                fw_args=fw_args,
                sim_args=sim_args,
                timeout=args.timeout,
                start_timeout=args.start_timeout,
                drives=drives,
                imu=args.imu,
                config=args.config,
                fw_command=fw_cmd,
                jitter=args.lockstep_jitter,
                fixed_dt=args.fixed_dt,
                plan=plan,
                host=args.host,
            )
        finally:
            if live is not None:
                live.terminate()
                try:
                    live.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    live.kill()
                    live.communicate()
    except RunError as e:
        info = e.info
        if args.json:
            print(
                json.dumps(
                    {
                        "scenario": sc.name,
                        "controller": args.controller,
                        "error": str(e),
                        "bus": info.get("bus"),
                        "log": info.get("log"),
                        "status": info.get("status"),
                        "record": info.get("record"),
                        "stderr_tail": info.get("stderr_tail"),
                    },
                    indent=2,
                )
            )
        print(f"twip run: error: {e}", file=sys.stderr)
        for n, t in (info.get("stderr_tail") or {}).items():
            if t:
                print(f"--- {n} stderr (last lines):\n{t}", file=sys.stderr)
        return 1
    m = M.compute(rec, sc, robot)
    ok = not info["errors"]
    mcap = None
    if args.mcap is not None:
        from ..export import export_mcap

        mcap = export_mcap(info["out_dir"], args.mcap or None, quiet=args.json)
    if args.json:
        out = {
            "scenario": sc.name,
            "controller": args.controller,
            "world": args.world,
            **m,
            "rtf": info["rtf"],
            "realtime": args.realtime,
            "bus": info["bus"],
            "log": info["log"],
            "status": info["status"],
            "frames": info["frames"],
            "missing": info["missing"],
            "record": info["record"],
            "ok": ok,
            "errors": info["errors"],
        }
        if mcap is not None:
            out["mcap"] = mcap.as_dict()
        print(json.dumps(out, indent=2))
    else:
        res = {
            "scenario": sc.name,
            "slope_deg": sc.slope_deg,
            "speed_mps": sc.speed_mps,
            "friction": sc.friction,
            "seed": sc.seed,
            "world": args.world,
            "results": {args.controller: m},
        }
        if args.config:
            res["config"] = args.config
        print(format_table(res))
        print(f"run folder: {info['out_dir']}/ (bus log, info.json, the programs' output; twip export it)")
        b = info["bus"]
        print(
            f"bus: {b['interface']} {b['channel']}"
            + (f" port {b['port']}" if "port" in b else "")
            + f"; {info['frames']} frames logged to {info['log']['candump']} and {info['log']['blf']}"
        )
        print("record " + record_line(info))
        if info["missing"]:
            print("missing frames (held): " + ", ".join(f"{k} {v}" for k, v in info["missing"].items()))
        st = info["status"] or {}
        loop = f"{_fmt(st.get('rtf'))} over the firmware loop ({_fmt(st.get('wall_s'))} s), " if st.get("rtf") else ""
        print(
            f"real-time factor {loop}{_fmt(info['rtf'])} with start-up ({info['sim_s']:g} s simulated in "
            f"{_fmt(info['fw_wall_s'])} s of twip-fw wall time)"
        )
        for line in status_lines(info["status"], args.realtime, missed):
            print(line)
        if mcap is not None:
            print("mcap: " + mcap.line())
    for e in info["errors"]:
        print(f"twip run: error: {e}", file=sys.stderr)
    return 0 if ok else 1
