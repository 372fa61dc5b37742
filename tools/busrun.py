"""One scenario with one controller over a real bus, as three processes' worth of nodes: the
library behind ``twip run``, ``twip compare --bus``, ``twip faults`` and ``twip bench``.

``twip-sim`` (plant, drivers, IMU, scenario host), a logger in this process (python-can's candump
and BLF writers) and ``twip-fw`` (the controller) share one bus: socketcan ``vcan0`` where the
kernel has it, else udp_multicast on loopback with a fresh group and port. The metrics are computed
from the recorded log alone (:func:`tools.logparse.record_from_log`), so they measure what went
over the bus. :func:`run_over_bus` is the same run as a ``tools.compare`` runner; the ``twip run``
command line is ``tools/cli/run.py``.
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
from hal.drives import profile_args
from hal.imus import DEFAULT_IMU, is_serial
from sim_bus.scenarios import Scenario, build

from .buslog import BusLogger

# the --bus transports and the run defaults that twip's parser shows (tools/busopts.py: light at import)
from .busopts import BUS_CHOICES, RT_MAX_MISSED, SIM_START_TIMEOUT_S  # noqa: F401 - RT_MAX_MISSED re-exported
from .completeness import Completeness
from .completeness import check as check_completeness
from .logparse import record_from_log
from .procs import ProcessGroup, ProcTimeout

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


#: in a run directory while its run has not finished: created when the run starts, removed when its
#: info.json is written; left behind by an interrupted run (Ctrl-C, a kill), whose log ends mid-run
PARTIAL_NAME = "PARTIAL"


def _start_partial(out: Path) -> None:
    (out / PARTIAL_NAME).write_text(
        "started and not finished: interrupted (Ctrl-C or a kill) unless it is still running; the bus log "
        "ends mid-run, no info.json\n"
    )


def _write_info(out: Path, info: dict) -> None:
    """info.json, and the run no longer partial."""
    (out / "info.json").write_text(json.dumps(info, indent=2, default=str))
    (out / PARTIAL_NAME).unlink(missing_ok=True)


def partial_reason(run_dir: str | Path) -> str | None:
    """Why ``run_dir`` holds a partial run (its PARTIAL marker's text), or None."""
    f = Path(run_dir) / PARTIAL_NAME
    try:
        return f.read_text().strip() or "interrupted"
    except OSError:
        return None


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


def check_record(logger: BusLogger, procs: dict, rec=None, faults: bool = False, foreign_ids=()) -> Completeness:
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
    return check_completeness(logger.per_id, sent, logger.kernel_drops, gaps, foreign_ids=foreign_ids)


def _tail(text: str, n: int = 8) -> str:
    return "\n".join(text.rstrip().splitlines()[-n:])


def run_over_bus(
    scenario,
    mode: str,
    bus: Any = None,
    realtime: bool = False,
    out_dir: str | Path | None = None,
    timeout: float | None = None,
    rate_hz: float | None = None,
    echo_stderr=None,
    fw_args=(),
    sim_args=(),
    record: bool = True,
    start_timeout: float = SIM_START_TIMEOUT_S,
    foreign_ids=(),
    ignore_ids=(),
    drives=None,
    imu: str = DEFAULT_IMU,
    config=None,
    fw_command=None,
    jitter: str | None = None,
    fixed_dt: bool = False,
    plan=None,
    host: str = "scenario",
) -> tuple:
    """Run ``scenario`` (a Scenario or a name) with controller ``mode`` over the bus.

    Returns ``(Record, info)``; the Record is rebuilt from the candump log alone. ``info``:
    ``bus``, ``log`` (candump/blf paths), ``out_dir``, ``status`` (the firmware's final counters,
    or None), ``rtf`` (simulated time / firmware process wall time), ``wall_s``, ``returncodes``,
    ``frames``, ``missing`` (frames missing per message), ``errors`` (empty when both processes
    ended by themselves with exit code 0). Raises :class:`RunError` when the log holds no tick.
    For ``tools.compare.compare`` use ``lambda sc, m: run_over_bus(sc, m, ...)[0]``.
    ``record=False``: no bus logger (the firmware and the simulator alone on the bus, as
    ``twip bench`` times them); the Record is then None and ``info`` has no ``log``/``frames``.
    ``start_timeout``: how long twip-sim may take to say it is ready (its ``{"ready": ...}``
    line: bus open, plant loaded) before twip-fw is started; a slow or emulated machine that
    compiles the plant first is waited for, not raced (RunError when it never comes).
    ``foreign_ids``: IDs another sender on the bus is expected to send (a ``cangen`` flood):
    counted in the record's ``foreign``, not taken for an incomplete record.
    ``drives``: the (right, left) ``hal.drives.DriveConfig`` of both processes (None: twip), given to
    twip-fw and twip-sim alike; the record reads those drives' torque commands.
    ``imu``: the IMU profile (twip, witmotion, bno08x-rvc): a serial IMU's pty path comes from
    twip-sim's ready line and goes to twip-fw as ``--imu-port``.
    ``jitter``: the lockstep jitter mode's spec (hal.jitter: real time's timing drawn, both
    programs); ``fixed_dt``: the firmware differences over the nominal period (before the
    real-time fix, docs/realtime.md).
    ``config``: a robot file both programs read (docs/robot-file.md); ``fw_command``: the firmware
    program's argv prefix (default this Python's ``-m firmware_py.main``: e.g. another install's
    ``twip-fw``).
    ``plan`` (a ``hal.plan.Plan``): twip-sim's host sends the plan's commands instead of the
    scenario's (``twip-sim --plan``, the plan written to the run directory as plan.toml), for the
    plan's duration.
    ``ignore_ids`` (socketcan): IDs the recorder keeps out in the kernel (tools/capture.py
    ``--ignore-id``): a flood that would swamp the recorder of a slow machine.
    ``host``: who plays the plan, "scenario" (twip-sim's commander) or "external" (``twip host
    --input plan``, a process of its own; twip-sim ``--host external``).
    """
    sc = scenario if isinstance(scenario, Scenario) else build(str(scenario))
    if host not in ("scenario", "external"):
        raise ValueError(f"host: scenario or external, got {host!r}")
    if host == "external" and plan is None:
        raise ValueError("host external: give the plan that twip host drives")
    plan_path = None
    base = sc  # what twip-sim builds by name; the plan goes to it as a file
    if plan is not None:
        # a plan (hal.plan.Plan) drives the simulator's host instead of the scenario's commands: the
        # scenario's world, the plan's commands and duration (sim_bus.scenarios.with_plan)
        from sim_bus.scenarios import with_plan

        sc = with_plan(sc, plan)
    if config is not None:
        # both programs read the robot file (its drives, IMU, rate, robot); the run's bus and
        # clock are this run's: the bus options below beat the file's [bus], and lockstep is
        # --no-realtime whatever [loop] realtime says
        from hal.robotfile import load

        rf = load(config)
        drives = rf.drives
        imu = rf.imu.profile
        rate_hz = rate_hz or rf.rate_hz
        fw_args = ["--config", str(config), *([] if realtime else ["--no-realtime"]), *fw_args]
        sim_args = ["--config", str(config), *sim_args]
    elif drives is not None and profile_args(drives):
        # the emulated drives run at 1 Mbit/s (odrv.can.config.baud_rate = 1000000): the firmware's
        # bus budget would otherwise assume the drive's default (ODrive's 250 kbit/s) and refuse 500 Hz
        fw_args = [*profile_args(drives), "--bitrate", "1000000", *fw_args]
        sim_args = [*profile_args(drives), *sim_args]
    if imu != DEFAULT_IMU and config is None:
        sim_args = [*sim_args, "--imu", imu]
        fw_args = [*fw_args, "--imu", imu]
    if jitter is not None:
        if realtime:
            raise ValueError("jitter: the lockstep jitter mode is lockstep only")
        fw_args = [*fw_args, "--lockstep-jitter", str(jitter)]
        sim_args = [*sim_args, "--lockstep-jitter", str(jitter)]
    if fixed_dt:
        fw_args = [*fw_args, "--fixed-dt"]
    if mode not in MODES:
        raise ValueError(f"controller: must be one of {', '.join(MODES)}, got {mode!r}")
    cfg = resolve_bus(bus)
    rate = float(rate_hz or ControllerParams().rate_hz)
    ticks = int(round(sc.duration_s * rate))
    timeout = default_timeout(sc.duration_s, realtime) if timeout is None else float(timeout)
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc.name, mode)
    out.mkdir(parents=True, exist_ok=True)
    if plan is not None:
        from hal.plan import dumps

        plan_path = out / "plan.toml"
        plan_path.write_text(dumps(plan))
        if host == "scenario":
            sim_args = [*sim_args, "--plan", str(plan_path)]
    _start_partial(out)
    py = sys.executable
    bargs = bus_args(cfg)
    rt = ["--realtime"] if realtime else []
    host_argv = None
    if host == "external":
        sim_args = [*sim_args, "--host", "external"]
        host_cfg = config
        if host_cfg is None:  # the host needs a robot file for its limits: the defaults'
            host_cfg = out / "host.toml"
            host_cfg.write_text("# twip run: twip host's robot file (the [host] defaults)\n[host]\n")
        host_argv = [
            py,
            "-m",
            "tools.cli",
            "host",
            "--config",
            str(host_cfg),
            "--input",
            "plan",
            str(plan_path),
            "--clock",
            "wall" if realtime else "sync",
            "--no-view",
            "--json",
            *bargs,
        ]
        foreign_ids = (*foreign_ids, *_host_ids())
    sim_argv = [
        py,
        "-m",
        "sim_bus.main",
        *scenario_args(base),
        *rt,
        *bargs,
        *sim_args,
        "--idle-timeout",
        f"{SIM_IDLE_TIMEOUT_S:g}",
        "--max-wall",
        f"{timeout + 15:g}",
        # the counters also go to a file: they survive a twip run killed with SIGKILL (docs/record.md)
        "--report-file",
        str(out / "sim.report.json"),
    ]
    fw_argv = [
        *(fw_command or (py, "-m", "firmware_py.main")),
        "--controller",
        mode,
        "--ticks",
        str(ticks),
        "--rate",
        f"{rate:g}",
        *rt,
        *bargs,
        *fw_args,
        "--json",  # the status line on stdout (parse_status); the summary for a person without it
        "--report-file",
        str(out / "fw.report.json"),
    ]
    info: dict[str, Any] = {
        "scenario": sc.name,
        "controller": mode,
        "bus": bus_info(cfg),
        "realtime": realtime,
        "ticks": ticks,
        "out_dir": str(out),
        "argv": {"sim": sim_argv, "fw": fw_argv, **({"host": host_argv} if host_argv else {})},
        "errors": [],
    }
    errors: list[str] = info["errors"]
    t0 = time.monotonic()
    reports = (out / "sim.report.json", out / "fw.report.json")
    for f in reports:  # an earlier run's in a reused directory would end the recorder's wait at once
        f.unlink(missing_ok=True)
    logger = BusLogger(cfg, out, ignore_ids=ignore_ids, await_files=reports) if record else None
    if logger is not None:
        info["log"] = {k: str(v) for k, v in logger.paths.items()}
    procs = {}
    with logger or contextlib.nullcontext():  # up before any node sends; closed after the processes
        with ProcessGroup(grace_s=3.0, echo_stderr=echo_stderr) as pg:
            procs["sim"] = pg.start("sim", sim_argv)
            # the firmware's device wait starts when the simulator is up, not on a fixed clock
            ready_line = pg.wait_line("sim", '{"ready"', start_timeout)
            if ready_line is None:
                sim = procs["sim"]
                if sim.running():
                    why = f"twip-sim was not ready within {start_timeout:g} s (stopped)"
                else:
                    why = f"twip-sim exited with code {sim.returncode} before it was ready: " + (
                        _tail(sim.stderr, 3) or "(no stderr)"
                    )
                errors.append(why)
                info["stderr_tail"] = {"sim": _tail(sim.stderr)}
                _write_info(out, info)
                raise RunError(why, info)
            info["sim_ready_s"] = round(time.monotonic() - t0, 3)
            if is_serial(imu):
                port = (json.loads(ready_line).get("ready") or {}).get("imu_port")
                if not port:
                    raise RunError(f"twip-sim --imu {imu} gave no imu_port in its ready line", info)
                fw_argv = [*fw_argv, "--imu-port", port]
            if host_argv is not None:
                # twip host is up (its bus open, listening for Sync: its ready line) before the
                # firmware's first tick
                procs["host"] = pg.start("host", host_argv)
                if pg.wait_line("host", '{"ready"', start_timeout) is None:
                    host = procs["host"]
                    why = f"twip host was not ready within {start_timeout:g} s (stopped)"
                    if not host.running():
                        tail = _tail(host.stderr, 3) or "(no stderr)"
                        why = f"twip host exited with code {host.returncode}: {tail}"
                    errors.append(why)
                    _write_info(out, info)
                    raise RunError(why, info)
            procs["fw"] = pg.start("fw", fw_argv)
            try:
                pg.wait("fw", timeout)
            except ProcTimeout:
                errors.append(f"twip-fw did not finish within --timeout {timeout:g} s (stopped)")
            if not pg.wait("sim", SIM_IDLE_TIMEOUT_S + 5.0, raise_on_timeout=False):
                errors.append("twip-sim did not exit after the firmware ended (stopped)")
            if host_argv is not None and not pg.wait("host", 5.0, raise_on_timeout=False):
                pass  # a host whose plan outlasts the firmware's ticks is stopped here (SIGTERM)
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
    if status is None:  # stdout lost (a killed pipe) or a firmware without --json: its report file
        try:
            status = parse_status((out / "fw.report.json").read_text())
        except OSError:
            pass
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
            what = {"fw": "twip-fw", "sim": "twip-sim", "host": "twip host"}[n]
            errors.append(f"{what} exited with code {rc}: {_tail(p.stderr, 3) or '(no stderr)'}")
    if fw.returncode == 0 and status is None:
        errors.append("twip-fw printed no status line")
    info["stderr_tail"] = {n: _tail(p.stderr) for n, p in procs.items()}
    if logger is None:
        _write_info(out, info)
        return None, info
    rec = None
    try:
        rec = record_from_log(logger.paths["candump"], sc, drives=drives)
    except Exception as e:  # noqa: BLE001 - an unreadable log is a failed run
        errors.append(f"cannot read the bus log {logger.paths['candump']}: {e}")
    if rec is not None:
        info["missing"] = {k: v for k, v in getattr(rec, "missing", {}).items() if v}
        if 0 < rec.n < done:
            info["missing"]["ticks"] = done - rec.n
    if "host" in procs:
        info["host"] = last_json(procs["host"].stdout, "host")  # frames sent (DriveCmd + heartbeat)
        # lockstep: the answers that waited for its DriveCmd, and the waits that timed out
        info["host_gate"] = (last_json(procs["sim"].stdout, "sim") or {}).get("host_gate")
    # the record against the nodes' own transmit counters (and the ticks, without faults)
    faults = "--fault" in sim_args
    comp = check_record(logger, procs, rec, faults=faults, foreign_ids=foreign_ids)
    if host_argv is not None and "DriveCmd" in comp.tick_gaps:
        # an external host's DriveCmd runs on its own clock, not in the simulator's answer (in
        # lockstep the simulator waits for it on the grid, unless the host stalled past the gate's
        # timeout, info["host_gate"]): a late cycle is its jitter, not a lost frame.
        # Its frames are counted as foreign (the record's check covers twip-sim's and twip-fw's
        # counters); the gaps are kept in the info, and the host's own count (info["host"])
        info["host_drive_gaps"] = comp.tick_gaps.pop("DriveCmd")
        bad = bool(comp.lost or comp.extra or comp.kernel_drops or comp.tick_gaps)
        comp.complete = False if bad else (None if comp.unverified else True)
    if rec is not None and not faults and 0 < rec.n < done:
        comp.tick_gaps["ticks"] = done - rec.n
        comp.complete = False
    info["record"] = comp.as_dict()
    if not comp.complete:
        errors.append(comp.message() + _drop_hint(comp, info.get("recorder") or {}))
    elif rec is not None and rec.n == 0:
        errors.append(f"the bus log holds no tick ({logger.frames} frames)")
    _write_info(out, info)
    if rec is None or rec.n == 0 or not comp.complete:
        # no metrics from a record that is missing or may be incomplete (docs/record.md)
        raise RunError("; ".join(errors), info)
    return rec, info


def _host_ids() -> tuple:
    """The IDs twip host sends (DriveCmd, Heartbeat_HOST): foreign to the record's node counters."""
    from hal.dbc import default_database

    db = default_database()
    return tuple(db.get_message_by_name(n).frame_id for n in ("DriveCmd", "Heartbeat_HOST"))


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
