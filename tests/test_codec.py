"""hal.codec: the compiled codecs equal cantools (the reference), byte for byte."""

from __future__ import annotations

import gc
import math
import sys

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.codec import CodecError, CodecSet, DecodeLengthError, EncodeRangeError, MessageCodec
from hal.dbc import load_database

DB = load_database()
CODECS = CodecSet(DB)
RAISING = CodecSet(DB, range_mode="raise")
NAMES = [m.name for m in DB.messages]

HYP = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# (message, {signal suffix: physical value or choice name}, expected bytes): written from the
# DBC by hand-checked cantools output (e.g. MotorCmd_R: a5 | alive 7 + mode 1<<4 = 0x17 |
# -1234 = 0xFB2E little-endian | 4660 = 0x1234 little-endian).
GOLDEN = [
    ("Sync", {"Tick": 123456789, "PeriodUs": 2000}, "15cd5b07d0070000"),
    ("MotorCmd_R", {"Crc": 165, "Alive": 7, "Mode": "TORQUE", "TorqueCmd": -1.234, "Tick": 4660}, "a5172efb34120000"),
    ("MotorCmd_L", {"Crc": 0, "Alive": 15, "Mode": "OFF", "TorqueCmd": 0.5, "Tick": 65535}, "000ff401ffff0000"),
    (
        "MotorFb_R",
        {"Crc": 60, "Alive": 1, "State": "TORQUE", "Position": -16384, "Velocity": 12.34, "Tick": 200},
        "3c1100c0ffd204c8",
    ),
    (
        "MotorFb_L",
        {"Crc": 255, "Alive": 14, "State": "WATCHDOG_TRIPPED", "Position": 8388607, "Velocity": -327.68, "Tick": 0},
        "ff2effff7f008000",
    ),
    (
        "ImuMotion",
        {"Crc": 18, "Alive": 3, "Status": "OK", "Pitch": 0.0523, "PitchRate": -0.25, "YawRate": 1.5, "Tick": 77},
        "12c382c0e077174d",
    ),
    (
        "ImuAccel",
        {"Crc": 52, "Alive": 4, "AccX": 0.51, "AccY": -0.02, "AccZ": 9.81, "Roll": -0.0125},
        "343403fc7ff538ff",
    ),
    (
        "DriveCmd",
        {
            "Crc": 86,
            "Alive": 5,
            "Mode": "NDOB_PITCHREF",
            "Enable": 1,
            "EStop": 0,
            "VelRef": 0.8,
            "YawRateRef": -0.3,
            "FaultReset": 0,
        },
        "56652003d4fe0000",
    ),
    (
        "MotorStatus_R",
        {"TorqueMeas": 1.2, "Faults": 33, "BusVoltage": 24.35, "Temperature": 41, "Tick": 1000},
        "b00421830929e803",
    ),
    (
        "MotorStatus_L",
        {"TorqueMeas": -0.001, "Faults": 0, "BusVoltage": 23.9, "Temperature": -5, "Tick": 1001},
        "ffff005609fbe903",
    ),
    (
        "FwStatus",
        {
            "State": "BALANCING",
            "Fault": "NONE",
            "Mode": "NDOB",
            "Enabled": 1,
            "Tick": 5000,
            "Overruns": 3,
            "MissedFb": 12,
        },
        "0350881303000c00",
    ),
    (
        "FwTiming",
        {"LatenessP50Us": 45, "LatenessP99Us": 310, "LatenessMaxUs": 1250, "PeriodJitterUs": 95},
        "2d003601e2045f00",
    ),
    (
        "FwCounters",
        {
            "CrcErrors": 1,
            "SeqErrors": 2,
            "Repeated": 3,
            "Timeouts": 4,
            "BadFrames": 5,
            "SomeLost": 6,
            "AsinClamps": 700,
        },
        "010203040506bc02",
    ),
    ("TelemRef", {"ThetaRef": -0.0312, "VelRef": 0.75, "VelEst": 0.731, "PitchEst": -0.0298}, "c8feee02db02d6fe"),
    ("TelemDist", {"D1": -3.5, "D2": 0.42, "D3": -0.07, "Tick": 42}, "a2fe2a00f9ff2a00"),
    ("TelemTorque", {"TorqueR": 2.345, "TorqueL": 2.301, "CompR": 0.612, "CompL": 0.598}, "2909fd0864025602"),
    ("TruthPose", {"X": 12.3456, "Pitch": -0.0301, "Yaw": 3.1415}, "40e20100d3feb77a"),
    ("TruthVel", {"Vel": 0.742, "PitchRate": -0.011, "YawRate": 0.0, "Tick": 43}, "e602f5ff00002b00"),
    ("TruthTerrain", {"Slope": 0.0873, "S": 12.4012, "Z": 1.08}, "69036ce401006c00"),
    ("TruthTorque", {"TorqueR": 2.3, "TorqueL": 2.25, "SimTime": 86000000}, "fc08ca0880412005"),
    ("TruthDist", {"D1": -3.43, "D2": 0.45, "D3": 0.0, "Tick": 43}, "a9fe2d0000002b00"),
    ("Heartbeat_FW", {"State": "OPERATIONAL", "Counter": 17}, "0511000000000000"),
    ("Heartbeat_DRV_R", {"State": "PRE_OPERATIONAL", "Counter": 0}, "7f00000000000000"),
    ("Heartbeat_DRV_L", {"State": "STOPPED", "Counter": 65535}, "04ffff0000000000"),
    ("Heartbeat_IMU", {"State": "BOOT", "Counter": 1}, "0001000000000000"),
    ("Heartbeat_SIM", {"State": "OPERATIONAL", "Counter": 300}, "052c010000000000"),
    ("Heartbeat_HOST", {"State": "OPERATIONAL", "Counter": 2}, "0502000000000000"),
]


def full(name, short):
    return {f"{name}_{k}": v for k, v in short.items()}


def lsb(codec, i):
    return abs(codec.signals[i].scale)


def close(a, b, tol):
    return a == b or abs(a - b) <= tol


def test_golden_covers_every_message():
    assert sorted(g[0] for g in GOLDEN) == sorted(NAMES)


@pytest.mark.parametrize("name, short, hexdata", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_golden_both_directions(name, short, hexdata):
    expected = bytes.fromhex(hexdata)
    codec = CODECS[name]
    values = full(name, short)
    # encode: ours and cantools' give the golden bytes
    assert bytes(codec.encode_dict(values)) == expected
    assert DB.encode_message(name, values, scaling=True, strict=True) == expected
    # decode: ours and cantools' give back the values (enums by name)
    ours = codec.decode_dict(expected, choices=True)
    ref = DB.decode_message(name, expected, decode_choices=True)
    for sig, v in values.items():
        i = codec.index[sig]
        if isinstance(v, str):
            assert ours[sig] == v and str(ref[sig]) == v
        else:
            assert close(ours[sig], v, lsb(codec, i) / 2 + 1e-12), sig
            assert close(ours[sig], ref[sig], 1e-9), sig


def test_codecset_lookup_and_layout():
    assert len(CODECS) == len(NAMES)
    c = CODECS["MotorCmd_R"]
    assert CODECS.by_id[0x020] is c and CODECS[0x020] is c and "MotorCmd_R" in CODECS
    assert c.frame_id == 0x020 and c.name == "MotorCmd_R" and c.length == 8
    assert c.signal_names == tuple(s.name for s in DB.get_message_by_name("MotorCmd_R").signals)
    assert c.msg.arbitration_id == 0x020 and not c.msg.is_extended_id and c.msg.dlc == 8
    assert isinstance(c.msg.data, bytearray) and len(c.msg.data) == 8
    assert c.has_e2e and c.crc_index == 0 and c.alive_index == 1
    assert not CODECS["Sync"].has_e2e
    assert [x.frame_id for x in CODECS] == sorted(x.frame_id for x in CODECS)


# --- property tests against cantools -------------------------------------------------------------


@st.composite
def raw_frames(draw):
    """A message and raw values within each signal's DBC range."""
    name = draw(st.sampled_from(NAMES))
    codec = CODECS[name]
    raws = [draw(st.integers(s.raw_min, s.raw_max)) for s in codec.signals]
    return codec, raws


@HYP
@given(raw_frames())
def test_encode_equals_cantools(frame):
    codec, raws = frame
    phys = [s.to_physical(r) for s, r in zip(codec.signals, raws)]
    buf = bytearray(8)
    codec.encode_into(buf, *phys)
    ref = DB.encode_message(codec.name, dict(zip(codec.signal_names, phys)), scaling=True, strict=False)
    assert bytes(buf) == ref
    assert DB.encode_message(codec.name, dict(zip(codec.signal_names, raws)), scaling=False, strict=False) == ref
    assert codec.clamps == 0
    strict_buf = bytearray(8)
    RAISING[codec.name].encode_into(strict_buf, *phys)  # in range: no error, same bytes
    assert strict_buf == buf
    # raw path and round trip
    raw_buf = bytearray(8)
    codec.encode_raw_into(raw_buf, *raws)
    assert raw_buf == buf
    assert codec.decode_raw(buf) == raws
    back = codec.decode(buf)
    for i, (a, b) in enumerate(zip(back, phys)):
        assert close(a, b, 1e-9 * max(1.0, abs(b))), codec.signal_names[i]
    # the reusable message path writes the same bytes into msg.data
    assert bytes(codec.encode(*phys).data) == ref


@st.composite
def physical_frames(draw):
    """A message and arbitrary (off-grid) physical floats within each signal's range."""
    name = draw(st.sampled_from(NAMES))
    codec = CODECS[name]
    vals = []
    for s in codec.signals:
        lo, hi = s.to_physical(s.raw_min), s.to_physical(s.raw_max)
        vals.append(draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False)))
    return codec, vals


@HYP
@given(physical_frames())
def test_rounding_matches_cantools(frame):
    codec, vals = frame
    buf = bytearray(8)
    codec.encode_into(buf, *vals)
    ref = DB.encode_message(codec.name, dict(zip(codec.signal_names, vals)), scaling=True, strict=False)
    assert bytes(buf) == ref
    for i, v in enumerate(codec.decode(buf)):
        assert abs(v - vals[i]) <= lsb(codec, i) / 2 * (1 + 1e-9)


@HYP
@given(st.sampled_from(NAMES), st.binary(min_size=8, max_size=8))
def test_decode_equals_cantools(name, data):
    codec = CODECS[name]
    ref = DB.decode_message(name, data, decode_choices=False, scaling=True)
    vals = codec.decode(data)
    raws = codec.decode_raw(bytearray(data))
    for i, sig in enumerate(codec.signal_names):
        assert close(vals[i], ref[sig], 1e-9 * max(1.0, abs(ref[sig]))), sig
        assert type(vals[i]) is type(ref[sig]), sig
        assert raws[i] == DB.decode_message(name, data, decode_choices=False, scaling=False)[sig]


# --- range handling -----------------------------------------------------------------------------


def test_clamp_counts_and_saturates():
    c = CodecSet(DB)["MotorCmd_R"]
    buf = bytearray(8)
    c.encode_into(buf, 0, 0, 1, 100.0, 70000)  # torque and tick beyond range
    assert c.clamps == 2
    d = c.decode(buf)
    assert d[3] == pytest.approx(32.767) and d[4] == 65535
    c.encode_into(buf, 0, 0, 1, -math.inf, -5)
    assert c.clamps == 4
    assert c.decode(buf)[3] == pytest.approx(-32.768) and c.decode(buf)[4] == 0
    c.encode_into(buf, 0, 0, 9, math.nan, 1)  # Mode beyond its DBC max 1, NaN torque -> 0
    assert c.clamps == 6
    assert c.decode(buf)[2] == 1 and c.decode(buf)[3] == 0.0
    # exactly the range ends and sub-LSB excess are not clamps
    c.encode_into(buf, 255, 15, 1, 32.767, 65535)
    c.encode_into(buf, 0, 0, 0, -32.768 - 0.0004, 0)
    assert c.clamps == 6


def test_raise_mode_matches_cantools_strict():
    c = RAISING["MotorCmd_R"]
    buf = bytearray(8)
    c.encode_into(buf, 0, 0, 1, 32.767, 65535)
    for bad in (32.768 + 1e-3, math.nan, math.inf):
        with pytest.raises(EncodeRangeError, match="MotorCmd_R_TorqueCmd"):
            c.encode_into(buf, 0, 0, 1, bad, 0)
    with pytest.raises(cantools.database.EncodeError):
        DB.encode_message(
            "MotorCmd_R",
            {
                "MotorCmd_R_Crc": 0,
                "MotorCmd_R_Alive": 0,
                "MotorCmd_R_Mode": 1,
                "MotorCmd_R_TorqueCmd": 32.768 + 1e-3,
                "MotorCmd_R_Tick": 0,
            },
        )
    with pytest.raises(EncodeRangeError):
        RAISING["Sync"].encode_into(buf, -1, 2000)
    with pytest.raises(ValueError):
        CodecSet(DB, range_mode="wrap")


def test_decode_rejects_wrong_length():
    with pytest.raises(DecodeLengthError, match="7-byte"):
        CODECS["Sync"].decode(bytes(7))
    with pytest.raises(DecodeLengthError):
        CODECS["Sync"].decode_raw(bytes(9))


def test_preallocated_state_is_reused():
    c = CodecSet(DB)["ImuMotion"]
    v1 = c.decode(bytes(8))
    v2 = c.decode(bytes.fromhex("12c382c0e077174d"))
    assert v1 is v2 is c.values
    data = c.msg.data
    m = c.encode(0, 1, 0, 0.1, 0.2, 0.3, 5)
    assert m is c.msg and m.data is data


def test_raw_access_for_e2e_fields():
    c = CODECS["MotorFb_R"]
    buf = bytearray(bytes.fromhex("3c1100c0ffd204c8"))
    assert c.get_raw(buf, "MotorFb_R_Position") == -16384
    assert c.get_raw(buf, c.alive_index) == 1
    c.set_raw(buf, c.alive_index, 0xA)
    c.set_raw(buf, c.crc_index, 0x99)
    c.set_raw(buf, "MotorFb_R_Position", -2)
    d = c.decode_dict(buf, choices=True)
    assert d["MotorFb_R_Alive"] == 10 and d["MotorFb_R_Crc"] == 0x99
    assert d["MotorFb_R_Position"] == -2 and d["MotorFb_R_State"] == "TORQUE"
    assert d["MotorFb_R_Velocity"] == pytest.approx(12.34) and d["MotorFb_R_Tick"] == 200


def test_encode_dict_errors():
    c = CODECS["Sync"]
    with pytest.raises(KeyError, match="missing"):
        c.encode_dict({"Sync_Tick": 1})
    with pytest.raises(KeyError, match="unknown"):
        c.encode_dict({"Sync_Tick": 1, "Sync_PeriodUs": 2, "Sync_Nope": 3})
    with pytest.raises(KeyError):
        CODECS["FwStatus"].encode_dict(
            full(
                "FwStatus",
                {"State": "FLYING", "Fault": 0, "Mode": 0, "Enabled": 0, "Tick": 0, "Overruns": 0, "MissedFb": 0},
            )
        )


def test_hot_path_does_not_grow_the_heap():
    c = CodecSet(DB)["MotorFb_R"]
    buf = bytearray(8)
    data = bytes.fromhex("3c1100c0ffd204c8")
    enc, dec = c.encode_into, c.decode
    for _ in range(1000):  # warm up
        enc(buf, 1, 2, 1, 1000, 1.5, 9)
        dec(data)
    gc.collect()
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        for i in range(20000):
            enc(buf, 1, i & 15, 1, i, 1.5, i & 255)
            dec(buf)
        after = sys.getallocatedblocks()
    finally:
        gc.enable()
    assert after - before < 50


# --- unsupported layouts are refused when compiling --------------------------------------------

_HDR = 'VERSION ""\nNS_ :\nBS_:\nBU_: A B\n'


def _one(body: str):
    return cantools.database.load_string(_HDR + body, database_format="dbc", strict=True).messages[0]


@pytest.mark.parametrize(
    "body, match",
    [
        ('BO_ 1 Big: 8 A\n SG_ Big_S : 7|16@0+ (1,0) [0|65535] "" B\n', "big-endian"),
        ('BO_ 2 Short: 4 A\n SG_ Short_S : 0|16@1+ (1,0) [0|65535] "" B\n', "length 4"),
        (
            'BO_ 3 Mux: 8 A\n SG_ Mux_M M : 0|8@1+ (1,0) [0|255] "" B\n SG_ Mux_S m0 : 8|8@1+ (1,0) [0|255] "" B\n',
            "multiplexed",
        ),
        ('BO_ 4 Flt: 8 A\n SG_ Flt_S : 0|32@1- (1,0) [0|0] "" B\n\nSIG_VALTYPE_ 4 Flt_S : 1;\n', "float"),
        ('BO_ 5 Half: 8 A\n SG_ Half_Crc : 0|8@1+ (1,0) [0|255] "" B\n', "E2E needs both"),
        (
            'BO_ 6 Odd: 8 A\n SG_ Odd_Crc : 0|8@1+ (1,0) [0|255] "" B\n SG_ Odd_Alive : 12|4@1+ (1,0) [0|15] "" B\n',
            "8\\|4",
        ),
    ],
)
def test_unsupported_layouts_raise_codec_error(body, match):
    with pytest.raises(CodecError, match=match):
        MessageCodec(_one(body))
