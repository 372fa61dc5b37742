"""Protocol values have one source, the DBC's value tables (hal/protocol.py), and decoded frames
are unpacked by name against the DBC's signal order (MessageCodec.require_fields)."""

from __future__ import annotations

import re
from pathlib import Path

import cantools
import pytest

from firmware_py import safety as S
from hal import protocol as P
from hal import protocol_gen as G
from hal.codec import CodecError, CodecSet
from hal.dbc import load_database

ROOT = Path(__file__).resolve().parent.parent

_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 16 M1: 8 A
 SG_ M1_State : 0|8@1+ (1,0) [0|255] "" B
 SG_ M1_Tick : 8|8@1+ (1,0) [0|255] "" B
BO_ 17 M2: 8 A
 SG_ M2_State : 0|8@1+ (1,0) [0|255] "" B
VAL_ 16 M1_State 0 "OFF" 1 "ON" ;
VAL_ 17 M2_State 0 "OFF" 2 "ON" ;
"""


def test_the_enums_are_the_dbcs_value_tables():
    db = load_database()
    for enum, msg, sig in (
        (P.FwState, "FwStatus", "FwStatus_State"),
        (P.Fault, "FwStatus", "FwStatus_Fault"),
        (P.DriveState, "MotorFb_L", "MotorFb_L_State"),
        (P.ImuStatus, "ImuMotion", "ImuMotion_Status"),
        (P.NmtState, "Heartbeat_HOST", "Heartbeat_HOST_State"),
    ):
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices
        assert {m.value: m.name for m in enum} == {int(k): str(v) for k, v in choices.items()}, enum
    # the firmware's ints are those values
    assert (S.BOOT, S.READY, S.BALANCING, S.FAULT) == (
        P.FwState.BOOT,
        P.FwState.READY,
        P.FwState.BALANCING,
        P.FwState.FAULT,
    )
    assert S.F_IMU_TIMEOUT == P.Fault.IMU_TIMEOUT and S.FAULT_NAMES[S.F_IMU_TIMEOUT] == "imu timeout"
    assert P.fault_text(99) == "unknown fault 99"


def test_a_missing_or_disagreeing_value_table_is_an_error(tmp_path):
    db = cantools.database.load_string(_DBC, database_format="dbc")
    assert G.value_table(db, "M1", "M1_State") == {"OFF": 0, "ON": 1}
    with pytest.raises(KeyError, match="M1_Tick: no value table"):
        G.value_table(db, "M1", "M1_Tick")
    with pytest.raises(ValueError, match="M2_State: value table differs"):
        G.same_table(db, (("M1", "M1_State"), ("M2", "M2_State")))


def test_the_checked_in_enums_are_what_the_dbc_generates():
    """hal/protocol_enums.py is generated (python -m hal.protocol_gen): regenerating it from
    dbc/twip.dbc gives the same text, so the DBC stays the one source."""
    assert G.TARGET.read_text() == G.render(load_database()), "run: python -m hal.protocol_gen"
    # and a changed value table changes the text (the comparison can fail)
    db = load_database()
    db.get_message_by_name("FwStatus").get_signal_by_name("FwStatus_State").choices[9] = "NEW_STATE"
    assert "NEW_STATE = 9" in G.render(db) and G.render(db) != G.TARGET.read_text()


def test_require_fields_names_both_orders():
    codecs = CodecSet.from_dbc()
    codecs["MotorFb_R"].require_fields("Crc", "Alive", "State", "Position", "Velocity", "Tick")
    with pytest.raises(CodecError, match="MotorFb_R: signals are Crc, Alive, State, Position, Velocity, Tick"):
        codecs["MotorFb_R"].require_fields("Crc", "Alive", "Position", "State", "Velocity", "Tick")


# Literal protocol values outside hal/protocol.py: a state, fault, status or mode compared with, or
# set to, a bare number, or a constant for one (STATE_STOPPED = 4). The same as this grep, from the
# repository's top (it prints nothing):
#   grep -rnE "\b(state|fault|status|mode)[]\"']*\s*(==|!=|>=|<=|>|<)\s*[0-9]|\b(state|status|mode)\s*=\s*[0-9]" \
#     -i --include=*.py firmware_py hal sim_bus tools | grep -v "hal/protocol.py\|<< \|# checked against the DBC"
#   grep -rnE "\b([A-Z]+_)*(STATE|MODE|DRV|NMT|FAULT)(_[A-Z]+)*\s*=\s*[0-9]" --include=*.py \
#     firmware_py hal sim_bus tools \
#     | grep -v "hal/protocol.py\|<< \|# checked against the DBC"
_LITERAL = re.compile(
    r"\b(state|fault|status|mode)[]\"']*\s*(==|!=|>=|<=|>|<)\s*[0-9]"
    r"|\b(state|status|mode)\s*=\s*[0-9]",
    re.IGNORECASE,
)
_CONSTANT = re.compile(r"\b([A-Z]+_)*(STATE|MODE|DRV|NMT|FAULT)(_[A-Z]+)*\s*=\s*[0-9]")


def _allowed(line: str) -> bool:
    # bit masks of the MotorStatus_*_Faults bit field (a DBC comment, not a value table), and the
    # controller core's mode numbers (the core imports only math; firmware_py/loop.py checks them
    # against the DBC's DriveCmd_Mode table at import)
    return "<< " in line or "# checked against the DBC" in line


def test_no_protocol_literal_outside_the_enum_module():
    hits = []
    for pkg in ("firmware_py", "hal", "sim_bus", "tools"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path.name in ("protocol.py", "protocol_enums.py") and pkg == "hal":
                continue  # the enum module and its generated enums
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if (_LITERAL.search(code) or _CONSTANT.search(code)) and not _allowed(line):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "protocol values as literals (use hal.protocol):\n" + "\n".join(hits)
