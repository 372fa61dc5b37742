"""``twip identify``: fit the robot file's physics from recorded runs (docs/identify.md)."""

from __future__ import annotations

import json
import sys


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="fit the robot file's physics (COM height, pitch inertia, wheel radius, friction, torque scale) "
        "from recorded bus logs",
        description="Fit the robot's physics from bus logs of the identification manoeuvres (docs/identify.md): "
        "the wheels-up spins of 'twip bringup --identify' and the ground plans of 'twip identify --plan stand|floor'. "
        "Prints each parameter with the file's value, the fitted one, its 95 %% interval and the fit's residuals; "
        "flags a parameter whose excitation was too small. Bad data: one line, exit 2, no file written.",
    )
    p.add_argument("logs", nargs="*", metavar="LOG", help="bus logs (candump .log, .blf, .asc: what python-can reads)")
    p.add_argument("--config", metavar="FILE", help="the robot file whose [robot] the fit starts from and writes")
    p.add_argument(
        "--mass-kg",
        type=float,
        metavar="KG",
        help="the robot's total mass on a scale (default: the file's m_body_kg + 2 m_wheel_kg); it splits the "
        "torque scale and the body mass out of what the data determine",
    )
    p.add_argument("--write", metavar="FILE", help="write the whole robot file with the fitted [robot] here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--plan",
        choices=("stand", "floor"),
        help="instead of fitting: write the excitation plan (stand: balancing in place; floor: driving with "
        "accelerations) to stdout or --out, within the file's [host] limits",
    )
    p.add_argument("--out", metavar="FILE", help="with --plan: write the plan here instead of stdout")
    p.add_argument(
        "--motor-lag-ms",
        type=float,
        default=2.0,
        metavar="MS",
        help="the drives' torque lag the fit assumes, in ms (default 2: the simulator's)",
    )
    p.set_defaults(func=_do_identify)


def _do_identify(args) -> int:
    from ..errors import UsageError

    if not args.config:
        raise UsageError("give the robot file: twip identify --config FILE LOG...")
    from hal.robotfile import ROBOT_KEYS, load

    rf = load(args.config)  # RobotFileError: one line, exit 2
    if args.plan:
        return _write_plan(args, rf)
    if not args.logs:
        raise UsageError("give the bus logs to fit (twip identify --config FILE LOG...), or --plan stand|floor")
    if args.mass_kg is not None and not 0.1 < args.mass_kg < 2000.0:
        raise UsageError(f"--mass-kg: must be 0.1..2000 kg, got {args.mass_kg:g}")
    if not 0.0 <= args.motor_lag_ms <= 100.0:
        raise UsageError(f"--motor-lag-ms: must be 0..100 ms, got {args.motor_lag_ms:g}")
    from firmware_py.config import firmware_config

    from ..identify import IdentifyError, identify
    from ..identify_log import read_log

    fw = firmware_config(rf)
    robot = {k: getattr(fw.robot, k) for k in ROBOT_KEYS}
    try:
        runs = [read_log(p, fw.controller.encoder_counts_per_rev) for p in args.logs]
        ground = [s for s in runs if not s.wheels_up]
        wheels = [s for s in runs if s.wheels_up]
        limit = min(c.torque_limit_nm for c in rf.drives)
        res = identify(
            ground,
            wheels,
            robot,
            mass_kg=args.mass_kg,
            imu_height_m=fw.controller.slip_imu_height_m,
            lag_s=args.motor_lag_ms * 1e-3,
            limit_nm=limit,
        )
    except IdentifyError as e:
        raise UsageError(str(e)) from None
    if args.write:
        _write_file(rf, res.robot, args.write)
    if args.json:
        print(json.dumps({**res.as_dict(), "written": args.write}, default=float))
        return 0
    for line in table_lines(res):
        print(line)
    if res.robot:
        print("\n[robot]  # paste into the robot file (fitted by twip identify)")
        for k in ROBOT_KEYS:
            print(f"{k} = {res.robot[k]:.6g}")
    if args.write:
        print(f"\nwrote {args.write}")
    return 0


def table_lines(res) -> list[str]:
    out = [f"{'parameter':44} {'file':>10} {'fitted':>10} {'95 % interval':>25}  note"]
    for e in res.estimates:
        fv = "" if e.file_value is None else f"{e.file_value:.5g}"
        iv = "(not fitted)" if e.half95 == 0 else f"[{e.low:.5g}, {e.high:.5g}]"
        note = "; ".join(x for x in (f"WEAK: {e.weak}" if e.weak else "", e.combination) if x)
        out.append(f"{e.name:44} {fv:>10} {e.value:10.5g} {iv:>25}  {note}")
    out.append(
        "residuals: "
        + ", ".join(f"{k} {v if not isinstance(v, list) else max(v):.3g}" for k, v in res.residual.items())
    )
    for f in res.flags:
        out.append(f"flag: {f}")
    return out


def _write_file(rf, robot: dict, path: str) -> None:
    """The robot file with its [robot] table replaced by the fitted one, checked before it is kept."""
    import os
    import re
    from pathlib import Path

    from hal.robotfile import ROBOT_KEYS

    text = Path(rf.path).read_text(encoding="utf-8")
    table = "[robot]  # fitted by twip identify\n" + "".join(f"{k} = {robot[k]!r}\n" for k in ROBOT_KEYS) + "\n"
    # drop the old [robot] table (up to the next table header)
    m = re.search(r"(?ms)^\[robot\][^\n]*\n.*?(?=^\[|\Z)", text)
    text = (text[: m.start()] + table + text[m.end() :]) if m else table + text
    tmp = Path(path).with_name(Path(path).name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        from ..robotfile import check

        check(tmp)
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def _write_plan(args, rf) -> int:
    from hal.plan import check_limits, dumps

    from ..identify_runs import plan

    host = rf.host
    vmax = float(host.get("max_speed_mps", 2.0))
    wmax = float(host.get("max_yaw_rate_rps", 2.0))
    pl = plan(args.plan, vmax, wmax)
    check_limits(pl, vmax, wmax, args.out or "<plan>")
    text = dumps(pl)
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(text, encoding="utf-8")
        print(f"wrote {args.out} ({pl.name}, {pl.duration_s:g} s)", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
