"""Writes :mod:`hal.protocol_enums` from the DBC's value tables (``VAL_`` in ``dbc/twip.dbc``).

    python -m hal.protocol_gen           # rewrite hal/protocol_enums.py
    python -m hal.protocol_gen --check   # exit 1 (and say which) if the file is not what the DBC gives

The enums are checked in as source, as ODrive checks in the ``enums.py`` it generates from its own
spec: an editor and mypy see ``FwState.BALANCING``, and importing them parses no DBC.
``tests/test_protocol.py`` holds the file to the DBC (regenerating it gives the same text), so the
DBC stays the one source. A value table that is missing, or that two frames give differently (the
right and left drives), is an error here, naming the signal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["ENUMS", "value_table", "same_table", "render", "TARGET", "main"]

#: the generated module's path
TARGET = Path(__file__).resolve().with_name("protocol_enums.py")

#: (enum name, its doc line, the (message, signal) pairs whose value tables it is: all the same)
ENUMS: tuple[tuple[str, str, tuple[tuple[str, str], ...]], ...] = (
    ("FwState", "The firmware's state machine (FwStatus_State).", (("FwStatus", "FwStatus_State"),)),
    ("Fault", "Why the firmware is in FAULT (FwStatus_Fault); NONE when it is not.", (("FwStatus", "FwStatus_Fault"),)),
    (
        "DriveState",
        "A drive's own state (MotorFb_R/L_State): OFF, TORQUE, WATCHDOG_TRIPPED, FAULT.",
        (("MotorFb_R", "MotorFb_R_State"), ("MotorFb_L", "MotorFb_L_State")),
    ),
    (
        "DriveMode",
        "What the firmware asks of a drive (MotorCmd_R/L_Mode): OFF, TORQUE.",
        (("MotorCmd_R", "MotorCmd_R_Mode"), ("MotorCmd_L", "MotorCmd_L_Mode")),
    ),
    ("ImuStatus", "The IMU's status (ImuMotion_Status).", (("ImuMotion", "ImuMotion_Status"),)),
    (
        "ControlMode",
        "The controller mode (DriveCmd_Mode and FwStatus_Mode).",
        (("DriveCmd", "DriveCmd_Mode"), ("FwStatus", "FwStatus_Mode")),
    ),
    ("ParamOp", "What a parameter request asks (ParamReq_Op): GET, SET, LIST.", (("ParamReq", "ParamReq_Op"),)),
    (
        "ParamResult",
        "What became of a parameter request (ParamAns_Result).",
        (("ParamAns", "ParamAns_Result"),),
    ),
    (
        "NmtState",
        "CANopen NMT state in every heartbeat (Heartbeat_*_State).",
        tuple((f"Heartbeat_{n}", f"Heartbeat_{n}_State") for n in ("FW", "DRV_R", "DRV_L", "IMU", "SIM", "HOST")),
    ),
)


def value_table(db: Any, message: str, signal: str) -> dict[str, int]:
    """``{NAME: value}`` of one signal's value table in ``db``, by value; KeyError naming the signal
    if it has none."""
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    if not sig.choices:
        raise KeyError(f"{signal}: no value table (VAL_) in the DBC")
    return {str(name): int(value) for value, name in sorted(sig.choices.items())}


def same_table(db: Any, message_signals: tuple[tuple[str, str], ...]) -> dict[str, int]:
    """The value table the signals share; ValueError naming the one that differs."""
    tables = [value_table(db, m, s) for m, s in message_signals]
    for (_m, s), t in zip(message_signals[1:], tables[1:]):
        if t != tables[0]:
            raise ValueError(f"{s}: value table differs from {message_signals[0][1]}'s: {t} != {tables[0]}")
    return tables[0]


def render(db: Any) -> str:
    """The text of hal/protocol_enums.py for ``db``."""
    out = [
        '"""The DBC\'s value tables as enums: generated from dbc/twip.dbc by ``python -m hal.protocol_gen``.',
        "",
        "Do not edit: change the DBC and run the generator (tests/test_protocol.py fails until the two agree).",
        '"""',
        "",
        "from __future__ import annotations",
        "",
        "from enum import IntEnum",
        "",
    ]
    names = [f'"{name}"' for name, _doc, _sigs in ENUMS]
    line = "__all__ = [" + ", ".join(names) + "]"
    # as ruff format writes it: one line when it fits in 120 characters, else one name a line
    out += [line] if len(line) <= 120 else ["__all__ = [", *(f"    {n}," for n in names), "]"]
    for name, doc, sigs in ENUMS:
        table = same_table(db, sigs)
        out += ["", "", f"class {name}(IntEnum):", f'    """{doc}"""', ""]
        out += [f"    {member} = {value}" for member, value in table.items()]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hal.protocol_gen", description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="only compare the checked-in file with the DBC")
    args = ap.parse_args(argv)
    from .dbc import default_database

    text = render(default_database())
    if args.check:
        if TARGET.read_text() != text:
            print(f"{TARGET}: not what dbc/twip.dbc gives: run python -m hal.protocol_gen", file=sys.stderr)
            return 1
        print(f"{TARGET}: as dbc/twip.dbc gives")
        return 0
    TARGET.write_text(text)
    print(f"wrote {TARGET}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
