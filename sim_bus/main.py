"""``twip-sim``: the plant simulator on a CAN bus (simulated motor drivers, IMU, scenario HOST node
and truth frames), answering the firmware's Sync per ``docs/bus-protocol.md``.

Exit codes: 0 normal end (Heartbeat_FW State 4, idle timeout, --max-wall, SIGTERM); 2 usage
error, unknown scenario or bus that cannot be opened; 130 SIGINT; 1 unexpected error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import time

from hal.bus import BusConfig, BusOpenError, open_node_bus
from hal.imus import IMU_PROFILES
from hal.reportfile import write_report_file

from . import kernel
from .config import DRIVE_STARTS
from .devices import SIM_TX_NAMES, make_codecs
from .faults import FAULT_HELP, parse_fault  # fault injection hook
from .scenarios import BUILDERS, CONTACT_BUILDERS, ScenarioError, build
from .server import SimServer
from .world import WORLDS

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_SIGINT = 130


def _channel(text: str | None):
    """python-can channel: digits become an int (kvaser/pcan style), anything else stays text."""
    if text is None:
        return None
    return int(text) if text.isdigit() else text


def _positive(kind):
    def parse(text: str):
        v = kind(text)
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return v

    return parse


def _range(kind, lo, hi):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo:g}..{hi:g}, got {text}")
        return v

    return parse


def _fault(text: str):  # fault injection hook: --fault SPEC
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _soak_s(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0.0 < v <= 1e7:
        raise argparse.ArgumentTypeError(f"must be a simulated time in s in (0, 1e7], got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="twip-sim",
        description="TWIP plant simulator on a CAN bus: plays the motor drivers DRV_R/DRV_L, the IMU, "
        "the HOST (scenario drive commands) and SIM (truth frames), answering each "
        "Sync of the firmware (docs/bus-protocol.md).",
        epilog="Scenarios: " + ", ".join(BUILDERS) + "; with --world mujoco also " + ", ".join(CONTACT_BUILDERS) + ". "
        "Bus: flags beat python-can's own configuration (CAN_INTERFACE, CAN_CHANNEL, "
        "CAN_BITRATE, CAN_CONFIG env, ~/can.conf, ...); with none of them, socketcan vcan0 if "
        "it is up, else udp_multicast kept on this host. "
        "Exit: 0 normal end (Heartbeat_FW State 4, idle timeout, --max-wall, SIGTERM), "
        "2 usage/unknown scenario/bus error, 130 SIGINT, 1 unexpected error. "
        "A summary line goes to stderr at exit. " + FAULT_HELP,  # fault injection hook
    )
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name (listed below)")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="robot file (TOML, docs/robot-file.md; twip-fw reads the same file): simulate that robot "
        "([robot], with [sim] for what the firmware's model does not know), its drives, IMU and bus; "
        "options given here beat the file's values",
    )
    g = p.add_argument_group("scenario overrides (default: the scenario's own values)")
    g.add_argument("--slope", type=float, metavar="DEG", help="ramp slope [deg], within +-30")
    g.add_argument("--speed", type=float, metavar="MPS", help="driving speed [m/s], within +-3")
    g.add_argument("--payload", type=float, metavar="KG", help="payload mass [kg], 0..20")
    g.add_argument("--no-friction", action="store_true", help="disable axle friction and rolling resistance")
    g.add_argument("--seed", type=int, metavar="N", help="sensor noise seed (integer)")
    g.add_argument(
        "--plan",
        metavar="FILE",
        help="a plan file (hal.plan): the HOST sends its commands instead of the scenario's, and the run "
        "lasts the plan's duration (sim_bus.scenarios.with_plan)",
    )
    s = p.add_argument_group("simulation")
    s.add_argument(
        "--world",
        choices=WORLDS,
        default="analytic",
        help="the physics: analytic (the plant of docs/model.md, default) or mujoco (a MuJoCo multibody with "
        "wheel contact, friction patches, kerbs, rough ground: docs/worlds.md; needs the mujoco package, "
        "the sim extra)",
    )
    s.add_argument(
        "--realtime",
        action="store_true",
        help="physics on the wall clock (devices sample on Sync); default: lockstep, "
        "one Sync_PeriodUs of physics per new Sync tick",
    )
    s.add_argument(
        "--lockstep-jitter",
        metavar="SPEC",
        help="lockstep with real time's timing drawn: SEED[,scale=S][,latency_us=L][,loss=P] "
        "(hal/jitter.py; give twip-fw the same SPEC): the devices sample when the firmware's Sync "
        "would have left in real time, torques act after the drawn latency, feedback is lost at the "
        "measured rate",
    )
    s.add_argument(
        "--physics-rate",
        type=_positive(float),
        default=2000.0,
        metavar="HZ",
        help="RK4 substep rate of the plant [Hz] (default 2000)",
    )
    s.add_argument(
        "--watchdog-ms",
        type=_positive(float),
        default=100.0,
        metavar="MS",
        help="motor drivers' command watchdog [ms of wall time] (default 100)",
    )
    s.add_argument(
        "--idle-timeout",
        type=_positive(float),
        default=2.0,
        metavar="S",
        help="exit after this many seconds without Sync once ticking has started (default 2.0)",
    )
    s.add_argument(
        "--lockstep-poll-us",
        type=_range(float, 0.0, 1e6),
        default=0.0,
        metavar="US",
        help="lockstep: busy-poll the bus this many microseconds before blocking while waiting "
        "for the firmware's commands (default 0: block at once); saves an idle CPU's "
        "wake-up latency per tick at the price of a busy core",
    )
    s.add_argument(
        "--cpu",
        type=_range(int, 0, 4095),
        default=None,
        metavar="N",
        help="pin the process to CPU N (lockstep: with --lockstep-poll-us give the firmware "
        "another CPU; blocking, the same CPU is faster, see docs/bus-protocol.md)",
    )
    s.add_argument(
        "--max-wall",
        type=_positive(float),
        default=None,
        metavar="S",
        help="exit after this many seconds of wall time (default: no limit)",
    )
    s.add_argument(
        "--wheels-up",
        action="store_true",
        help="the robot on a stand, wheels off the ground (for twip bringup): the body is held, each wheel "
        "spins freely; the operator tilts the body (--tilt-at) and turns each wheel by hand (--turn-at)",
    )
    s.add_argument(
        "--tilt-at",
        type=_range(float, 0.0, 1e6),
        default=4.0,
        metavar="S",
        help="--wheels-up: sim time the operator tilts the body forward to 0.25 rad (over 1 s, held 2 s, "
        "back over 1 s) (default 4.0)",
    )
    s.add_argument(
        "--turn-at",
        type=_range(float, 0.0, 1e6),
        default=None,
        metavar="S",
        help="--wheels-up: sim time the operator turns the right wheel forward a quarter turn by hand "
        "(0.5 s), the left 2 s later (default: 1 s after the tilt is over, 9.0 with --tilt-at 4)",
    )
    h = p.add_argument_group("host (DriveCmd)")
    h.add_argument(
        "--host",
        choices=("scenario", "external"),
        default="scenario",
        help="who sends DriveCmd and Heartbeat_HOST: scenario (default: the scenario's commander) or "
        "external (another program on the bus: twip host; the scenario's payload events still apply; "
        "in lockstep each answer on its 20 ms DriveCmd grid waits up to 0.5 s for its DriveCmd: "
        "twip host --clock sync, docs/bus-protocol.md)",
    )
    # --- fault injection hook ---
    p.add_argument_group("fault injection").add_argument(
        "--fault",
        type=_fault,
        action="append",
        default=None,
        metavar="SPEC",
        help="inject a fault, KIND[:key=value,...] (repeatable; kinds and keys below)",
    )
    p.add_argument(
        "--soak-s",
        type=_soak_s,
        default=None,
        metavar="S",
        help="soak (twip soak, sim_bus/soak.py): the climb and the standstill back to back, each with "
        "one random fault injected and cleared and a host reset after each FAULT, until the firmware "
        "stops; S is the soak's planned simulated length in s (the firmware's --ticks ends it); the "
        "SCENARIO argument and --fault are not used",
    )
    p.add_argument(
        "--report-file",
        metavar="PATH",
        help='also write the final {"sim": ...} report line (counters, frames sent per ID) to PATH, before '
        "stdout: it survives a parent that was killed (twip run passes the run directory's sim.report.json)",
    )
    p.add_argument(
        "--soak-seed", type=int, default=0, metavar="N", help="the soak's seed: scenarios' noise and faults (default 0)"
    )
    # --- end fault injection hook ---
    b = p.add_argument_group("bus (python-can)")
    b.add_argument(
        "--interface",
        metavar="NAME",
        help="python-can interface: socketcan, udp_multicast, virtual, slcan, ... "
        "(udp_multicast from this flag is kept on this host: hop_limit 0)",
    )
    b.add_argument(
        "--channel", metavar="CH", help="channel: can0, vcan0, a udp_multicast group address, /dev/ttyACM0@115200, ..."
    )
    b.add_argument("--port", type=int, metavar="PORT", help="udp_multicast UDP port")
    b.add_argument("--bitrate", type=int, metavar="BPS", help="CAN bitrate [bit/s]")
    from hal.drives import add_drive_args

    add_drive_args(p)
    im = p.add_argument_group("IMU")
    im.add_argument(
        "--imu",
        choices=IMU_PROFILES,
        help="IMU profile (default twip: ImuMotion on CAN); witmotion / bno08x-rvc: the sensor's serial "
        "bytes on a pseudo-terminal, whose path the ready line gives (imu_port) for twip-fw --imu-port",
    )
    im.add_argument(
        "--imu-rate",
        type=_positive(float),
        metavar="HZ",
        help="the serial IMU's output rate (default: witmotion 200, bno08x-rvc 100, as configured on the sensor)",
    )
    im.add_argument(
        "--imu-mount",
        metavar="ROLL,PITCH",
        help="how the emulated serial IMU is mounted (as twip-fw --imu-mount; default x+,y+)",
    )
    o = p.add_argument_group("emulated ODrive (--drives odrive-0.5; the drive's own configuration)")
    o.add_argument(
        "--odrive-encoder-ms",
        type=_positive(float),
        metavar="MS",
        help="axis.config.can.encoder_rate_ms: Get_Encoder_Estimates period (default 2: the 500 Hz "
        "control period; ODrive's own default is 10)",
    )
    o.add_argument(
        "--odrive-heartbeat-ms",
        type=_positive(float),
        metavar="MS",
        help="axis.config.can.heartbeat_rate_ms (default 100, ODrive's)",
    )
    o.add_argument(
        "--odrive-no-watchdog",
        action="store_true",
        help="axis.config.enable_watchdog = False (ODrive's default; the profile's docs say to enable "
        "it): the axis keeps its last torque when commands stop. Otherwise watchdog_timeout is --watchdog-ms",
    )
    e = p.add_argument_group("emulated drives' start (ODrive and CubeMars)")
    e.add_argument(
        "--drive-start",
        choices=DRIVE_STARTS,
        help="the state the emulated drives start in, as a crash or another tool leaves them: idle "
        "(power-up, default), armed (closed loop / motor mode holding --drive-start-torque), velocity "
        "(ODrive: closed loop in VELOCITY_CONTROL; CubeMars: motor mode with Kd damping), error (an "
        "axis error or error code). The robot file's [sim] drive_start",
    )
    e.add_argument(
        "--drive-start-torque",
        type=float,
        metavar="NM",
        help="with --drive-start armed: the wheel torque the drives hold from the start (default 0)",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="log to stderr (-v info, -vv debug)")
    return p


def bus_config(args: argparse.Namespace) -> BusConfig:
    extra = {}
    if args.port is not None:
        extra["port"] = args.port
    if args.interface == "udp_multicast":
        extra["hop_limit"] = 0
    return BusConfig(args.interface, _channel(args.channel), args.bitrate, extra)


def stand_script(args):
    """--wheels-up: the operator's script (sim_bus.stand.StandScript), else None."""
    if not args.wheels_up:
        return None
    from .stand import StandScript

    return StandScript(tilt_at_s=args.tilt_at, turn_at_s=args.turn_at)


def print_report(stats, bus, report_file: str | None = None) -> None:
    """One JSON line on stdout, ``{"sim": {...}}``: the run's counters and the frames sent per ID
    (``tx_frames``), which ``twip run`` checks the bus record against (docs/record.md); also
    written to ``report_file`` first (a parent killed with SIGKILL takes the stdout pipe with it)."""
    rep = {k: stats.as_dict()[k] for k in ("exit_reason", "ticks", "frames_sent", "tx_errors", "frames_received")}
    d = stats.as_dict()
    if d["rx_stamped"] or d["rx_unstamped"]:  # real time: the frames' event times (receive timestamps)
        n = d["rx_stamped"]
        rep["rx_timestamps"] = {
            "stamped": n,
            "unstamped": d["rx_unstamped"],
            "handling_delay_mean_us": round(d["rx_delay_sum_us"] / n, 1) if n else None,
            "handling_delay_max_us": round(d["rx_delay_max_us"], 1),
        }
    if d["host_gated"] or d["host_gate_timeouts"]:  # lockstep, --host external (sim_bus/server.py)
        rep["host_gate"] = {"waited": d["host_gated"], "timed_out": d["host_gate_timeouts"]}
    rep["cpu_s"] = round(time.process_time(), 3)  # this process's CPU time (user + system), in s
    rep["tx_frames"] = bus.tx_report()
    line = json.dumps({"sim": rep})
    if report_file:
        write_report_file(report_file, line)
    print(line, flush=True)


def file_defaults(rf) -> dict:
    """Option dest -> value for what the robot file ``rf`` sets (the flags beat them)."""
    from .config import imu_mount

    out = {k: getattr(rf.bus, k) for k in ("interface", "channel", "bitrate", "port") if getattr(rf.bus, k) is not None}
    out["imu"] = rf.imu.profile
    if rf.imu.rate_hz is not None:
        out["imu_rate"] = rf.imu.rate_hz
    mount = imu_mount(rf)
    if mount is not None:
        out["imu_mount"] = mount
    for key, dest in (("encoder_rate_ms", "odrive_encoder_ms"), ("heartbeat_rate_ms", "odrive_heartbeat_ms")):
        if key in rf.drive_options:
            out[dest] = float(rf.drive_options[key])
    return out


def drive_start_options(args, rf, profile: str) -> dict:
    """The emulated drives' start state: --drive-start / --drive-start-torque, else [sim]'s."""
    from .config import drive_start

    out = drive_start(rf) if rf is not None else {}
    if args.drive_start is not None:
        out = {"start": args.drive_start}
    if args.drive_start_torque is not None:
        if out.get("start") != "armed":
            raise ValueError("--drive-start-torque: only with --drive-start armed")
        out["start_torque_nm"] = args.drive_start_torque
    from .drives import sim_profile

    if out and not sim_profile(profile).has_start_state:
        raise ValueError("--drive-start: only for drives with a state of their own (--drives odrive-*, cubemars-mit)")
    return out


def emulated_drive_options(args, rf) -> dict:
    """The emulated drives' options beyond the ODrive's: ``ak_model`` from ``[sim] drive_model``
    (the motor the robot really has), when the file names one and --drive-model does not override."""
    from .config import drive_model

    if rf is None or args.drive_model is not None:
        return {}
    model = drive_model(rf)
    return {} if model is None else {"ak_model": model}


def parse_args(argv=None):
    """(args, robot file or None, true plant parameters or None); raises RobotFileError."""
    parser = build_parser()
    args = parser.parse_args(argv)
    rf = plant = None
    if args.config:
        from hal.robotfile import load

        from .config import plant_params

        rf = load(args.config)
        plant = plant_params(rf)
        given = args  # what the command line itself says
        parser.set_defaults(**file_defaults(rf))
        args = parser.parse_args(argv)
        if given.interface is not None and given.interface != rf.bus.interface:
            # another transport than the file's (a simulator's udp_multicast instead of the robot's
            # socketcan can0): the file's channel and port belong to its own interface
            args.channel, args.port = given.channel, given.port
    for k, v in (("imu", "twip"), ("odrive_encoder_ms", 2.0), ("odrive_heartbeat_ms", 100.0)):
        if getattr(args, k) is None:
            setattr(args, k, v)
    return args, rf, plant


def main(argv: list[str] | None = None) -> int:
    from hal.robotfile import RobotFileError

    try:
        args, rf, plant = parse_args(argv)
    except RobotFileError as exc:
        print(f"twip-sim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="twip-sim: %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    log = logging.getLogger("twip.sim")
    try:
        sc = build(
            args.scenario,
            slope_deg=args.slope,
            speed_mps=args.speed,
            payload_kg=args.payload,
            friction=False if args.no_friction else None,
            seed=args.seed,
        )
    except ScenarioError as exc:
        print(f"twip-sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.plan:
        from hal.plan import PlanError
        from hal.plan import load as load_plan

        from .scenarios import with_plan

        try:
            sc = with_plan(sc, load_plan(args.plan))
        except PlanError as exc:
            print(f"twip-sim: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.world == "mujoco" and not args.wheels_up:
        from .mujoco_world import mujoco_available

        ok, why = mujoco_available()
        if not ok:
            print(f"twip-sim: error: --world mujoco: {why}", file=sys.stderr)
            return EXIT_USAGE
    elif sc.needs_contact:
        print(
            f"twip-sim: error: scenario {sc.name!r} has contact ground (ice, kerbs, rough): give --world mujoco",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError, AttributeError) as exc:
            print(f"twip-sim: warning: --cpu {args.cpu}: not applied ({exc})", file=sys.stderr)
    codecs = make_codecs()
    from hal.drives import check_ids, configs_from_args, configs_with_file

    try:
        # with --config, --drive-model alone changes only the model: the motor the simulator
        # emulates (the firmware keeps the file's), to test a file that names the wrong one
        drives = configs_from_args(args) if rf is None else configs_with_file(rf.drives, args)
        check_ids(drives, codecs)
        start_options = drive_start_options(args, rf, drives[0].profile)
        if args.imu_mount:
            from hal.serial_imu import parse_mounting

            parse_mounting(args.imu_mount)
    except ValueError as exc:
        print(f"twip-sim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    jitter = None
    if args.lockstep_jitter:
        from hal.jitter import parse_jitter

        try:
            if args.realtime:
                raise ValueError("--lockstep-jitter: lockstep only (leave out --realtime)")
            jitter = parse_jitter(args.lockstep_jitter)
        except ValueError as exc:
            print(f"twip-sim: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    odrive_options = {
        "encoder_rate_ms": args.odrive_encoder_ms,
        "heartbeat_rate_ms": args.odrive_heartbeat_ms,
        **({"watchdog_timeout_s": 0.0} if args.odrive_no_watchdog else {}),
        **emulated_drive_options(args, rf),
        **start_options,
    }
    # --host external: DriveCmd and Heartbeat_HOST are twip host's (read, for the lockstep gate)
    host_names = ("DriveCmd", "Heartbeat_HOST") if args.host == "external" else ()
    tx_ids = [codecs[n].frame_id for n in SIM_TX_NAMES if n not in host_names]
    try:
        bus = open_node_bus(bus_config(args), tx_ids)
    except BusOpenError as exc:
        print(f"twip-sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    got: list[int] = []
    with bus:
        log.info(
            "scenario %s on %s (%s; plant kernel %s)",
            sc.name,
            bus.channel_info,
            "real time" if args.realtime else "lockstep",
            kernel.JIT_STATUS,
        )
        for spec in args.fault or ():  # fault injection hook
            log.info("fault: %s", spec)
        server_kw = dict(
            realtime=args.realtime,
            watchdog_s=args.watchdog_ms * 1e-3,
            idle_timeout_s=args.idle_timeout,
            physics_rate_hz=args.physics_rate,
            log=log,
            max_wall_s=args.max_wall,
            lockstep_poll_s=args.lockstep_poll_us * 1e-6,
            faults=args.fault,  # fault injection hook
            drives=drives,
            odrive_options=odrive_options,
            imu_profile=args.imu,
            imu_rate_hz=args.imu_rate,
            imu_mount=args.imu_mount,
            plant_params=plant,
            jitter=jitter,
            enable_edge=rf is not None and rf.enable_edge,
            wheels_up=args.wheels_up,
            stand_script=stand_script(args),
            world=args.world,
            host_external=args.host == "external",
        )
        if args.soak_s is not None:
            from .soak import Soak

            server_kw.pop("faults")
            server = Soak(bus, args.soak_s, args.soak_seed, server_kw, log=log)
        else:
            server = SimServer(sc, bus, **server_kw)

        def on_signal(signum, _frame):
            got.append(signum)
            server.request_stop(signal.Signals(signum).name)

        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        # ready: bus open, plant loaded (a first numba compile is over); the devices' heartbeats
        # start now. Whoever starts the firmware may wait for this line instead of a fixed time.
        delay = float(os.environ.get("TWIP_SIM_START_DELAY_S") or 0.0)  # test hook: a slow start
        if delay > 0.0:
            time.sleep(delay)
        ready = {"channel": bus.channel_info, "plant_kernel": kernel.JIT_STATUS, "pid": os.getpid()}
        if server.serial_imu is not None:
            ready["imu_port"] = server.serial_imu.port.slave_path
        print(json.dumps({"ready": ready}), flush=True)
        # the handlers stay until the report is out: PR_SET_PDEATHSIG can send SIGTERM twice when
        # twip run is killed (tools/procs.py), and a default handler put back after the first one
        # killed the simulator between its report's temporary file and the rename (1 kill in 5)
        try:
            try:
                stats = server.run()
            except Exception as exc:  # noqa: BLE001 - report in one line, State 4 already sent
                print_report(server.stats, bus, args.report_file)
                log.debug("run failed", exc_info=True)
                print(f"twip-sim: error: {type(exc).__name__}: {exc}", file=sys.stderr)
                print(server.stats.summary(), file=sys.stderr)
                return EXIT_ERROR
            print_report(stats, bus, args.report_file)  # first: the report file before a broken stderr can stop us
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
    print(stats.summary(), file=sys.stderr)
    if args.soak_s is not None:
        print(json.dumps({"soak": server.summary()}), flush=True)
    if got and got[0] == signal.SIGINT:
        return EXIT_SIGINT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
