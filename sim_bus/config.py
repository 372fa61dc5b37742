"""The simulator's reading of a robot file (``hal.robotfile``): the true robot it simulates.

``[robot]`` is the robot the file describes; ``[sim]`` overrides any of the plant's parameters
(``sim_bus.plant.PlantParams``: a heavier body, a longer COM, more friction, a slower motor) to
simulate model error: the firmware reads ``[robot]`` only, so ``[sim]`` is what its model does not
know. ``[sim] imu_mount`` is the serial IMU's true mounting when it differs from ``[imu] mount``
(a sensor turned on the robot but not in the file). ``[sim] drive_model`` is the AK motor the
robot really has when it differs from ``[drives] model`` (cubemars-mit only): the emulated motors
use its MIT ranges while the firmware uses the file's, a mismatch ``twip bringup`` must catch. The
motors saturate at the drives' ``torque_limit_nm`` unless ``[sim] motor_torque_limit_nm`` says
otherwise.

Never imports ``firmware_py``.
"""

from __future__ import annotations

from dataclasses import fields

from hal.drives import drive_models, profiles_with
from hal.robotfile import RobotFile, RobotFileError, _Bad, _choice, _mount, build

from .plant import PlantParams

__all__ = ["plant_params", "SIM_KEYS", "imu_mount", "drive_model", "drive_start"]

#: [sim] keys besides the PlantParams fields
SIM_EXTRA = ("imu_mount", "drive_model", "drive_start", "drive_start_torque_nm")
#: PlantParams fields [sim] may set (the integration rate is twip-sim's --physics-rate)
SIM_KEYS = tuple(f.name for f in fields(PlantParams) if f.name != "physics_rate_hz") + SIM_EXTRA


def plant_params(rf: RobotFile) -> PlantParams:
    """The true robot of ``rf``: [robot], then [sim] over it (and [sim]'s other keys checked)."""
    drive_model(rf)
    drive_start(rf)
    sim = {k: v for k, v in rf.sim.items() if k not in SIM_EXTRA}
    for k in rf.sim:
        if k not in SIM_KEYS:
            build(rf, "sim", PlantParams, {k: rf.sim[k]}, allowed=SIM_KEYS)  # raises: unknown key
    table = {**rf.robot, **sim}
    table.setdefault("motor_torque_limit_nm", max(c.torque_limit_nm for c in rf.drives))
    try:
        return build(rf, "sim", PlantParams, table, allowed=SIM_KEYS)
    except RobotFileError as exc:
        name = exc.key.partition(".")[2]
        if name in sim or name not in rf.robot:
            raise
        raise rf.error(f"robot.{name}", exc.message) from None


def imu_mount(rf: RobotFile) -> str | None:
    """The serial IMU's true mounting: ``[sim] imu_mount``, else ``[imu] mount``."""
    if "imu_mount" in rf.sim:
        try:
            return _mount(rf.sim["imu_mount"])
        except _Bad as exc:
            raise rf.error("sim.imu_mount", str(exc)) from None
    return rf.imu.mount


def drive_model(rf: RobotFile) -> str | None:
    """The AK model the emulated motors are: ``[sim] drive_model``, else None (the file's own,
    ``[drives] model``). Only for cubemars-mit drives."""
    if "drive_model" not in rf.sim:
        return None
    profile = rf.drives[0].profile
    models = drive_models(profile)
    if not models:
        takers = ", ".join(profiles_with("model"))
        raise rf.error("sim.drive_model", f"only for {takers} drives (these are {profile}): remove it")
    try:
        return _choice(*models)(rf.sim["drive_model"])
    except _Bad as exc:
        raise rf.error("sim.drive_model", str(exc)) from None


#: where the emulated drives start (sim_bus.odrive.START_STATES, the same for every profile that
#: has a state: ODrive and CubeMars; the twip drive has none)
DRIVE_STARTS = ("idle", "armed", "velocity", "error")


def drive_start(rf: RobotFile) -> dict:
    """``[sim] drive_start`` (and ``drive_start_torque_nm``, the torque an ``armed`` drive holds,
    wheel side): the state a crash or another tool left the drives in, as the emulated drives'
    options ({} when the file does not say)."""
    out = {}
    if "drive_start" in rf.sim:
        from .drives import sim_profile

        if not sim_profile(rf.drives[0].profile).has_start_state:
            raise rf.error("sim.drive_start", "only for drives with a state of their own (odrive-*, cubemars-mit)")
        try:
            out["start"] = _choice(*DRIVE_STARTS)(rf.sim["drive_start"])
        except _Bad as exc:
            raise rf.error("sim.drive_start", str(exc)) from None
    if "drive_start_torque_nm" in rf.sim:
        v = rf.sim["drive_start_torque_nm"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not -50.0 <= v <= 50.0:
            raise rf.error("sim.drive_start_torque_nm", f"must be -50..50 N m, got {v!r}")
        if out.get("start") != "armed":
            raise rf.error("sim.drive_start_torque_nm", 'only with drive_start = "armed"')
        out["start_torque_nm"] = float(v)
    return out
