"""The parameters that can be read and set over the bus (ParamReq / ParamAns), in their fixed order.

One entry per parameter: the robot-file table it lives in, the field of the firmware's parameter
class (:class:`firmware_py.params.ControllerParams` or :class:`~firmware_py.params.SafetyParams`),
its change class and, where the robot file spells it otherwise, the file's key. An entry's
position is its id on the bus (``ParamReq_Id``): new parameters are appended, never inserted or
renumbered (``tests/test_param_table.py`` pins the first ids). Units and ranges are not repeated
here: they are the classes' own (``CONTROLLER_RANGES``, ``SAFETY_RANGES``), and
``python -m firmware_py.param_gen`` writes them, with the defaults, into ``hal/param_table.py``
(hal never imports firmware_py) and the DBC's value tables of ``ParamReq_Id`` / ``ParamAns_Id``.

Change classes (the rules of ``firmware_py/paramserver.py``, docs/tune.md "Rules in the firmware"):

- ``gain``: a gain of the nominal loops, settable while BALANCING, each change bounded
  (:data:`STEP_FRACTION` of the value in force, at least the entry's floor);
- ``limit``: a limit of a reference or an integrator, the same rule as a gain;
- ``safety``: a safety limit (``SafetyParams``, the torque limit, the tip-over angle): only while
  not BALANCING;
- ``restart``: read at start-up into structures that a change cannot reach bumplessly (the rate,
  the filters' discretisation, the observer's gain, the slip detector): listed and readable, a set
  is refused with RESTART_REQUIRED.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CHANGE_CLASSES", "STEP_FRACTION", "Tunable", "TUNABLE"]

CHANGE_CLASSES = ("gain", "limit", "safety", "restart")

#: while BALANCING a gain or a limit may move by at most this part of the value in force per
#: request (or by the entry's ``step_floor``, whichever is larger: a gain at zero can be started);
#: docs/tune.md "Rules in the firmware" shows, on the linear model, that any single change of this
#: size from the defaults keeps the closed-loop poles in the left half-plane
STEP_FRACTION = 0.25


@dataclass(frozen=True)
class Tunable:
    """One parameter: ``table`` and ``key`` in the robot file (``key`` empty: the field's name),
    ``field`` of the table's parameter class, its change class, and the smallest change always
    allowed while BALANCING (in the parameter's unit; 0: 25 % of its default)."""

    table: str  # "controller", "safety" or "host" (SafetyParams fields the [host] table gives)
    field: str
    change: str
    key: str = ""
    step_floor: float = 0.0

    @property
    def key_path(self) -> str:
        return f"{self.table}.{self.key or self.field}"


def _c(field: str, change: str, step_floor: float = 0.0) -> Tunable:
    return Tunable("controller", field, change, step_floor=step_floor)


def _s(field: str) -> Tunable:
    return Tunable("safety", field, "safety")


#: the parameter table, by id (append only)
TUNABLE: tuple[Tunable, ...] = (
    # 0..9: the nominal loops' gains (settable while balancing, bounded per change)
    _c("kp_vel_nms_per_m", "gain"),
    _c("ki_vel_nm_per_m", "gain"),
    _c("kd_vel_nms2_per_m", "gain", step_floor=0.1),
    _c("kp_pitch_nm_per_rad", "gain"),
    _c("kd_pitch_nms_per_rad", "gain"),
    _c("ki_pitch_nm_per_rads", "gain", step_floor=2.0),
    _c("kp_yaw_nms_per_rad", "gain"),
    _c("ki_yaw_nm_per_rad", "gain"),
    _c("kd_yaw_nms2_per_rad", "gain", step_floor=0.05),
    _c("standstill_bleed_tau_s", "gain"),
    # 10..15: the references' and integrators' limits
    _c("i_vel_limit_nm", "limit"),
    _c("i_pitch_limit_nm", "limit"),
    _c("i_yaw_limit_nm", "limit"),
    _c("accel_limit_mps2", "limit"),
    _c("theta_ref_rate_limit_rps", "limit"),
    _c("theta_ref_limit_rad", "limit"),
    # 16..38: safety limits (only while not balancing)
    _c("torque_limit_nm", "safety"),
    _c("tip_over_rad", "safety"),
    _s("max_missed_ticks"),
    _s("heartbeat_timeout_s"),
    Tunable("host", "host_timeout_s", "safety", key="timeout_s"),
    Tunable("host", "max_speed_mps", "safety"),
    Tunable("host", "max_yaw_rate_rps", "safety"),
    _s("max_pitch_rad"),
    _s("max_rate_rps"),
    _s("max_wheel_rate_rps"),
    _s("imu_stuck_ticks"),
    _s("imu_stuck_rad"),
    _s("imu_jump_rad"),
    _s("imu_jump_ticks"),
    _s("imu_jump_window"),
    _s("encoder_window_ticks"),
    _s("encoder_mismatch_rad"),
    _s("encoder_slip_pause_s"),
    _s("driver_torque_min_nm"),
    _s("driver_torque_frames"),
    _s("max_refused_ticks"),
    _s("ride_through_s"),
    _s("imu_pitch_accel_max_radps2"),
    # 39..50: read at start-up (a set is refused: RESTART_REQUIRED)
    _c("rate_hz", "restart"),
    _c("encoder_counts_per_rev", "restart"),
    _c("observer_bandwidth_radps", "restart"),
    _c("derivative_cutoff_hz", "restart"),
    _c("velocity_cutoff_hz", "restart"),
    _c("accel_cutoff_hz", "restart"),
    _c("theta_ref_pitch_row_tau_s", "restart"),
    _c("slip_threshold_mps", "restart"),
    _c("slip_hold_s", "restart"),
    _c("slip_leak_s", "restart"),
    _c("slip_imu_height_m", "restart"),
    _c("slip_rollback_s", "restart"),
)
