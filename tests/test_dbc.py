"""dbc/twip.dbc: loads strictly, and follows the project's layout rules."""

from __future__ import annotations

from pathlib import Path

import pytest

from hal.dbc import DBC_PATH, DbcError, load_database

NODES = {"FW", "DRV_R", "DRV_L", "IMU", "HOST", "SIM"}

EXPECTED_IDS = {
    "Sync": 0x010,
    "MotorCmd_R": 0x020,
    "MotorCmd_L": 0x021,
    "MotorFb_R": 0x030,
    "MotorFb_L": 0x031,
    "ImuMotion": 0x040,
    "ImuAccel": 0x041,
    "DriveCmd": 0x050,
    "MotorStatus_R": 0x090,
    "MotorStatus_L": 0x091,
    "FwStatus": 0x100,
    "FwTiming": 0x101,
    "FwCounters": 0x102,
    "TelemRef": 0x110,
    "TelemDist": 0x111,
    "TelemTorque": 0x112,
    "ParamReq": 0x320,
    "ParamAns": 0x321,
    "FwParams": 0x322,
    "TruthPose": 0x600,
    "TruthVel": 0x601,
    "TruthTerrain": 0x602,
    "TruthTorque": 0x603,
    "TruthDist": 0x604,
    "SimSerial": 0x605,
    "Heartbeat_FW": 0x701,
    "Heartbeat_DRV_R": 0x711,
    "Heartbeat_DRV_L": 0x712,
    "Heartbeat_IMU": 0x721,
    "Heartbeat_SIM": 0x731,
    "Heartbeat_HOST": 0x751,
}
E2E_MESSAGES = {
    "MotorCmd_R",
    "MotorCmd_L",
    "MotorFb_R",
    "MotorFb_L",
    "ImuMotion",
    "ImuAccel",
    "DriveCmd",
    "ParamReq",
    "ParamAns",
}
#: frames sent on an event, not on a cycle (no GenMsgCycleTime): the parameter request and answer
EVENT_MESSAGES = {"ParamReq", "ParamAns"}
#: IEEE float32 signals (SIG_VALTYPE_): a parameter's value in its own unit
FLOAT_SIGNALS = {"ParamReq_Value", "ParamAns_Value"}
ENUM_SIGNALS = {
    "MotorCmd_R_Mode",
    "MotorCmd_L_Mode",
    "MotorFb_R_State",
    "MotorFb_L_State",
    "ImuMotion_Status",
    "DriveCmd_Mode",
    "FwStatus_State",
    "FwStatus_Fault",
    "FwStatus_Mode",
    "ParamReq_Op",
    "ParamReq_Id",
    "ParamAns_Result",
    "ParamAns_Id",
    *(f"Heartbeat_{n}_State" for n in NODES),
}


@pytest.fixture(scope="module")
def db():
    return load_database()


def test_dbc_path_is_the_repo_file():
    assert DBC_PATH == Path(__file__).resolve().parent.parent / "dbc" / "twip.dbc"
    assert DBC_PATH.is_file()


def test_message_table(db):
    assert {m.name: m.frame_id for m in db.messages} == EXPECTED_IDS
    assert {n.name for n in db.nodes} == NODES


def test_every_message_is_classic_8_byte_standard_id(db):
    for m in db.messages:
        assert m.length == 8, m.name
        assert not m.is_extended_frame and m.frame_id < 0x800, m.name
        assert not m.is_fd and not m.is_multiplexed(), m.name
        assert m.comment, f"{m.name} has no comment"
        assert m.senders and set(m.senders) <= NODES, m.name
        assert bool(m.cycle_time) == (m.name not in EVENT_MESSAGES), f"{m.name}: GenMsgCycleTime {m.cycle_time}"


def test_every_signal_is_documented_and_intel(db):
    for m in db.messages:
        for s in m.signals:
            where = f"{m.name}.{s.name}"
            assert s.name.startswith(m.name + "_"), where
            assert s.byte_order == "little_endian", where
            assert s.is_float == (s.name in FLOAT_SIGNALS), where
            assert s.comment, f"{where} has no comment"
            assert s.unit, f"{where} has no unit"
            assert s.minimum is not None and s.maximum is not None, where
            assert s.receivers and set(s.receivers) <= NODES, where
            assert m.senders[0] not in s.receivers, f"{where}: sender receives itself"
            # min/max representable in the field
            lo_raw = -(1 << (s.length - 1)) if s.is_signed else 0
            hi_raw = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            tol = abs(s.scale) * 1e-6
            assert s.minimum >= lo_raw * s.scale + s.offset - tol, where
            assert s.maximum <= hi_raw * s.scale + s.offset + tol, where


def test_e2e_messages_have_crc_and_alive_first(db):
    for m in db.messages:
        names = {s.name for s in m.signals}
        has = f"{m.name}_Crc" in names
        assert has == (m.name in E2E_MESSAGES), m.name
        if has:
            crc = m.get_signal_by_name(f"{m.name}_Crc")
            alive = m.get_signal_by_name(f"{m.name}_Alive")
            assert (crc.start, crc.length, crc.is_signed) == (0, 8, False)
            assert (alive.start, alive.length, alive.is_signed) == (8, 4, False)


def test_enums_have_value_tables_within_range(db):
    seen = set()
    for m in db.messages:
        for s in m.signals:
            if s.name in ENUM_SIGNALS:
                seen.add(s.name)
                assert s.choices, f"{s.name} has no VAL_ table"
                assert all(s.minimum <= k <= s.maximum for k in s.choices), s.name
    assert seen == ENUM_SIGNALS
    fw = db.get_message_by_name("FwStatus")
    assert dict(fw.get_signal_by_name("FwStatus_State").choices)[3] == "BALANCING"
    assert dict(fw.get_signal_by_name("FwStatus_Fault").choices)[1] == "TIP_OVER"
    assert list(dict(db.get_message_by_name("DriveCmd").get_signal_by_name("DriveCmd_Mode").choices).values()) == [
        "PID",
        "NDOB",
        "NDOB_PITCHREF",
    ]


def test_priorities_and_reserved_ranges(db):
    ids = EXPECTED_IDS
    per_tick = ["Sync", "MotorCmd_R", "MotorCmd_L", "MotorFb_R", "MotorFb_L", "ImuMotion"]
    assert [ids[n] for n in per_tick] == sorted(ids[n] for n in per_tick)
    assert ids["Sync"] == min(ids.values())
    control = max(ids[n] for n in per_tick + ["DriveCmd"])
    for m in db.messages:
        if m.name.startswith(("Fw", "Telem", "MotorStatus")):
            assert m.frame_id > control, m.name
        if m.name.startswith("Truth"):
            assert 0x600 <= m.frame_id <= 0x6FF and m.senders == ["SIM"], m.name
        if m.name.startswith("Heartbeat_"):
            node = m.name[len("Heartbeat_") :]
            assert m.senders == [node] and m.frame_id >= 0x700, m.name
    assert max(ids.values()) < 0x800


def test_drive_cmd_may_come_from_host_or_simulator(db):
    assert db.get_message_by_name("DriveCmd").senders == ["HOST", "SIM"]


def test_missing_file_raises_dbc_error(tmp_path):
    p = tmp_path / "nope.dbc"
    with pytest.raises(DbcError) as ei:
        load_database(p)
    assert str(p) in str(ei.value) and "not found" in str(ei.value)


def test_syntax_error_names_the_line(tmp_path):
    text = DBC_PATH.read_text().replace("SG_ Sync_Tick : 0|32@1+", "SG_ Sync_Tick : 0|32@1+ oops", 1)
    p = tmp_path / "bad.dbc"
    p.write_text(text)
    with pytest.raises(DbcError) as ei:
        load_database(p)
    msg = str(ei.value)
    assert str(p) in msg and "line" in msg


def test_strict_overlap_is_an_error(tmp_path):
    text = DBC_PATH.read_text().replace("SG_ Sync_PeriodUs : 32|16", "SG_ Sync_PeriodUs : 24|16", 1)
    p = tmp_path / "overlap.dbc"
    p.write_text(text)
    with pytest.raises(DbcError, match="overlapping"):
        load_database(p)


def test_directory_is_an_error(tmp_path):
    with pytest.raises(DbcError):
        load_database(tmp_path)
