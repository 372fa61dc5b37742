"""The options several ``twip`` commands share, each defined once: the scenario's overrides, the
simulator's world, the robot file, the transport of the runs and where their folders go. The bus
options of the commands that open a robot file's bus (doctor, bringup, live) are
``tools.busopts.add_bus_args``. Light at import: building twip's parser imports no optional
library, nor python-can or numpy."""

from __future__ import annotations

from ..busopts import BUS_CHOICES
from ..errors import UsageError

#: ``--bus`` of compare and demo: the runs in this one process, or over a bus (BUS_CHOICES)
WHERE_CHOICES = ("inprocess", "udp", "socketcan", "auto")

__all__ = [
    "WORLDS",
    "WHERE_CHOICES",
    "add_scenario_options",
    "scenario_from_args",
    "plan_from_args",
    "add_world_arg",
    "check_world",
    "add_runs_arg",
    "add_transport_arg",
    "add_robot_file_arg",
]

#: sim_bus.world.WORLDS (tests/test_cli_plain.py holds them equal), not imported here: sim_bus.world
#: loads the plant and its numba kernel, and building twip's parser imports no optional library.
#: The runs (tools.inprocess, tools.compare, tools.busrun) are imported by the commands that run them.
WORLDS = ("analytic", "mujoco")


def add_scenario_options(p) -> None:
    p.add_argument("--slope", type=float, metavar="DEG", help="override the ramp's slope (negative: downhill)")
    p.add_argument("--speed", type=float, metavar="MPS", help="override the driving speed, in m/s")
    p.add_argument("--payload", type=float, metavar="KG", help="override the payload mass, in kg")
    p.add_argument(
        "--no-friction",
        action="store_true",
        help="switch the plant's axle friction and rolling resistance off (point contact)",
    )
    p.add_argument("--seed", type=int, metavar="N", help="seed of the sensor noise (default: 0)")


def scenario_from_args(args):
    """The scenario ``args.scenario`` with the overrides of :func:`add_scenario_options`."""
    from sim_bus.scenarios import build

    return build(
        args.scenario,
        slope_deg=args.slope,
        speed_mps=args.speed,
        payload_kg=args.payload,
        friction=False if args.no_friction else None,
        seed=args.seed,
    )


def plan_from_args(plan_path: str, config: str | None):
    """``--plan FILE``: the plan, refused (PlanError: one line, exit 2) when it asks for more than the
    robot file's ``[host]`` limits (``config``; without one, the firmware's own limits are the check)."""
    from hal.plan import check_limits
    from hal.plan import load as load_plan

    plan = load_plan(plan_path)
    if config:
        from hal.robotfile import load as load_robot

        host = load_robot(config).host
        check_limits(plan, float(host.get("max_speed_mps", 2.0)), float(host.get("max_yaw_rate_rps", 2.0)), plan_path)
    return plan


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


def add_transport_arg(p, help: str, default: str = "auto", choices=BUS_CHOICES) -> None:
    """``--bus``: the transport of the command's runs (tools.busrun.resolve_bus; compare and demo
    add ``inprocess``, the runs in this one process). Everywhere a transport, never a python-can
    interface (that is ``--interface``, tools.busopts.add_bus_args)."""
    p.add_argument("--bus", choices=choices, default=default, help=help)


def add_robot_file_arg(p, help: str, metavar: str = "FILE", **kw) -> None:
    """``--config``: the robot file (docs/robot-file.md), as twip-fw and twip-sim take it."""
    p.add_argument("--config", metavar=metavar, help=help, **kw)
