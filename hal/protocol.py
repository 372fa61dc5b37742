"""Protocol values, one source: the DBC's value tables (``VAL_`` in ``dbc/twip.dbc``) as enums.

Loaded once, when this module is imported (start-up, never in a tick), with cantools
(:func:`hal.dbc.default_database`, the same parse the default codecs compile). Every state, fault
code, drive state, IMU status, controller mode and NMT state that the firmware, the simulator and
the tools compare or send comes from here; a
value table that is missing or that two frames give differently (the right and left drives) is an
error at import, naming the signal.

The hot path compares plain ints: each enum's members are ints (``IntEnum``), and the modules
that test a state every tick bind the members they need to module-level names once (e.g.
``BALANCING = int(FwState.BALANCING)`` in :mod:`firmware_py.safety`).

Not in the DBC, because they are no signal values: the E2E check results (:class:`hal.e2e.E2EStatus`,
AUTOSAR Profile 1's names) and which feedback frames a tick collected (:class:`Feedback`).
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from .dbc import default_database

__all__ = [
    "FwState",
    "Fault",
    "DriveState",
    "DriveMode",
    "ImuStatus",
    "ControlMode",
    "NmtState",
    "Feedback",
    "fault_text",
    "value_table",
]


def value_table(db, message: str, signal: str) -> dict[str, int]:
    """``{NAME: value}`` of one signal's value table in ``db``; KeyError naming the signal if it
    has none."""
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    if not sig.choices:
        raise KeyError(f"{signal}: no value table (VAL_) in the DBC")
    return {str(name): int(value) for value, name in sorted(sig.choices.items())}


def _same(db, message_signals) -> dict[str, int]:
    tables = [value_table(db, m, s) for m, s in message_signals]
    for (_m, s), t in zip(message_signals[1:], tables[1:]):
        if t != tables[0]:
            raise ValueError(f"{s}: value table differs from {message_signals[0][1]}'s: {t} != {tables[0]}")
    return tables[0]


_db = default_database()

#: The firmware's state machine (FwStatus_State).
FwState = IntEnum("FwState", value_table(_db, "FwStatus", "FwStatus_State"))
#: Why the firmware is in FAULT (FwStatus_Fault); NONE when it is not.
Fault = IntEnum("Fault", value_table(_db, "FwStatus", "FwStatus_Fault"))
#: A drive's own state (MotorFb_R/L_State): OFF, TORQUE, WATCHDOG_TRIPPED, FAULT.
DriveState = IntEnum("DriveState", _same(_db, (("MotorFb_R", "MotorFb_R_State"), ("MotorFb_L", "MotorFb_L_State"))))
#: What the firmware asks of a drive (MotorCmd_R/L_Mode): OFF, TORQUE.
DriveMode = IntEnum("DriveMode", _same(_db, (("MotorCmd_R", "MotorCmd_R_Mode"), ("MotorCmd_L", "MotorCmd_L_Mode"))))
#: The IMU's status (ImuMotion_Status).
ImuStatus = IntEnum("ImuStatus", value_table(_db, "ImuMotion", "ImuMotion_Status"))
#: The controller mode (DriveCmd_Mode and FwStatus_Mode).
ControlMode = IntEnum("ControlMode", _same(_db, (("DriveCmd", "DriveCmd_Mode"), ("FwStatus", "FwStatus_Mode"))))
#: CANopen NMT state in every heartbeat (Heartbeat_*_State).
NmtState = IntEnum(
    "NmtState",
    _same(
        _db, tuple((f"Heartbeat_{n}", f"Heartbeat_{n}_State") for n in ("FW", "DRV_R", "DRV_L", "IMU", "SIM", "HOST"))
    ),
)
del _db


class Feedback(IntFlag):
    """The feedback frames a tick collected (bits): both drives and the IMU make it complete."""

    NONE = 0
    MOTOR_R = 1
    MOTOR_L = 2
    IMU = 4
    ALL = 7


def fault_text(code: int) -> str:
    """A fault code as the status line prints it: the DBC name in lower case ("imu timeout")."""
    try:
        return Fault(code).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown fault {code}"
