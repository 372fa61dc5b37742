"""``twip gains``: design the nominal PID gains by LQR for a robot and check them as the firmware runs them.

Without ``--config``: the Table 2 robot (``RobotParams()``), 500 Hz, 12 N m per wheel. With
``--config robot.toml``: the file's robot, control rate and torque limit
(``tools.robotfile.firmware_config``), and its [controller] ``q``, ``r``, ``method`` when given.
Q/R/method precedence: flags > the file's [controller] table > the defaults (3,30,300,1 / 1 /
continuous). Exit code 0 when the design is feasible, 1 when not (the reasons are printed), 2 for
bad input.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from typing import TYPE_CHECKING

from ..errors import UsageError
from .options import add_robot_file_arg

if TYPE_CHECKING:
    from firmware_py.design import GainDesign

ROUND = 4  # decimals of the gains in the TOML snippet (and of "gains" in --json)
#: firmware_py.design.METHODS (tests/test_cli_plain.py holds them equal), not imported here: firmware_py.design
#: imports numpy, and building twip's parser imports neither it nor python-control
METHODS = ("continuous", "discrete")


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "gains",
        help="LQR design of the nominal PID gains (offline), checked at the control rate",
        description="LQR on [x, x', theta, theta'] of the upright flat-ground model (python-control); prints K, "
        "the [controller] gains it maps to (TOML), the closed-loop poles, the margins of the sampled loop and "
        "whether the robot's torque limit can hold the design. Exit 0 feasible, 1 not feasible.",
    )
    add_robot_file_arg(p, metavar="ROBOT.toml", help="robot file: its robot, rate, torque limit and [controller] q/r")
    p.add_argument(
        "--q", default=None, help="diagonal of Q for x, x', theta, theta' (default: the file's, else 3,30,300,1)"
    )
    p.add_argument("--r", type=float, default=None, help="R weight on the torque sum (default: the file's, else 1)")
    p.add_argument(
        "--rate", type=float, default=None, metavar="HZ", help="control rate (default: the file's, else 500)"
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help="continuous: lqr; discrete: dlqr at the rate (default continuous)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_do_gains)


def _parse_q(text: str) -> list[float]:
    try:
        q = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"--q: four comma-separated numbers, got {text!r}") from None
    if len(q) != 4 or not all(math.isfinite(v) and v >= 0 for v in q):
        raise UsageError(f"--q: four non-negative weights, got {text!r}")
    return q


def _load(args):
    """(robot label, RobotParams, controller table, rate in Hz, torque limit in N m per wheel)."""
    if args.config is None:
        from firmware_py.params import RobotParams

        return "Table 2 defaults", RobotParams(), {}, 500.0, 12.0
    try:
        robotfile = importlib.import_module("tools.robotfile")
    except ImportError as e:
        raise UsageError(f"--config: robot files are not supported in this checkout ({e})") from None
    try:
        cfg = robotfile.firmware_config(args.config)
    except OSError as e:
        raise UsageError(f"--config {args.config}: {e.strerror or e}") from None
    except ValueError as e:
        # a file whose own design = "lqr" is not feasible is refused when it is read; this command
        # is where the user finds out why, so read it again without the design keys and design here
        if getattr(e, "key", None) != "controller.design":
            raise
        cfg = _without_design(robotfile, args.config, e)
    table = dict(getattr(cfg, "raw_controller", None) or {})
    return args.config, cfg.robot, table, float(cfg.controller.rate_hz), float(cfg.controller.torque_limit_nm)


def _without_design(robotfile, path, error: ValueError):
    """firmware_config of the file with its [controller] design keys left out; raw_controller as written."""
    try:
        from firmware_py.config import DESIGN_KEYS
        from hal.robotfile import load
    except ImportError:
        raise error from None
    rf = load(path)
    stripped = {k: v for k, v in rf.controller.items() if k not in DESIGN_KEYS}
    cfg = robotfile.firmware_config(dataclasses.replace(rf, controller=stripped))
    return dataclasses.replace(cfg, raw_controller=dict(rf.controller))


def _do_gains(args) -> int:
    # flags first: their errors name the flag
    q_flag = _parse_q(args.q) if args.q is not None else None
    if args.r is not None and not (math.isfinite(args.r) and args.r > 0):
        raise UsageError(f"--r: a positive weight, got {args.r!r}")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        raise UsageError(f"--rate: a positive control rate in Hz, got {args.rate!r}")
    label, robot, table, rate_hz, torque_limit = _load(args)
    if q_flag is not None:
        table["q"] = q_flag
    if args.r is not None:
        table["r"] = args.r
    if args.method is not None:
        table["method"] = args.method
    if args.rate is not None:
        rate_hz = float(args.rate)
    from firmware_py.design import design_from_table

    d = design_from_table(robot, table, rate_hz, torque_limit)
    if args.json:
        print(json.dumps(to_json(d, label), indent=2))
    else:
        print(render(d, label))
    return 0 if d.feasible else 1


def rounded_gains(d: GainDesign) -> dict:
    return {k: round(v, ROUND) for k, v in d.gains.items()}


def toml_snippet(d: GainDesign) -> str:
    """``[controller]`` and the four PID gain keys, ready to paste into a robot file."""
    return "\n".join(["[controller]"] + [f"{k} = {v:.{ROUND}f}" for k, v in d.gains.items()])


def _pairs(zs, fmt: str) -> str:
    """Complex numbers, conjugate pairs shown once as a+-bj."""
    out, seen = [], []
    for z in zs:
        if any(abs(z - s.conjugate()) < 1e-9 * max(1.0, abs(z)) and abs(z.imag) > 0 for s in seen):
            continue
        seen.append(z)
        if abs(z.imag) < 1e-12 * max(1.0, abs(z)):
            out.append(format(z.real, fmt))
        else:
            out.append(f"{format(z.real, fmt)}+-{format(abs(z.imag), fmt)}j")
    return ", ".join(out)


def _db(x: float) -> str:
    return f"{x:+.2f} dB" if math.isfinite(x) else ("+inf dB" if x > 0 else "-inf dB")


def render(d: GainDesign, label: str) -> str:
    lines = [
        f"robot: {label}",
        f"design: {d.describe()}",
        f"Q = diag({', '.join(f'{v:g}' for v in d.q)}), R = {d.r:g}; torque limit {d.torque_limit_nm:g} N m per wheel",
        "K (u = -K [x, x', theta, theta'], u = T_R + T_L in N m): " + " ".join(f"{k:.4f}" for k in d.K),
        "",
        toml_snippet(d),
        "",
    ]
    if d.poles_continuous_radps is not None:
        ps = sorted(d.poles_continuous_radps, key=lambda z: (z.real, z.imag))
        lines.append(f"closed-loop poles, continuous (rad/s): {_pairs(ps, '.3f')}")
    if d.poles_z:
        lines.append(
            f"closed-loop poles at {d.rate_hz:g} Hz, z: {_pairs(d.poles_z, '.6f')} (max |z| {d.max_abs_z:.6f})"
        )
        ps = sorted(d.poles_z_as_s_radps, key=lambda z: (z.real, z.imag))
        lines.append(f"  as s = ln(z) * {d.rate_hz:g} Hz (rad/s): {_pairs(ps, '.3f')}")
    m = d.margins
    if m is not None:
        lines.append(f"margins of the loop broken at the plant input, L(z) = K (zI - Ad)^-1 Bd at {d.rate_hz:g} Hz:")
        lo, hi = "none", "none"
        if m.gain_reduction_factor > 0:
            lo = f"x{m.gain_reduction_factor:.4g} ({_db(m.gain_reduction_margin_db)})"
            lo += f" at {m.reduction_crossover_radps:.3f} rad/s"
        if math.isfinite(m.gain_margin_factor):
            hi = f"x{m.gain_margin_factor:.4g} ({_db(m.gain_margin_db)}) at {m.phase_crossover_radps:.3f} rad/s"
            if abs(m.phase_crossover_radps - math.pi * d.rate_hz) < 1e-9 * d.rate_hz:
                hi += " (the Nyquist frequency)"
        lines.append(f"  gain reduction margin (K may shrink to): {lo}")
        lines.append(f"  gain margin (K may grow to): {hi}")
        lines.append(
            f"  phase margin: {m.phase_margin_deg:.2f} deg at the gain crossover {m.gain_crossover_radps:.3f} rad/s"
        )
        lines.append(f"  delay margin: {m.delay_margin_ms:.2f} ms ({m.delay_margin_ms * d.rate_hz / 1000.0:.1f} ticks)")
        lines.append(f"  modulus margin min|1 + L|: {m.modulus_margin:.3f}")
        if not m.verified:
            lines.append(
                "  (these margins are NOT confirmed by the closed-loop poles at 1 % beyond / inside each bound)"
            )
    if d.peak_torque_sum_nm is not None:
        lines.append(
            f"torque: {d.peak_torque_sum_nm:.2f} N m peak sum to catch a 3 deg lean, {d.slope_torque_sum_nm:.2f} N m "
            f"sum to stand on 10 deg; limit {2 * d.torque_limit_nm:g} N m in sum"
        )
    if d.feasible:
        lines.append("feasible")
    else:
        lines.append("NOT FEASIBLE:")
        lines.extend(f"  - {r}" for r in d.reasons)
    return "\n".join(lines)


def _num(x):
    """A float for JSON: None for inf and nan."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _cplx(zs):
    return None if zs is None else [[_num(z.real), _num(z.imag)] for z in zs]


def to_json(d: GainDesign, label: str) -> dict:
    m = d.margins
    poles = d.poles_continuous_radps if d.poles_continuous_radps is not None else d.poles_z_as_s_radps
    return {
        "robot": label,
        "robot_params": {k: getattr(d.robot, k) for k in d.robot.__dataclass_fields__},
        "method": d.method,
        "discretisation": d.describe(),
        "rate_hz": d.rate_hz,
        "q": list(d.q),
        "r": d.r,
        "torque_limit_nm": d.torque_limit_nm,
        "K": [_num(k) for k in d.K],
        "gains": rounded_gains(d),
        "gains_unrounded": {k: _num(v) for k, v in d.gains.items()},
        "toml": toml_snippet(d),
        "poles": _cplx(poles),  # rad/s: continuous when method is continuous, else ln(z) * rate
        "poles_continuous_radps": _cplx(d.poles_continuous_radps),
        "poles_z": _cplx(d.poles_z),
        "poles_z_as_s_radps": _cplx(d.poles_z_as_s_radps),
        "margins": None
        if m is None
        else {
            "gain_margin_factor": _num(m.gain_margin_factor),
            "gain_margin_db": _num(m.gain_margin_db),
            "phase_crossover_radps": _num(m.phase_crossover_radps),
            "gain_reduction_factor": _num(m.gain_reduction_factor),
            "gain_reduction_margin_db": _num(m.gain_reduction_margin_db),
            "reduction_crossover_radps": _num(m.reduction_crossover_radps),
            "phase_margin_deg": _num(m.phase_margin_deg),
            "gain_crossover_radps": _num(m.gain_crossover_radps),
            "delay_margin_ms": _num(m.delay_margin_ms),
            "modulus_margin": _num(m.modulus_margin),
            "verified": m.verified,
            "python_control": {
                k: ([_num(x) for x in v] if isinstance(v, list) else _num(v)) for k, v in m.python_control.items()
            },
        },
        "controllability_rank": d.controllability_rank,
        "peak_torque_sum_nm": _num(d.peak_torque_sum_nm),
        "slope_torque_sum_nm": _num(d.slope_torque_sum_nm),
        "slope_theta_eq_deg": None if d.slope_theta_eq_rad is None else math.degrees(d.slope_theta_eq_rad),
        "feasible": d.feasible,
        "reasons": list(d.reasons),
    }
