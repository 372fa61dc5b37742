"""The world of one scenario: the plant at rest on the scenario's terrain and its sensors, and the
plant payload of a scenario's payload event.

One construction for every run: the simulator server (``sim_bus/server.py``), the one-process run
(``tools/inprocess.py``) and ``twip bench`` build the world here, so their plants and sensor noise
are the same (same parameters, same order of construction, same seed).

Never imports ``firmware_py``.
"""

from __future__ import annotations

from dataclasses import replace

from .plant import Payload, Plant, PlantParams
from .scenarios import Scenario
from .sensors import SensorParams, Sensors
from .terrain import Terrain

__all__ = ["WORLDS", "make_world", "payload_of"]

WORLDS = ("analytic", "mujoco")  # the analytic plant (default) or sim_bus.mujoco_world.MujocoWorld


def make_world(
    sc: Scenario,
    physics_rate_hz: float = 2000.0,
    sensor_params: SensorParams | None = None,
    jit: bool | None = None,
    plant_params: PlantParams | None = None,
    wheels_up: bool = False,
    stand_script=None,
    world: str = "analytic",
) -> tuple[Plant, Sensors]:
    """The plant (at rest on the scenario's terrain) and its sensors; ``jit`` as in :class:`Plant`;
    ``plant_params``: the true robot (default: seed Table 2; a robot file's, ``sim_bus.config``).
    ``wheels_up``: the robot on a stand instead (:class:`sim_bus.stand.StandWorld`, the plant's
    interface; ``stand_script`` a :class:`sim_bus.stand.StandScript`, None: its defaults).
    ``world``: "analytic" (:class:`Plant`) or "mujoco" (:class:`sim_bus.mujoco_world.MujocoWorld`, the
    same interface, with contact; needs the ``mujoco`` package). A scenario with contact features
    (``sc.ground``: ice, kerbs, rough ground) needs the mujoco world: ValueError on the analytic one."""
    if world not in WORLDS:
        raise ValueError(f"make_world: world must be one of {', '.join(WORLDS)}, got {world!r}")
    terrain = Terrain.from_segments(sc.terrain)
    pp = plant_params or PlantParams()
    pp = replace(pp, friction_enabled=sc.friction and pp.friction_enabled, physics_rate_hz=physics_rate_hz)
    if wheels_up:
        from .stand import StandWorld

        return StandWorld(pp, stand_script), Sensors(sensor_params or SensorParams(), seed=sc.seed)
    if world == "mujoco":
        from .mujoco_world import MujocoWorld

        reach_m = abs(sc.speed_mps) * sc.duration_s + 20.0  # ground well beyond where the run can go
        plant = MujocoWorld(pp, terrain, sc.ground, s_range_m=(-reach_m, reach_m))
        return plant, Sensors(sensor_params or SensorParams(), seed=sc.seed)
    if sc.needs_contact:
        raise ValueError(
            f"scenario {sc.name!r} has ground only a contact world can express (friction patches, kerbs, rough "
            "ground): run it with --world mujoco"
        )
    plant = Plant(pp, terrain, jit=jit)
    plant.reset()
    return plant, Sensors(sensor_params or SensorParams(), seed=sc.seed)


def payload_of(ev) -> Payload | None:
    """The plant payload of a scenario PayloadEvent (mass 0: taken off)."""
    if ev.mass_kg <= 0:
        return None
    return Payload(mass_kg=ev.mass_kg, forward_m=ev.forward_m, lateral_m=ev.lateral_m, height_m=ev.height_m)
