"""The simulator's side of the drive profiles: each profile's emulated node, registered under the
profile's name (the firmware's side is hal/drives.py's :data:`hal.drives.REGISTRY`).

A profile's simulator module supplies a :class:`SimDriveProfile` (``SIM_PROFILE``): the emulated
node of one wheel (:class:`EmulatedDrive`, the server's drive-node interface) and whether the drive
has a state of its own that a crash or another tool can leave it in (``[sim] drive_start``). The
node itself says how the simulator's faults reach it (``error_field``, ``set_error``,
``fault_aliases``), so that neither the server nor the fault injector asks which profile it is.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from hal.drives import DriveConfig

__all__ = ["REGISTRY", "EmulatedDrive", "OwnDbcDrive", "SimDriveProfile", "sim_profile", "make_drive_nodes"]

#: profile name -> (module, attribute) of its SimDriveProfile; the same names as hal.drives.REGISTRY
REGISTRY: dict[str, tuple[str, str]] = {
    "twip": ("sim_bus.devices", "SIM_PROFILE"),
    "odrive-0.5": ("sim_bus.odrive", "SIM_PROFILE"),
    "odrive-0.6": ("sim_bus.odrive", "SIM_PROFILE"),
    "cubemars-mit": ("sim_bus.cubemars", "SIM_PROFILE"),
}


class EmulatedDrive(Protocol):
    """One emulated wheel drive, as the server drives it (``sim_bus.devices.MotorDriverNode``,
    ``sim_bus.odrive.ODriveAxisNode``, ``sim_bus.cubemars.AkMotorNode``)."""

    side: str
    read_ids: frozenset
    tx_ids: frozenset
    cmd_id: int
    #: a frame answers each command (send_reply), as a CubeMars motor's reply
    replies: bool
    #: the applied torque, wheel side [N m]; its command watchdog tripped; the last Sync's tick
    torque_nm: float
    tripped: bool
    sync_tick: int
    bad_frames: int
    #: the twip DBC node it is (DRV_R, DRV_L: it sends that node's frames and heartbeat), or None
    #: for a drive with a DBC of its own
    twip_node: str | None
    #: the word for its error field in a fault's message ("odrive": "a odrive drive's error field")
    error_kind: str

    def reset(self) -> None: ...
    def on_frame(self, aid: int, data: Any, now: float, remote: bool = False) -> bool: ...
    def on_cmd(self, data: Any, now: float) -> bool: ...
    def poll(self, now: float) -> bool: ...
    def deadline(self) -> float: ...
    def answer(self, send: Any, reading: Any, tick: int, t_s: float) -> None: ...
    def send_feedback(self, send: Any, reading: Any, tick: int) -> None: ...
    def send_status(self, send: Any, applied_torque_nm: float) -> None: ...

    def error_field(self, side: str) -> tuple[int, int]:
        """(the error a drive-error fault reports when it names none, the largest its field holds)."""
        ...

    def set_error(self, bits: int, on: bool) -> None:
        """Into its error (``on``), or out of it where the real drive leaves it by itself."""
        ...


class OwnDbcDrive(EmulatedDrive, Protocol):
    """An emulated drive with a DBC of its own (``twip_node`` None): its heartbeat on the wall
    clock too, and the twip frames whose role its frames play for the fault injector."""

    #: its own heartbeat goes out on the wall clock (before the first Sync, and in real time)
    wall_heartbeat: bool

    def wall_tick(self, send: Any, started: bool = True) -> None: ...
    def fault_aliases(self) -> dict:
        """The twip drive frames whose role its own frames play (sim_bus.faults aliases)."""
        ...


class SimDriveProfile(Protocol):
    #: the drive has a state of its own a crash can leave it in (``[sim] drive_start``)
    has_start_state: bool

    def make_node(self, side: str, config: DriveConfig, codecs: Any, watchdog_s: float, options: dict) -> Any: ...


def sim_profile(name: str) -> SimDriveProfile:
    import importlib

    module, attr = REGISTRY[name]
    return getattr(importlib.import_module(module), attr)


def make_drive_nodes(drives, codecs, watchdog_s: float, options: dict | None = None) -> tuple:
    """The two emulated drives for ``drives`` (``hal.drives.DriveConfig`` pair); ``options``: the
    emulated drives' own configuration (sim_bus.main --odrive-*, --drive-start)."""
    return tuple(
        sim_profile(c.profile).make_node(side, c, codecs, watchdog_s, options or {}) for side, c in zip("RL", drives)
    )
