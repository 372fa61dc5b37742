"""Protocol values, one source: the DBC's value tables (``VAL_`` in ``dbc/twip.dbc``) as enums.

The enums are :mod:`hal.protocol_enums`, generated from the DBC by ``python -m hal.protocol_gen``
and checked in (an editor and mypy see ``FwState.BALANCING``; importing them parses no DBC);
``tests/test_protocol.py`` regenerates the text from the DBC and compares, so a DBC change that the
file does not follow fails. Every state, fault code, drive state, IMU status, controller mode and
NMT state that the firmware, the simulator and the tools compare or send comes from here; a
value table that is missing or that two frames give differently (the right and left drives) is an
error of the generator, naming the signal.

The hot path compares plain ints: each enum's members are ints (``IntEnum``), and the modules
that test a state every tick bind the members they need to module-level names once (e.g.
``BALANCING = int(FwState.BALANCING)`` in :mod:`firmware_py.safety`).

Not in the DBC, because they are no signal values: the E2E check results (:class:`hal.e2e.E2EStatus`,
AUTOSAR Profile 1's names) and which feedback frames a tick collected (:class:`Feedback`).
"""

from __future__ import annotations

from enum import IntFlag

from .protocol_enums import (
    ControlMode,
    DriveMode,
    DriveState,
    Fault,
    FwState,
    ImuStatus,
    NmtState,
    ParamOp,
    ParamResult,
)

__all__ = [
    "FwState",
    "Fault",
    "DriveState",
    "DriveMode",
    "ImuStatus",
    "ControlMode",
    "NmtState",
    "ParamOp",
    "ParamResult",
    "Feedback",
    "fault_text",
]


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
