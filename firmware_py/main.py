"""``twip-fw``: the firmware process. Talks over CAN to two motor drivers and an IMU.

Exit codes: 0 the run ended (ticks done or SIGTERM), 1 the loop ended in FAULT or the devices
never appeared, 2 bad configuration or a bus that cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from dataclasses import replace

from hal.imus import IMU_PROFILES
from hal.reportfile import write_report_file

from .controller import Controller
from .params import MODES, OBSERVERS, ControllerParams, ParamError, RobotParams, SafetyParams


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="twip-fw",
        description="TWIP balancing firmware: a fixed-rate control loop over CAN (frames in dbc/twip.dbc). "
        "Sends SYNC, collects the tick's motor feedback and IMU frames, runs the controller, "
        "sends the torque commands; status and telemetry every --status-every ticks.",
        epilog="Bus options follow python-can: without --interface/--channel, CAN_INTERFACE / CAN_CHANNEL / "
        "CAN_BITRATE and python-can's config files (~/.canrc, can.ini) apply; with none of them, "
        "socketcan vcan0 where it exists, else udp_multicast on loopback.",
    )
    b = p.add_argument_group("bus")
    b.add_argument("--interface", help="python-can interface: socketcan, udp_multicast, virtual, slcan, ...")
    b.add_argument(
        "--channel", help="channel: can0 / vcan0 (socketcan), a multicast group (udp_multicast), a serial port (slcan)"
    )
    b.add_argument("--port", type=int, help="UDP port (udp_multicast only)")
    b.add_argument("--bitrate", type=int, help="bit rate in bit/s (hardware interfaces)")
    c = p.add_argument_group("controller")
    c.add_argument(
        "--controller",
        choices=MODES,
        help="compensation mode: pid, ndob (conventional, Eq. 6) or ndob-pitchref (proposed; default)",
    )
    c.add_argument("--observer", choices=OBSERVERS, help="disturbance observer form (default: aux)")
    c.add_argument("--dbc", metavar="FILE", help="the CAN database (default: the package's dbc/twip.dbc)")
    c.add_argument(
        "--config",
        metavar="FILE",
        help="robot file (TOML, docs/robot-file.md): the robot, controller, safety, bus, drives, IMU, host "
        "and loop in one file (examples/*.toml); options given here beat the file's values",
    )
    t = p.add_argument_group("loop")
    t.add_argument("--rate", type=float, help="control rate in Hz (default 500)")
    t.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        help="wall-clock deadlines (a robot); --no-realtime: lockstep with the simulator (default)",
    )
    t.add_argument(
        "--lockstep-jitter",
        metavar="SPEC",
        help="lockstep with real time's timing drawn: SEED[,scale=S][,latency_us=L][,loss=P] (hal/jitter.py; "
        "give twip-sim the same SPEC): each Sync leaves late by a drawn lateness, the devices sample then",
    )
    t.add_argument(
        "--fixed-dt",
        action="store_true",
        help="difference the wheel angles over the nominal period, not over the samples' own spacing "
        "(real time: the Sync send times); the behaviour before the fix, for comparison",
    )
    t.add_argument("--ticks", type=int, default=0, help="stop after N ticks (default 0: run until SIGTERM)")
    t.add_argument(
        "--json",
        action="store_true",
        help='print the final status as one JSON line {"status": ...} on stdout (every counter; what twip '
        "run, twip compare and twip soak read) instead of the summary for a person; the one-line summary "
        "then goes to stderr",
    )
    t.add_argument(
        "--report-file",
        metavar="PATH",
        help='also write the final {"status": ...} line (counters, frames sent per ID) to PATH, before '
        "stdout: it survives a parent that was killed (twip run passes the run directory's fw.report.json)",
    )
    t.add_argument(
        "--mem-report-ticks",
        type=int,
        default=0,
        metavar="N",
        help='every N ticks, between two ticks, print one JSON line {"mem": {tick, rss_kb, heap_blocks, '
        "gc_counts}} on stdout: the process's resident memory and Python heap blocks over a long run "
        "(twip soak; default 0: never)",
    )
    t.add_argument("--status-every", type=int, help="status and telemetry every N ticks (default 5)")
    t.add_argument(
        "--bus-limit",
        type=float,
        help="refuse to start when the configuration's worst-case CAN load (twip busload) exceeds "
        "this fraction of the bit rate (--bitrate, else 1 Mbit/s) (default 0.6; 0: no check, "
        "for a transport without a CAN bit rate such as udp_multicast)",
    )
    t.add_argument(
        "--lockstep-timeout",
        type=float,
        help="lockstep: seconds to wait for a tick's answer before counting it missing (default 1.0; "
        "a simulator whose heartbeats stop is a fault after the heartbeat timeout, 0.35 s)",
    )
    t.add_argument(
        "--lockstep-poll-us",
        type=float,
        default=0.0,
        metavar="US",
        help="lockstep: busy-poll the bus this many microseconds before blocking while waiting "
        "for the simulator's answer (default 0: block at once). Saves the wake-up "
        "latency of an idle CPU (about 80 us per tick on a VM without guest halt polling) "
        "at the price of a busy core; use it only with a core to spare",
    )
    t.add_argument(
        "--device-timeout",
        type=float,
        help="seconds to wait for the devices' heartbeats at start-up (default 10)",
    )
    t.add_argument(
        "--max-missed",
        type=int,
        help="consecutive ticks a device's feedback may be missing (last torques held) before FAULT (default 5)",
    )
    t.add_argument(
        "--param-transfer",
        choices=("bumpless", "plain", "reset"),
        default="bumpless",
        help="how a proportional gain set over the bus (live tuning, docs/tune.md) enters a loop with an "
        "integrator: bumpless (default: the integrator absorbs the step), plain (the gain alone changes), "
        "reset (the integrators restart at zero, as after a firmware restart: for measuring against)",
    )
    r = p.add_argument_group("real-time options (each degrades to a warning where not permitted)")
    r.add_argument("--rt-priority", type=int, metavar="N", help="SCHED_FIFO priority 1..99")
    r.add_argument("--cpu", type=int, metavar="N", help="pin the process to CPU N")
    r.add_argument("--gc-freeze", action="store_true", help="gc.freeze() after start-up")
    r.add_argument("--gc-disable", action="store_true", help="no automatic garbage collection in the loop")
    r.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall)")
    r.add_argument(
        "--spin-us",
        type=float,
        metavar="US",
        help="sleep until US microseconds before each deadline, then spin (default 0: sleep only)",
    )
    r.add_argument(
        "--cpu-dma-latency-us",
        type=int,
        metavar="US",
        help="hold a PM QoS request on /dev/cpu_dma_latency while running: idle CPUs use no "
        "sleep state slower than US to wake (0: they poll; wake-ups take microseconds, "
        "idle cores stay busy). Needs root. Default: no request",
    )
    from hal.drives import add_drive_args

    add_drive_args(p)
    i = p.add_argument_group("IMU")
    i.add_argument(
        "--imu",
        choices=IMU_PROFILES,
        help="IMU profile (default twip: ImuMotion on CAN); witmotion (WT901 family) and bno08x-rvc "
        "(BNO08x UART-RVC) read a serial line (--imu-port), docs/devices/serial-imu.md",
    )
    i.add_argument("--imu-port", metavar="PATH", help="serial device of a serial IMU (e.g. /dev/ttyUSB0)")
    i.add_argument("--imu-baud", type=int, metavar="BPS", help="its baud rate (default: the profile's)")
    i.add_argument(
        "--imu-mount",
        metavar="ROLL,PITCH",
        help="the sensor axis and sign of body roll and pitch, sensor z up (default x+,y+: sensor x "
        "forward, y left; y+,x- for a sensor turned 90 deg about z)",
    )
    i.add_argument(
        "--imu-rate",
        type=float,
        metavar="HZ",
        help="its output rate (default: witmotion 200, bno08x-rvc 100): a sample is the tick's for 2.5 periods",
    )
    return p


#: the built-in defaults of the options a robot file may set (the parser's None means "not given")
DEFAULTS = {
    "controller": "ndob-pitchref",
    "rate": 500.0,
    "realtime": False,
    "status_every": 5,
    "bus_limit": 0.6,
    "lockstep_timeout": 1.0,
    "device_timeout": 10.0,
    "rt_priority": 0,
    "cpu": -1,
    "spin_us": 0.0,
    "cpu_dma_latency_us": -1,
    "imu": "twip",
}
#: robot file (table, key) -> option dest
FILE_OPTIONS = {
    ("controller", "mode"): "controller",
    ("controller", "observer"): "observer",
    ("controller", "rate_hz"): "rate",
    ("loop", "realtime"): "realtime",
    ("loop", "status_every"): "status_every",
    ("loop", "rt_priority"): "rt_priority",
    ("loop", "cpu"): "cpu",
    ("loop", "mlock"): "mlock",
    ("loop", "gc_freeze"): "gc_freeze",
    ("loop", "gc_disable"): "gc_disable",
    ("loop", "spin_us"): "spin_us",
    ("loop", "cpu_dma_latency_us"): "cpu_dma_latency_us",
    ("loop", "device_timeout_s"): "device_timeout",
    ("loop", "lockstep_timeout_s"): "lockstep_timeout",
}


def file_defaults(rf) -> dict:
    """Option dest -> value, for every option the robot file ``rf`` sets."""
    out = {}
    for (table, key), dest in FILE_OPTIONS.items():
        t = getattr(rf, table)
        if key in t:
            out[dest] = t[key]
    for k in ("interface", "channel", "bitrate", "port", "bus_limit"):
        if getattr(rf.bus, k) is not None:
            out[k] = getattr(rf.bus, k)
    imu = rf.imu
    out["imu"] = imu.profile
    for k, dest in (("port", "imu_port"), ("baud", "imu_baud"), ("rate_hz", "imu_rate"), ("mount", "imu_mount")):
        if getattr(imu, k) is not None:
            out[dest] = getattr(imu, k)
    return out


def parse_args(argv=None):
    """(args, robot file or None): a robot file's values become the options' defaults, so a flag
    given on the command line beats the file. :raises hal.robotfile.RobotFileError: a bad file."""
    parser = build_parser()
    args = parser.parse_args(argv)
    rf = None
    if args.config:
        from hal.robotfile import load

        rf = load(args.config)
        given = args  # what the command line itself says
        parser.set_defaults(**file_defaults(rf))
        args = parser.parse_args(argv)
        if given.interface is not None and given.interface != rf.bus.interface:
            # another transport than the file's (a simulator's udp_multicast instead of the robot's
            # socketcan can0): the file's channel and port belong to its own interface
            args.channel, args.port = given.channel, given.port
    for k, v in DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    return args, rf


def load_params(args, rf=None):
    """(ControllerParams, RobotParams, SafetyParams) from the robot file and the flags."""
    if rf is not None:
        from .config import firmware_config

        fc = firmware_config(rf, mode=args.controller, rate_hz=args.rate, observer=args.observer)
        params, robot, safety = fc.controller, fc.robot, fc.safety
    else:
        over = {"mode": args.controller, "rate_hz": args.rate}
        if args.observer:
            over["observer"] = args.observer
        params, robot, safety = ControllerParams(**over), RobotParams(), SafetyParams()
    if args.max_missed is not None:
        safety = replace(safety, max_missed_ticks=args.max_missed)
    return params, robot, safety


def main(argv=None) -> int:
    from hal.robotfile import RobotFileError

    try:
        args, rf = parse_args(argv)
    except RobotFileError as e:
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    from hal.bus import BusOpenError, open_node_bus
    from hal.dbc import DbcError

    from .rt import RtOptions

    try:
        params, robot, safety = load_params(args, rf)
        rt_opts = RtOptions(
            args.rt_priority,
            args.cpu,
            args.gc_freeze,
            args.gc_disable,
            args.mlock,
            args.spin_us,
            args.cpu_dma_latency_us,
        )
        jitter = None
        if args.lockstep_jitter:
            from hal.jitter import parse_jitter

            if args.realtime:
                raise ValueError("--lockstep-jitter: lockstep only (leave out --realtime)")
            jitter = parse_jitter(args.lockstep_jitter)
        if not 0.0 <= args.lockstep_poll_us <= 1e6:
            raise ValueError(f"--lockstep-poll-us must be in 0..1000000, got {args.lockstep_poll_us:g}")
    except (ParamError, TypeError, ValueError) as e:  # RobotFileError is a ValueError
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    try:
        from hal.codec import CodecSet

        codecs = CodecSet.from_dbc(args.dbc) if args.dbc else CodecSet.from_dbc()
    except DbcError as e:
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    from hal.busload import BusBudgetError, check_budget
    from hal.drives import bus_database, configs_from_args, configs_with_file, default_bitrate

    try:
        if rf is not None:  # the file's drives; --drive-model alone changes only their model
            drive_cfgs = configs_with_file(rf.drives, args, params.torque_limit_nm)
        else:
            drive_cfgs = configs_from_args(args, params.torque_limit_nm)
        if args.bus_limit:
            bitrate = args.bitrate or default_bitrate(drive_cfgs)
            check_budget(
                args.rate, bitrate, args.bus_limit, status_every=args.status_every, db=bus_database(drive_cfgs)
            )
    except BusBudgetError as e:
        hint = ""
        if not args.bitrate and bitrate < 1_000_000:
            hint = (
                f" ({bitrate // 1000} kbit/s is the {drive_cfgs[0].profile} drives' default bit rate: set the "
                "drives and the interface to 1 Mbit/s and pass --bitrate 1000000)"
            )
        print(f"twip-fw: error: {e}{hint}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    extra = {"port": args.port} if args.port else {}
    try:
        bus = open_node_bus(None, (), interface=args.interface, channel=args.channel, bitrate=args.bitrate, **extra)
    except BusOpenError as e:
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    from hal.drives import make_drives

    from .loop import FirmwareLoop

    serial_imu = None
    from hal.imus import imu_profile

    imu_kind = imu_profile(args.imu)
    imu_rate = args.imu_rate or imu_kind.default_rate_hz or 100.0
    if imu_kind.serial:
        if not args.imu_port:
            bus.shutdown()
            print(f"twip-fw: error: --imu {args.imu} needs --imu-port (the serial device)", file=sys.stderr)
            return 2
        from hal.serial_imu import SerialImu, parse_mounting

        sp = safety
        try:
            mounting = parse_mounting(args.imu_mount) if args.imu_mount else None
            serial_imu = SerialImu(
                args.imu,
                args.imu_port,
                args.imu_baud,
                mounting,
                max_pitch_rad=sp.max_pitch_rad,
                max_rate_rps=sp.max_rate_rps,
            )
        except (OSError, ValueError) as e:  # serial.SerialException is an OSError
            bus.shutdown()
            print(f"twip-fw: error: --imu-port {args.imu_port}: {e}", file=sys.stderr)
            return 2
        if params.slip_threshold_mps > 0.0:
            print(
                f"twip-fw: warning: slip_threshold_mps {params.slip_threshold_mps:g}: the slip hold reads the CAN "
                f"IMU's ImuAccel; --imu {args.imu}'s accelerations are not wired to it, so it never declares slip",
                file=sys.stderr,
            )

    try:
        drives = make_drives(
            drive_cfgs,
            codecs,
            max_wheel_rate_rps=safety.max_wheel_rate_rps,
            rate_hz=args.rate,
        )
    except ValueError as e:
        bus.shutdown()
        print(f"twip-fw: error: {e}", file=sys.stderr)
        return 2
    # the controller's torque limit may not be set above the drives' own (live tuning)
    torque_ceiling = min(c.torque_limit_nm for c in drive_cfgs) if drive_cfgs else None
    loop = FirmwareLoop(
        bus,
        Controller(params, robot),
        codecs,
        rate_hz=args.rate,
        realtime=args.realtime,
        status_every=args.status_every,
        lockstep_timeout_s=args.lockstep_timeout,
        safety=safety,
        lockstep_poll_s=args.lockstep_poll_us * 1e-6,
        drives=drives,
        serial_imu=serial_imu,
        imu_rate_hz=imu_rate,
        jitter=jitter,
        sample_times=not args.fixed_dt,
        param_transfer=args.param_transfer,
        torque_ceiling_nm=torque_ceiling,
    )

    def stop(signum, frame):
        loop.stopped = True

    if args.mem_report_ticks < 0:
        print(f"twip-fw: error: --mem-report-ticks: must be >= 0, got {args.mem_report_ticks}", file=sys.stderr)
        return 2
    if args.mem_report_ticks:
        loop.report_every = args.mem_report_ticks
        loop.report = mem_report

    loop.notice = lambda text: print(f"twip-fw: error: {text}", file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    rc = 0
    channel = bus.channel_info  # for the summary (read while the bus is open)
    try:
        if not loop.wait_devices(args.device_timeout):
            missing = [n for n in ("DRV_R", "DRV_L", "IMU") if not loop.hb_seen[n]]
            print(
                f"twip-fw: error: no heartbeat from {', '.join(missing)} within {args.device_timeout:g} s "
                f"on {bus.channel_info}",
                file=sys.stderr,
            )
            loop.shutdown_commands(0)
            status = loop.status()  # what it sent while waiting (tx_frames) is still reported
            status["error"] = f"no heartbeat from {', '.join(missing)} within {args.device_timeout:g} s"
            line = json.dumps({"status": status})
            if args.report_file:
                write_report_file(args.report_file, line)
            if args.json:
                print(line, flush=True)
            return 1
        from .rt import apply as apply_rt

        loop.rt_applied = apply_rt(rt_opts, lambda w: print(f"twip-fw: warning: {w}", file=sys.stderr))
        loop.spin_s = rt_opts.spin_us * 1e-6
        status = loop.run(args.ticks)
        if status["state"] == "FAULT":
            rc = 1
    except Exception as e:  # noqa: BLE001 - the loop already commanded zero torque and latched FAULT
        status = loop.status()
        status["error"] = f"{type(e).__name__}: {e}"
        rc = 1
    finally:
        bus.shutdown()
        if serial_imu is not None:
            serial_imu.close()
    line = json.dumps({"status": status})
    if args.report_file:  # first: a parent killed with SIGKILL takes the stdout pipe with it
        write_report_file(args.report_file, line)
    from .summary import format_summary, one_line

    if args.json:
        print(line, flush=True)
        print(one_line(status), file=sys.stderr, flush=True)
    else:
        print(format_summary(status, channel), flush=True)
    return rc


def mem_report(tick: int) -> None:
    """One line of the process's memory: resident set (kB, /proc/self/statm) and Python heap blocks."""
    import gc

    try:
        with open("/proc/self/statm") as f:
            rss_kb = int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
    except (OSError, ValueError, IndexError):
        rss_kb = None
    mem = {"tick": tick, "rss_kb": rss_kb, "heap_blocks": sys.getallocatedblocks(), "gc_counts": list(gc.get_count())}
    print(json.dumps({"mem": mem}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
