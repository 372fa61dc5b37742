"""``twip run``: one scenario with one controller over a real bus, as three processes' worth of nodes.

``twip-sim`` (plant, drivers, IMU, scenario host), a logger in this process (python-can's candump
and BLF writers) and ``twip-fw`` (the controller) share one bus: socketcan ``vcan0`` where the
kernel has it, else udp_multicast on loopback with a fresh group and port. The metrics are computed
from the recorded log alone (:func:`tools.logrecord.record_from_log`), so they measure what went
over the bus. :func:`run_over_bus` is the same run as a ``tools.compare`` runner.
"""
from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from firmware_py.params import MODES, ControllerParams
from hal.bus import BusConfig, unique_udp_channel, vcan_available
from sim_bus.scenarios import BUILDERS, Scenario, build

from . import metrics as M
from .compare import format_table
from .completeness import Completeness
from .completeness import check as check_completeness
from .logrecord import BusLogger, record_from_log
from .procs import ProcessGroup, ProcTimeout

BUS_CHOICES = ("auto", "udp", "socketcan")
SIM_IDLE_TIMEOUT_S = 3.0


class RunError(RuntimeError):
    """A bus run produced no usable log. ``.info`` holds what is known (paths, stderr tails)."""

    def __init__(self, message: str, info: dict | None = None) -> None:
        super().__init__(message)
        self.info = info or {}


class BusUnavailable(ValueError):
    """The requested transport cannot be used here (bad input: exit 2)."""


# --------------------------------------------------------------------------------------------------
# bus selection


def resolve_bus(bus: Any = None, channel: str | None = None) -> BusConfig:
    """``bus``: a BusConfig (used as is), or "auto"/None (vcan0 if up, else udp), "udp", "socketcan".

    udp always gets a fresh group and port (:func:`hal.bus.unique_udp_channel`); ``channel``
    overrides the group (udp) or the device (socketcan, default vcan0).
    """
    if isinstance(bus, BusConfig):
        return bus
    kind = (bus or "auto").lower()
    if kind in ("udp_multicast",):
        kind = "udp"
    if kind not in BUS_CHOICES:
        raise BusUnavailable(f"--bus: unknown transport {bus!r}; choose from {', '.join(BUS_CHOICES)}")
    if kind == "auto":
        dev = channel or "vcan0"
        kind = "socketcan" if vcan_available(dev)[0] else "udp"
        if kind == "udp":
            channel = None
    if kind == "socketcan":
        dev = channel or "vcan0"
        ok, why = vcan_available(dev)
        if not ok:
            raise BusUnavailable(f"--bus socketcan: {why}")
        return BusConfig("socketcan", dev)
    cfg = unique_udp_channel()
    return cfg.replace(channel=channel) if channel else cfg


def bus_info(cfg: BusConfig) -> dict:
    d = {"interface": cfg.interface, "channel": cfg.channel}
    port = cfg.kwargs.get("port")
    if port is not None:
        d["port"] = port
    return d


def bus_args(cfg: BusConfig) -> list[str]:
    out = []
    if cfg.interface is not None:
        out += ["--interface", str(cfg.interface)]
    if cfg.channel is not None:
        out += ["--channel", str(cfg.channel)]
    port = cfg.kwargs.get("port")
    if port is not None:
        out += ["--port", str(port)]
    return out


# --------------------------------------------------------------------------------------------------
# the run


def scenario_args(sc: Scenario) -> list[str]:
    """twip-sim's arguments that rebuild ``sc`` (name and the builder overrides it was made with)."""
    p = sc.params or {}
    out = [sc.name]
    for key, opt in (("slope_deg", "--slope"), ("speed_mps", "--speed"), ("payload_kg", "--payload")):
        if p.get(key) is not None:
            out += [opt, repr(float(p[key]))]
    if not sc.friction:
        out.append("--no-friction")
    out += ["--seed", str(int(sc.seed))]
    return out


def default_out_dir(scenario: str, mode: str, root: str | Path = "runs") -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{scenario}-{mode}-{stamp}"
    out, i = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


def default_timeout(duration_s: float, realtime: bool) -> float:
    return 2.0 * duration_s + 30.0 if realtime else max(120.0, 20.0 * duration_s)


def last_json(stdout: str, key: str) -> dict | None:
    """The last ``{key: {...}}`` JSON line of a program's stdout."""
    found = None
    for line in stdout.splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            found = obj[key]
    return found


def parse_status(stdout: str) -> dict | None:
    """The last ``{"status": {...}}`` JSON line of the firmware's stdout."""
    return last_json(stdout, "status")


def parse_sim_report(stdout: str) -> dict | None:
    """The ``{"sim": {...}}`` line of the simulator's stdout (counters, ``tx_frames``)."""
    return last_json(stdout, "sim")


def check_record(logger: BusLogger, procs: dict, rec=None, faults: bool = False) -> Completeness:
    """The completeness of a run's record (:func:`tools.completeness.check`): ``procs`` maps
    "fw"/"sim" to finished processes (their stdout holds the transmit counters); ``rec`` (the
    Record rebuilt from the log) adds the per-tick check unless ``faults`` were injected."""
    sent = {}
    if "fw" in procs:
        st = parse_status(procs["fw"].stdout)
        sent["twip-fw"] = (st or {}).get("tx_frames")
    if "sim" in procs:
        sent["twip-sim"] = (parse_sim_report(procs["sim"].stdout) or {}).get("tx_frames")
    gaps = None
    if rec is not None and not faults:
        gaps = {k: v for k, v in getattr(rec, "missing", {}).items() if v}
    return check_completeness(logger.per_id, sent, logger.kernel_drops, gaps)


def _tail(text: str, n: int = 8) -> str:
    return "\n".join(text.rstrip().splitlines()[-n:])


RT_MAX_MISSED = 25  # --realtime runs of twip run: 50 ms at 500 Hz


def run_over_bus(scenario, mode: str, bus: Any = None, realtime: bool = False,
                 out_dir: str | Path | None = None, timeout: float | None = None,
                 rate_hz: float | None = None, echo_stderr=None, fw_args=(), sim_args=(),
                 record: bool = True) -> tuple:
    """Run ``scenario`` (a Scenario or a name) with controller ``mode`` over the bus.

    Returns ``(Record, info)``; the Record is rebuilt from the candump log alone. ``info``:
    ``bus``, ``log`` (candump/blf paths), ``out_dir``, ``status`` (the firmware's final counters,
    or None), ``rtf`` (simulated time / firmware process wall time), ``wall_s``, ``returncodes``,
    ``frames``, ``missing`` (frames missing per message), ``errors`` (empty when both processes
    ended by themselves with exit code 0). Raises :class:`RunError` when the log holds no tick.
    For ``tools.compare.compare`` use ``lambda sc, m: run_over_bus(sc, m, ...)[0]``.
    ``record=False``: no bus logger (the firmware and the simulator alone on the bus, as
    ``twip bench`` times them); the Record is then None and ``info`` has no ``log``/``frames``.
    """
    sc = scenario if isinstance(scenario, Scenario) else build(str(scenario))
    if mode not in MODES:
        raise ValueError(f"controller: must be one of {', '.join(MODES)}, got {mode!r}")
    cfg = resolve_bus(bus)
    rate = float(rate_hz or ControllerParams().rate_hz)
    ticks = int(round(sc.duration_s * rate))
    timeout = default_timeout(sc.duration_s, realtime) if timeout is None else float(timeout)
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc.name, mode)
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    bargs = bus_args(cfg)
    rt = ["--realtime"] if realtime else []
    sim_argv = [py, "-m", "sim_bus.main", *scenario_args(sc), *rt, *bargs, *sim_args,
                "--idle-timeout", f"{SIM_IDLE_TIMEOUT_S:g}", "--max-wall", f"{timeout + 15:g}"]
    fw_argv = [py, "-m", "firmware_py.main", "--controller", mode, "--ticks", str(ticks),
               "--rate", f"{rate:g}", *rt, *bargs, *fw_args]
    info: dict[str, Any] = {"scenario": sc.name, "controller": mode, "bus": bus_info(cfg),
                            "realtime": realtime, "ticks": ticks, "out_dir": str(out),
                            "argv": {"sim": sim_argv, "fw": fw_argv}, "errors": []}
    errors: list[str] = info["errors"]
    t0 = time.monotonic()
    logger = BusLogger(cfg, out) if record else None
    if logger is not None:
        info["log"] = {k: str(v) for k, v in logger.paths.items()}
    procs = {}
    with logger or contextlib.nullcontext():  # up before any node sends; closed after the processes
        with ProcessGroup(grace_s=3.0, echo_stderr=echo_stderr) as pg:
            procs["sim"] = pg.start("sim", sim_argv)
            procs["fw"] = pg.start("fw", fw_argv)
            try:
                pg.wait("fw", timeout)
            except ProcTimeout:
                errors.append(f"twip-fw did not finish within --timeout {timeout:g} s (stopped)")
            if not pg.wait("sim", SIM_IDLE_TIMEOUT_S + 5.0, raise_on_timeout=False):
                errors.append("twip-sim did not exit after the firmware ended (stopped)")
        time.sleep(0.05)  # the notifier's last reads
    info["wall_s"] = round(time.monotonic() - t0, 3)
    if logger is not None:
        info["frames"] = logger.frames
        info["recorder"] = {k: v for k, v in (logger.summary or {}).items() if k != "per_id"}
        if logger.errors:
            errors.append("recorder: " + "; ".join(logger.errors[:3]))
    fw = procs["fw"]
    info["returncodes"] = {n: p.returncode for n, p in procs.items()}
    for n, p in procs.items():
        (out / f"{n}.stderr.log").write_text(p.stderr)
        (out / f"{n}.stdout.log").write_text(p.stdout)
    status = parse_status(fw.stdout)
    info["status"] = status
    fw_wall = fw.wall_s
    info["fw_wall_s"] = None if fw_wall is None else round(fw_wall, 3)
    done = status.get("ticks", ticks) if status else ticks
    sim_s = done / rate
    info["sim_s"] = sim_s
    info["rtf"] = round(sim_s / fw_wall, 3) if fw_wall else None
    for n, p in procs.items():
        rc = p.returncode
        if rc not in (0, None) and not p.stopped_by_us:
            what = "twip-fw" if n == "fw" else "twip-sim"
            errors.append(f"{what} exited with code {rc}: {_tail(p.stderr, 3) or '(no stderr)'}")
    if fw.returncode == 0 and status is None:
        errors.append("twip-fw printed no status line")
    info["stderr_tail"] = {n: _tail(p.stderr) for n, p in procs.items()}
    if logger is None:
        (out / "info.json").write_text(json.dumps(info, indent=2, default=str))
        return None, info
    rec = None
    try:
        rec = record_from_log(logger.paths["candump"], sc)
    except Exception as e:  # noqa: BLE001 - an unreadable log is a failed run
        errors.append(f"cannot read the bus log {logger.paths['candump']}: {e}")
    if rec is not None:
        info["missing"] = {k: v for k, v in getattr(rec, "missing", {}).items() if v}
        if 0 < rec.n < done:
            info["missing"]["ticks"] = done - rec.n
    # the record against the nodes' own transmit counters (and the ticks, without faults)
    faults = "--fault" in sim_args
    comp = check_record(logger, procs, rec, faults=faults)
    if rec is not None and not faults and 0 < rec.n < done:
        comp.tick_gaps["ticks"] = done - rec.n
        comp.complete = False
    info["record"] = comp.as_dict()
    if not comp.complete:
        errors.append(comp.message() + _drop_hint(comp, info.get("recorder") or {}))
    elif rec is not None and rec.n == 0:
        errors.append(f"the bus log holds no tick ({logger.frames} frames)")
    (out / "info.json").write_text(json.dumps(info, indent=2, default=str))
    if rec is None or rec.n == 0 or not comp.complete:
        # no metrics from a record that is missing or may be incomplete (docs/record.md)
        raise RunError("; ".join(errors), info)
    return rec, info


# --------------------------------------------------------------------------------------------------
# command line


def add_subparser(sub) -> None:
    from .cmd_compare import _scenario_options
    p = sub.add_parser("run", help="run one controller on a scenario over the CAN bus (twip-sim + twip-fw)",
                       description="Start twip-sim, a bus logger and twip-fw on one bus, run SCENARIO with "
                                   "the controller, compute the metrics from the recorded log.")
    p.add_argument("scenario", choices=list(BUILDERS), metavar="SCENARIO", help="one of: " + ", ".join(BUILDERS))
    p.add_argument("--controller", required=True, choices=MODES, metavar="MODE",
                   help="one of: " + ", ".join(MODES))
    p.add_argument("--bus", choices=BUS_CHOICES, default="auto",
                   help="transport: socketcan (vcan0), udp (udp_multicast on loopback, fresh group and port) "
                        "or auto (default: socketcan vcan0 where it is up, else udp)")
    p.add_argument("--channel", help="socketcan device (default vcan0) or udp multicast group")
    p.add_argument("--realtime", action="store_true",
                   help="wall-clock 500 Hz loop and physics (default: lockstep, as fast as possible)")
    _scenario_options(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/<scenario>-<mode>-<timestamp>)")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="wall-clock limit for the firmware process (default: 2 x duration + 30 s in "
                        "--realtime, else max(120, 20 x duration))")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault in the simulator (repeatable), e.g. drop:msg=feedback,rate=0.05 or "
                        "silence:node=IMU,at=10,duration=0.1 (see twip-sim --help)")
    p.add_argument("--max-missed", type=int, metavar="N",
                   help="--realtime: consecutive ticks of missing feedback the firmware tolerates (holding the "
                        f"last torques) before FAULT (default here {RT_MAX_MISSED}: the simulator shares the CPUs "
                        "with the firmware and virtual machines stall for tens of ms; twip-fw's own default, "
                        "for a robot, is 5 = 10 ms at 500 Hz)")
    f = p.add_argument_group("lockstep speed (see the README's Performance section)")
    f.add_argument("--lockstep-poll-us", type=float, default=0.0, metavar="US",
                   help="twip-fw and twip-sim busy-poll this long before blocking (default 0); "
                        "give them a CPU each with --cpus")
    f.add_argument("--cpus", metavar="SIM,FW",
                   help="pin twip-sim and twip-fw to these CPUs (--cpu of each), e.g. 0,1")
    f.add_argument("--cpu-dma-latency-us", type=int, default=None, metavar="US",
                   help="twip-fw holds this PM QoS CPU wake-up latency limit while it runs (0: idle "
                        "CPUs poll instead of halting; needs root, a warning otherwise)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_do_run)


def speed_args(poll_us: float = 0.0, cpus: str | None = None, qos_us: int | None = None) -> tuple:
    """(twip-sim, twip-fw) arguments of ``twip run``'s lockstep speed options; ValueError on bad
    values."""
    if not (math.isfinite(poll_us) and 0.0 <= poll_us <= 1e6):
        raise ValueError(f"--lockstep-poll-us: must be in 0..1000000, got {poll_us:g}")
    sim: list[str] = []
    fw: list[str] = []
    if poll_us:
        sim += ["--lockstep-poll-us", f"{poll_us:g}"]
        fw += ["--lockstep-poll-us", f"{poll_us:g}"]
    if cpus is not None:
        parts = cpus.split(",")
        try:
            ids = [int(x) for x in parts]
        except ValueError:
            ids = []
        if len(ids) != 2 or min(ids) < 0:
            raise ValueError(f"--cpus: must be two CPU numbers SIM,FW such as 0,1, got {cpus!r}")
        sim += ["--cpu", str(ids[0])]
        fw += ["--cpu", str(ids[1])]
    if qos_us is not None:
        if not 0 <= qos_us <= 10_000_000:
            raise ValueError(f"--cpu-dma-latency-us: must be in 0..10000000, got {qos_us}")
        fw += ["--cpu-dma-latency-us", str(int(qos_us))]
    return tuple(sim), tuple(fw)


def _drop_hint(comp: Completeness, recorder: dict) -> str:
    """What to do about kernel drops: a bigger receive buffer (docs/record.md)."""
    if not comp.kernel_drops:
        return ""
    buf = recorder.get("rcvbuf_bytes") or 0
    how = recorder.get("rcvbuf_how") or ""
    hint = f" (the recorder's receive buffer was {buf / 1024:.0f} KiB"
    if not how.startswith("SO_RCVBUFFORCE"):
        hint += ", capped by net.core.rmem_max: run as root or raise it, e.g. sysctl -w net.core.rmem_max=33554432"
    return hint + ")"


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


def status_lines(st: dict | None, realtime: bool) -> list[str]:
    if not st:
        return ["firmware: no status (see fw.stderr.log)"]
    lat = st.get("lateness_us") or {}
    jit = st.get("period_jitter_us") or {}
    comp = st.get("compute_us") or {}
    e2e = st.get("e2e") or {}
    rej = sum(int(d.get("rejected", 0)) for d in e2e.values() if isinstance(d, dict))
    crc = sum(int(d.get("wrong_crc", 0)) for d in e2e.values() if isinstance(d, dict))
    lines = [f"firmware: {st.get('ticks')} ticks ({st.get('clock')}), state {st.get('state')}, "
             f"fault {st.get('fault')}, overruns {st.get('overruns')}, missed feedback {st.get('missed_feedback')}, "
             f"e2e rejected {rej} (crc {crc})"]
    if realtime or lat.get("n"):
        lines.append(f"timing: lateness p50/p99/p99.9/max {_fmt(lat.get('p50'))}/{_fmt(lat.get('p99'))}/"
                     f"{_fmt(lat.get('p999'))}/{_fmt(lat.get('max'))} us, period jitter p99 "
                     f"{_fmt(jit.get('p99'))} us, compute p99 {_fmt(comp.get('p99'))} us")
    return lines


def _do_run(args) -> int:
    from .cli import UsageError
    sc = build(args.scenario, slope_deg=args.slope, speed_mps=args.speed, payload_kg=args.payload,
               friction=False if args.no_friction else None, seed=args.seed)
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"--timeout: must be a positive number of seconds, got {args.timeout}")
    try:
        cfg = resolve_bus(args.bus, args.channel)
    except BusUnavailable as e:
        raise UsageError(str(e)) from None
    try:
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
        fw_args += fw_speed
        rec, info = run_over_bus(sc, args.controller, bus=cfg, realtime=args.realtime, out_dir=args.out,
                                 fw_args=fw_args, sim_args=sim_args,
                                 timeout=args.timeout)
    except RunError as e:
        info = e.info
        if args.json:
            print(json.dumps({"scenario": sc.name, "controller": args.controller, "error": str(e),
                              "bus": info.get("bus"), "log": info.get("log"), "status": info.get("status"),
                              "record": info.get("record"),
                              "stderr_tail": info.get("stderr_tail")}, indent=2))
        print(f"twip run: error: {e}", file=sys.stderr)
        for n, t in (info.get("stderr_tail") or {}).items():
            if t:
                print(f"--- {n} stderr (last lines):\n{t}", file=sys.stderr)
        return 1
    m = M.compute(rec, sc)
    ok = not info["errors"]
    if args.json:
        out = {"scenario": sc.name, "controller": args.controller, **m, "rtf": info["rtf"],
               "realtime": args.realtime, "bus": info["bus"], "log": info["log"], "status": info["status"],
               "frames": info["frames"], "missing": info["missing"], "record": info["record"],
               "ok": ok, "errors": info["errors"]}
        print(json.dumps(out, indent=2))
    else:
        res = {"scenario": sc.name, "slope_deg": sc.slope_deg, "speed_mps": sc.speed_mps,
               "friction": sc.friction, "seed": sc.seed, "results": {args.controller: m}}
        print(format_table(res))
        b = info["bus"]
        print(f"bus: {b['interface']} {b['channel']}" + (f" port {b['port']}" if "port" in b else "")
              + f"; {info['frames']} frames logged to {info['log']['candump']} and {info['log']['blf']}")
        print("record " + record_line(info))
        if info["missing"]:
            print("missing frames (held): " + ", ".join(f"{k} {v}" for k, v in info["missing"].items()))
        st = info["status"] or {}
        loop = (f"{_fmt(st.get('rtf'))} over the firmware loop ({_fmt(st.get('wall_s'))} s), "
                if st.get("rtf") else "")
        print(f"real-time factor {loop}{_fmt(info['rtf'])} with start-up ({info['sim_s']:g} s simulated in "
              f"{_fmt(info['fw_wall_s'])} s of twip-fw wall time)")
        for line in status_lines(info["status"], args.realtime):
            print(line)
    for e in info["errors"]:
        print(f"twip run: error: {e}", file=sys.stderr)
    return 0 if ok else 1
