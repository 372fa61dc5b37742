"""The firmware's reading of a robot file (``hal.robotfile``): the controller's robot model, gains,
limits and safety parameters, checked by their own classes (``firmware_py.params``), every error
in the robot file's one-line form (``robot.toml: controller.kp_pitch_nm_per_rad: must be in ...``).

``[controller] design = "lqr"`` (with ``q``, ``r``, ``method``) designs the four nominal gains for
this robot at load time (``firmware_py.design``, with python-control from the ``tools`` extra); a
robot that runs the plain install gets the gains pasted from ``twip gains --config FILE`` instead.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from hal.robotfile import HOST_TO_SAFETY, RobotFile, build, load

from .params import ControllerParams, RobotParams, SafetyParams

__all__ = ["FirmwareConfig", "firmware_config", "DESIGN_KEYS"]

#: [controller] keys of the gain design (not ControllerParams fields)
DESIGN_KEYS = ("design", "q", "r", "method")
#: the four gains an LQR design gives (firmware_py.design.pid_gains)
DESIGNED = ("ki_vel_nm_per_m", "kp_vel_nms_per_m", "kp_pitch_nm_per_rad", "kd_pitch_nms_per_rad")


@dataclass(frozen=True)
class FirmwareConfig:
    rf: RobotFile
    robot: RobotParams
    controller: ControllerParams
    safety: SafetyParams
    raw_controller: dict  # the [controller] table as written (design keys included)

    @property
    def path(self):
        return self.rf.path


def firmware_config(
    path_or_file, mode: str | None = None, rate_hz: float | None = None, observer: str | None = None
) -> FirmwareConfig:
    """The firmware's parameters from a robot file (a path or a loaded :class:`RobotFile`);
    ``mode`` / ``rate_hz`` / ``observer`` (command-line flags) beat the file's."""
    rf = path_or_file if isinstance(path_or_file, RobotFile) else load(path_or_file)
    robot = build(rf, "robot", RobotParams, rf.robot)
    ctl = dict(rf.controller)
    design = {k: ctl.pop(k) for k in DESIGN_KEYS if k in ctl}
    if mode is not None:
        ctl["mode"] = mode
    if rate_hz is not None:
        ctl["rate_hz"] = rate_hz
    if observer is not None:
        ctl["observer"] = observer
    # the controller saturates each wheel at the lower of the drives' limits
    drive_limit = min(c.torque_limit_nm for c in rf.drives)
    if "torque_limit_nm" in ctl and ctl["torque_limit_nm"] > drive_limit:
        raise rf.error(
            "controller.torque_limit_nm",
            f"{ctl['torque_limit_nm']:g} N m exceeds the drives' torque_limit_nm {drive_limit:g} N m",
        )
    ctl.setdefault("torque_limit_nm", drive_limit)
    if design:
        if design.get("design") != "lqr":
            raise rf.error(
                "controller.design", f'must be "lqr" (or leave it out and give the gains), got {design.get("design")!r}'
            )
        both = sorted(set(DESIGNED) & set(ctl))
        if both:
            raise rf.error(f"controller.{both[0]}", 'given together with design = "lqr": give the gains or the design')
        params = build(rf, "controller", ControllerParams, ctl)  # checks the other keys first
        try:
            from .design import design_from_table

            d = design_from_table(robot, design, params.rate_hz, params.torque_limit_nm)
        except ImportError as exc:  # python-control imports in the design (tools.extras.MissingExtra)
            raise rf.error(
                "controller.design",
                f'"lqr" needs python-control ({exc.name} is not installed: pip install "twip[tools]"), or paste '
                f"the gains `twip gains --config {rf.path}` prints",
            ) from None
        except ValueError as exc:
            raise rf.error("controller", str(exc)) from None
        if not d.feasible:
            raise rf.error("controller.design", "the LQR design is not feasible: " + " ".join(d.reasons))
        params = replace(params, **{k: round(float(v), 6) for k, v in d.gains.items()})
    else:
        params = build(rf, "controller", ControllerParams, ctl)
    host = {HOST_TO_SAFETY[k]: v for k, v in rf.host.items() if k in HOST_TO_SAFETY}
    host["enable_edge"] = rf.enable_edge
    from_host = (*HOST_TO_SAFETY.values(), "enable_edge")
    allowed = [f.name for f in fields(SafetyParams) if f.name not in from_host]
    safety = build(rf, "safety", SafetyParams, rf.safety, allowed=allowed, **host)
    return FirmwareConfig(rf, robot, params, safety, dict(rf.controller))
