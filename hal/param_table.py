"""Live tuning's parameter table (ParamReq / ParamAns), generated: ``python -m firmware_py.param_gen``.

Do not edit: change ``firmware_py/tuning.py`` (the order, the change classes) or the parameter classes
(``firmware_py/params.py``: units, ranges, defaults) and run the generator; tests/test_param_table.py
fails until the three agree. A parameter's id is its position (``ParamReq_Id``; the DBC's value table
names it in upper case); ``key`` is its robot-file key path; ``lo``/``hi`` its inclusive range (None:
unbounded); ``change`` its class: gain and limit settable while BALANCING (each change at most
``max_step``), safety only while not BALANCING, restart never (RESTART_REQUIRED).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["ParamInfo", "PARAMS", "STEP_FRACTION", "TABLE_CRC", "by_name", "by_id", "table_crc", "max_step"]


class ParamInfo(NamedTuple):
    id: int
    name: str  # the parameter class's field name
    key: str  # robot-file key path, "controller.kp_vel_nms_per_m"
    unit: str
    lo: float | None  # inclusive; None: unbounded
    hi: float | None
    change: str  # "gain" | "limit" | "safety" | "restart"
    default: float  # the class's default
    integer: bool  # an integer field: a set must be a whole number
    step_floor: float  # while BALANCING a change of this size is always allowed, in unit


#: while BALANCING a gain or limit changes by at most max(STEP_FRACTION * |value in force|, step_floor)
STEP_FRACTION = 0.25

PARAMS: tuple[ParamInfo, ...] = (
    ParamInfo(
        0,
        "kp_vel_nms_per_m",
        "controller.kp_vel_nms_per_m",
        "N m s/m",
        0.0,
        1000.0,
        "gain",
        7.2502,
        False,
        1.81255,
    ),
    ParamInfo(
        1,
        "ki_vel_nm_per_m",
        "controller.ki_vel_nm_per_m",
        "N m/m",
        0.0,
        1000.0,
        "gain",
        1.7321,
        False,
        0.433025,
    ),
    ParamInfo(2, "kd_vel_nms2_per_m", "controller.kd_vel_nms2_per_m", "N m s^2/m", 0.0, 100.0, "gain", 0.0, False, 0.1),
    ParamInfo(
        3,
        "kp_pitch_nm_per_rad",
        "controller.kp_pitch_nm_per_rad",
        "N m/rad",
        0.0,
        10000.0,
        "gain",
        43.4475,
        False,
        10.861875,
    ),
    ParamInfo(
        4,
        "kd_pitch_nms_per_rad",
        "controller.kd_pitch_nms_per_rad",
        "N m s/rad",
        0.0,
        1000.0,
        "gain",
        6.0752,
        False,
        1.5188,
    ),
    ParamInfo(
        5,
        "ki_pitch_nm_per_rads",
        "controller.ki_pitch_nm_per_rads",
        "N m/(rad s)",
        0.0,
        10000.0,
        "gain",
        0.0,
        False,
        2.0,
    ),
    ParamInfo(
        6,
        "kp_yaw_nms_per_rad",
        "controller.kp_yaw_nms_per_rad",
        "N m s/rad",
        0.0,
        1000.0,
        "gain",
        3.0,
        False,
        0.75,
    ),
    ParamInfo(7, "ki_yaw_nm_per_rad", "controller.ki_yaw_nm_per_rad", "N m/rad", 0.0, 1000.0, "gain", 6.0, False, 1.5),
    ParamInfo(
        8,
        "kd_yaw_nms2_per_rad",
        "controller.kd_yaw_nms2_per_rad",
        "N m s^2/rad",
        0.0,
        100.0,
        "gain",
        0.0,
        False,
        0.05,
    ),
    ParamInfo(
        9,
        "standstill_bleed_tau_s",
        "controller.standstill_bleed_tau_s",
        "s",
        0.0,
        60.0,
        "gain",
        1.0,
        False,
        0.25,
    ),
    ParamInfo(10, "i_vel_limit_nm", "controller.i_vel_limit_nm", "N m", 0.0, 1000.0, "limit", 12.0, False, 3.0),
    ParamInfo(11, "i_pitch_limit_nm", "controller.i_pitch_limit_nm", "N m", 0.0, 1000.0, "limit", 5.0, False, 1.25),
    ParamInfo(12, "i_yaw_limit_nm", "controller.i_yaw_limit_nm", "N m", 0.0, 1000.0, "limit", 4.0, False, 1.0),
    ParamInfo(13, "accel_limit_mps2", "controller.accel_limit_mps2", "m/s^2", 0.01, 50.0, "limit", 0.75, False, 0.1875),
    ParamInfo(
        14,
        "theta_ref_rate_limit_rps",
        "controller.theta_ref_rate_limit_rps",
        "rad/s",
        0.001,
        100.0,
        "limit",
        3.0,
        False,
        0.75,
    ),
    ParamInfo(15, "theta_ref_limit_rad", "controller.theta_ref_limit_rad", "rad", 0.0, 1.3, "limit", 0.6, False, 0.15),
    ParamInfo(16, "torque_limit_nm", "controller.torque_limit_nm", "N m", 0.01, 1000.0, "safety", 12.0, False, 3.0),
    ParamInfo(17, "tip_over_rad", "controller.tip_over_rad", "rad", 0.05, 1.5, "safety", 0.8, False, 0.2),
    ParamInfo(18, "max_missed_ticks", "safety.max_missed_ticks", "ticks", 0.0, 100000.0, "safety", 5.0, True, 1.25),
    ParamInfo(19, "heartbeat_timeout_s", "safety.heartbeat_timeout_s", "s", 0.01, 60.0, "safety", 0.35, False, 0.0875),
    ParamInfo(20, "host_timeout_s", "host.timeout_s", "s", 0.01, 60.0, "safety", 0.5, False, 0.125),
    ParamInfo(21, "max_speed_mps", "host.max_speed_mps", "m/s", 0.0, 20.0, "safety", 2.0, False, 0.5),
    ParamInfo(22, "max_yaw_rate_rps", "host.max_yaw_rate_rps", "rad/s", 0.0, 20.0, "safety", 2.0, False, 0.5),
    ParamInfo(23, "max_pitch_rad", "safety.max_pitch_rad", "rad", 0.1, 3.2, "safety", 1.5, False, 0.375),
    ParamInfo(24, "max_rate_rps", "safety.max_rate_rps", "rad/s", 0.1, 100.0, "safety", 8.0, False, 2.0),
    ParamInfo(
        25,
        "max_wheel_rate_rps",
        "safety.max_wheel_rate_rps",
        "rad/s",
        1.0,
        10000.0,
        "safety",
        300.0,
        False,
        75.0,
    ),
    ParamInfo(26, "imu_stuck_ticks", "safety.imu_stuck_ticks", "ticks", 2.0, 100000.0, "safety", 25.0, True, 6.25),
    ParamInfo(27, "imu_stuck_rad", "safety.imu_stuck_rad", "rad", 1e-06, 1.0, "safety", 0.01, False, 0.0025),
    ParamInfo(28, "imu_jump_rad", "safety.imu_jump_rad", "rad", 0.0001, 1.0, "safety", 0.02, False, 0.005),
    ParamInfo(29, "imu_jump_ticks", "safety.imu_jump_ticks", "ticks", 1.0, 1000.0, "safety", 1.0, True, 0.25),
    ParamInfo(30, "imu_jump_window", "safety.imu_jump_window", "ticks", 1.0, 100000.0, "safety", 50.0, True, 12.5),
    ParamInfo(
        31,
        "encoder_window_ticks",
        "safety.encoder_window_ticks",
        "ticks",
        2.0,
        100000.0,
        "safety",
        50.0,
        True,
        12.5,
    ),
    ParamInfo(
        32,
        "encoder_mismatch_rad",
        "safety.encoder_mismatch_rad",
        "rad",
        0.0001,
        10.0,
        "safety",
        0.05,
        False,
        0.0125,
    ),
    ParamInfo(33, "encoder_slip_pause_s", "safety.encoder_slip_pause_s", "s", 0.0, 60.0, "safety", 2.0, False, 0.5),
    ParamInfo(34, "driver_torque_min_nm", "safety.driver_torque_min_nm", "N m", 0.0, 100.0, "safety", 1.0, False, 0.25),
    ParamInfo(
        35,
        "driver_torque_frames",
        "safety.driver_torque_frames",
        "frames",
        1.0,
        1000.0,
        "safety",
        4.0,
        True,
        1.0,
    ),
    ParamInfo(36, "max_refused_ticks", "safety.max_refused_ticks", "ticks", 0.0, 100000.0, "safety", 5.0, True, 1.25),
    ParamInfo(37, "ride_through_s", "safety.ride_through_s", "s", 0.0, 0.1, "safety", 0.025, False, 0.00625),
    ParamInfo(
        38,
        "imu_pitch_accel_max_radps2",
        "safety.imu_pitch_accel_max_radps2",
        "rad/s^2",
        0.0,
        10000.0,
        "safety",
        110.0,
        False,
        27.5,
    ),
    ParamInfo(39, "rate_hz", "controller.rate_hz", "Hz", 10.0, 10000.0, "restart", 500.0, False, 125.0),
    ParamInfo(
        40,
        "encoder_counts_per_rev",
        "controller.encoder_counts_per_rev",
        "counts",
        1.0,
        16777216.0,
        "restart",
        16384.0,
        True,
        4096.0,
    ),
    ParamInfo(
        41,
        "observer_bandwidth_radps",
        "controller.observer_bandwidth_radps",
        "rad/s",
        0.1,
        1000.0,
        "restart",
        10.0,
        False,
        2.5,
    ),
    ParamInfo(
        42,
        "derivative_cutoff_hz",
        "controller.derivative_cutoff_hz",
        "Hz",
        0.1,
        None,
        "restart",
        30.0,
        False,
        7.5,
    ),
    ParamInfo(43, "velocity_cutoff_hz", "controller.velocity_cutoff_hz", "Hz", 0.1, None, "restart", 25.0, False, 6.25),
    ParamInfo(44, "accel_cutoff_hz", "controller.accel_cutoff_hz", "Hz", 0.1, None, "restart", 20.0, False, 5.0),
    ParamInfo(
        45,
        "theta_ref_pitch_row_tau_s",
        "controller.theta_ref_pitch_row_tau_s",
        "s",
        0.0,
        60.0,
        "restart",
        0.0,
        False,
        0.0,
    ),
    ParamInfo(46, "slip_threshold_mps", "controller.slip_threshold_mps", "m/s", 0.0, 10.0, "restart", 0.0, False, 0.0),
    ParamInfo(47, "slip_hold_s", "controller.slip_hold_s", "s", 0.0, 10.0, "restart", 0.1, False, 0.025),
    ParamInfo(48, "slip_leak_s", "controller.slip_leak_s", "s", 0.01, 60.0, "restart", 0.3, False, 0.075),
    ParamInfo(49, "slip_imu_height_m", "controller.slip_imu_height_m", "m", -2.0, 2.0, "restart", 0.1, False, 0.025),
    ParamInfo(50, "slip_rollback_s", "controller.slip_rollback_s", "s", 0.0, 1.0, "restart", 0.05, False, 0.0125),
)

_BY_NAME = {p.name: p for p in PARAMS}


def by_name(name: str) -> ParamInfo:
    """The parameter named ``name`` (the field name, or the DBC's upper-case name); KeyError."""
    p = _BY_NAME.get(name.lower())
    if p is None:
        raise KeyError(name)
    return p


def by_id(param_id: int) -> ParamInfo:
    """The parameter with id ``param_id``; KeyError."""
    if not 0 <= param_id < len(PARAMS):
        raise KeyError(param_id)
    return PARAMS[param_id]


def table_crc(params: tuple[ParamInfo, ...] = PARAMS) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of the table's lines
    ``id|name|unit|lo|hi|change`` (floats as repr, an unbounded end empty), the FwParams_TableCrc."""
    crc = 0xFFFF
    for p in params:
        lo = "" if p.lo is None else repr(p.lo)
        hi = "" if p.hi is None else repr(p.hi)
        for b in f"{p.id}|{p.name}|{p.unit}|{lo}|{hi}|{p.change}\n".encode():
            crc ^= b << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def max_step(p: ParamInfo, value_in_force: float) -> float:
    """The largest change of ``p`` one request may make while BALANCING, in its unit."""
    s = STEP_FRACTION * abs(value_in_force)
    return s if s > p.step_floor else p.step_floor


#: table_crc() of PARAMS
TABLE_CRC = 0x7F46
