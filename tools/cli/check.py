"""``twip check --config FILE``: read a robot file as twip-fw and twip-sim will, and say what it describes."""

from __future__ import annotations

import json

from .options import add_robot_file_arg


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "check",
        help="check a robot file (as twip-fw and twip-sim read it)",
        description="Read a robot file (docs/robot-file.md) as the firmware and the simulator do; print "
        "what it describes, or the one-line error (file, key, allowed range) and exit 2.",
    )
    add_robot_file_arg(p, metavar="FILE", help="robot file (TOML), as every other command takes it")
    p.add_argument("file", nargs="?", metavar="FILE", help="the same, given without --config")
    p.add_argument("--json", action="store_true", help="print the resolved parameters as JSON")
    p.set_defaults(func=_do_check)


def _do_check(args) -> int:
    import warnings
    from dataclasses import asdict

    from ..errors import UsageError

    if args.config and args.file and args.config != args.file:
        raise UsageError(f"two robot files: --config {args.config} and {args.file}; give one")
    path = args.config or args.file
    if not path:
        raise UsageError("give the robot file: twip check --config FILE")

    with warnings.catch_warnings():
        # the simulator's reading imports the plant, whose kernel warns where numba is missing (the
        # robot's plain install); a check runs no plant, so that warning says nothing here
        warnings.filterwarnings("ignore", message="sim_bus.kernel: numba unavailable", category=RuntimeWarning)
        from ..robotfile import check

    c = check(path)  # RobotFileError is a ValueError: the CLI prints it, exit 2
    rf, fw = c.rf, c.fw
    if args.json:
        out = {
            "robot": asdict(fw.robot),
            "controller": asdict(fw.controller),
            "safety": asdict(fw.safety),
            "plant": asdict(c.plant),
            "bus": asdict(rf.bus),
            "drives": [asdict(d) for d in rf.drives],
            "drive_options": rf.drive_options,
            "imu": asdict(rf.imu),
            "host": rf.host,
            "loop": rf.loop,
        }
        print(json.dumps(out, indent=2))
        return 0
    r, l = rf.drives
    nodes = "" if r.node_id is None else f" nodes {r.node_id}/{l.node_id}"
    b = rf.bus
    print(f"{rf.path}: ok")
    print(
        f"  robot: body {fw.robot.m_body_kg:g} kg, COM {fw.robot.l_com_m:g} m, wheels r {fw.robot.r_wheel_m:g} m, "
        f"track {fw.robot.d_track_m:g} m"
    )
    gains = "designed by LQR" if "design" in fw.raw_controller else "as written"
    p = fw.controller
    print(
        f"  controller: {p.mode} at {p.rate_hz:g} Hz, gains {gains}: kp_vel {p.kp_vel_nms_per_m:g}, ki_vel "
        f"{p.ki_vel_nm_per_m:g}, kp_pitch {p.kp_pitch_nm_per_rad:g}, kd_pitch {p.kd_pitch_nms_per_rad:g}; torque "
        f"limit {p.torque_limit_nm:g} N m"
    )
    print(
        f"  drives: {r.profile}{'' if r.model is None else ' ' + r.model}{nodes}, directions "
        f"{r.direction:+d}/{l.direction:+d}, gears {r.gear_ratio:g}/{l.gear_ratio:g}"
    )
    imu = rf.imu
    extra = f" on {imu.port}" if imu.port else ""
    print(f"  imu: {imu.profile}{extra}" + (f", mount {imu.mount}" if imu.mount else ""))
    print(f"  bus: {b.interface or '(python-can default)'} {b.channel or ''} {b.bitrate or ''}".rstrip())
    print(f"  host: enable {'edge (no re-arm after a restart)' if rf.enable_edge else 'level'}")
    if rf.sim:
        print(f"  simulator's true robot differs in: {', '.join(sorted(rf.sim))}")
    return 0
