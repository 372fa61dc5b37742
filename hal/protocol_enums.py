"""The DBC's value tables as enums: generated from dbc/twip.dbc by ``python -m hal.protocol_gen``.

Do not edit: change the DBC and run the generator (tests/test_protocol.py fails until the two agree).
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "FwState",
    "Fault",
    "DriveState",
    "DriveMode",
    "ImuStatus",
    "ControlMode",
    "ParamOp",
    "ParamResult",
    "NmtState",
]


class FwState(IntEnum):
    """The firmware's state machine (FwStatus_State)."""

    BOOT = 0
    WAIT_DEVICES = 1
    READY = 2
    BALANCING = 3
    FAULT = 4
    ESTOP = 5


class Fault(IntEnum):
    """Why the firmware is in FAULT (FwStatus_Fault); NONE when it is not."""

    NONE = 0
    TIP_OVER = 1
    FEEDBACK_TIMEOUT = 2
    IMU_TIMEOUT = 3
    EXCEPTION = 4
    NON_FINITE_INPUT = 5
    E2E_ERROR = 6
    HOST_TIMEOUT = 7
    DRIVER_FAULT = 8
    DEADLINE_OVERRUN = 9
    BAD_CONFIG = 10
    HEARTBEAT_TIMEOUT = 11
    IMU_IMPLAUSIBLE = 12
    ENCODER_IMPLAUSIBLE = 13
    DRIVER_NO_TORQUE = 14
    TX_REFUSED = 15


class DriveState(IntEnum):
    """A drive's own state (MotorFb_R/L_State): OFF, TORQUE, WATCHDOG_TRIPPED, FAULT."""

    OFF = 0
    TORQUE = 1
    WATCHDOG_TRIPPED = 2
    FAULT = 3


class DriveMode(IntEnum):
    """What the firmware asks of a drive (MotorCmd_R/L_Mode): OFF, TORQUE."""

    OFF = 0
    TORQUE = 1


class ImuStatus(IntEnum):
    """The IMU's status (ImuMotion_Status)."""

    OK = 0
    INIT = 1
    SATURATED = 2
    FAULT = 3


class ControlMode(IntEnum):
    """The controller mode (DriveCmd_Mode and FwStatus_Mode)."""

    PID = 0
    NDOB = 1
    NDOB_PITCHREF = 2


class ParamOp(IntEnum):
    """What a parameter request asks (ParamReq_Op): GET, SET, LIST."""

    GET = 0
    SET = 1
    LIST = 2


class ParamResult(IntEnum):
    """What became of a parameter request (ParamAns_Result)."""

    OK = 0
    APPLIED = 1
    OUT_OF_RANGE = 2
    NOT_ALLOWED_IN_STATE = 3
    UNKNOWN = 4
    E2E_REJECTED = 5
    STEP_TOO_LARGE = 6
    RESTART_REQUIRED = 7
    BUSY = 8
    END_OF_LIST = 9


class NmtState(IntEnum):
    """CANopen NMT state in every heartbeat (Heartbeat_*_State)."""

    BOOT = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127
