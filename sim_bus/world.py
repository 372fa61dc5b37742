"""The world of one scenario: the plant at rest on the scenario's terrain and its sensors, and the
plant payload of a scenario's payload event.

One construction for every run: the simulator server (``sim_bus/server.py``), the one-process run
(``tools/inprocess.py``) and ``twip bench`` build the world here, so their plants and sensor noise
are the same (same parameters, same order of construction, same seed).

Never imports ``firmware_py``.
"""

from __future__ import annotations

from .plant import Payload, Plant, PlantParams
from .scenarios import Scenario
from .sensors import SensorParams, Sensors
from .terrain import Terrain

__all__ = ["make_world", "payload_of"]


def make_world(
    sc: Scenario, physics_rate_hz: float = 2000.0, sensor_params: SensorParams | None = None, jit: bool | None = None
) -> tuple[Plant, Sensors]:
    """The plant (at rest on the scenario's terrain) and its sensors; ``jit`` as in :class:`Plant`."""
    terrain = Terrain.from_segments(sc.terrain)
    plant = Plant(PlantParams(friction_enabled=sc.friction, physics_rate_hz=physics_rate_hz), terrain, jit=jit)
    plant.reset()
    return plant, Sensors(sensor_params or SensorParams(), seed=sc.seed)


def payload_of(ev) -> Payload | None:
    """The plant payload of a scenario PayloadEvent (mass 0: taken off)."""
    if ev.mass_kg <= 0:
        return None
    return Payload(mass_kg=ev.mass_kg, forward_m=ev.forward_m, lateral_m=ev.lateral_m, height_m=ev.height_m)
