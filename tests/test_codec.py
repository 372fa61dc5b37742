"""hal.codec: the compiled codecs equal cantools (the reference), byte for byte."""

from __future__ import annotations

import gc
import math
import random
import struct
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
    # ParamReq: 5a | alive 3 + op SET 1<<4 = 0x13 | id 0 | seq 7 | 1.5 as float32 LE = 0x3FC00000
    (
        "ParamReq",
        {"Crc": 90, "Alive": 3, "Op": "SET", "Id": "KP_VEL_NMS_PER_M", "Seq": 7, "Value": 1.5},
        "5a1300070000c03f",
    ),
    # ParamAns: 11 | alive 9 + APPLIED 1<<4 = 0x19 | id 1 | seq 200 | -2.25 = 0xC0100000
    (
        "ParamAns",
        {"Crc": 17, "Alive": 9, "Result": "APPLIED", "Id": "KI_VEL_NM_PER_M", "Seq": 200, "Value": -2.25},
        "111901c8000010c0",
    ),
    ("FwParams", {"Changes": 3, "Refused": 258, "Dropped": 65535, "TableCrc": 0x1234}, "03000201ffff3412"),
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
    ("SimSerial", {"Bytes": 16909060, "Tick": 43}, "040302012b000000"),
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
    # NaN == NaN here: a float32 signal decodes arbitrary bytes to NaN, in cantools as in ours
    return a == b or abs(a - b) <= tol or (a != a and b != b)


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
    # a float32 signal's raw values are float32 numbers (an integer above 2^24 is not one)
    raws = [
        draw(st.floats(s.raw_min, s.raw_max, width=32) if s.is_float else st.integers(s.raw_min, s.raw_max))
        for s in codec.signals
    ]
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
        if codec.signals[i].is_float:  # float32 rounds to the nearest: half an ulp, 2^-24 relative
            assert abs(v - vals[i]) <= max(abs(vals[i]) * 2.0**-24, 2.0**-149)
        else:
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
        assert close(raws[i], DB.decode_message(name, data, decode_choices=False, scaling=False)[sig], 0.0)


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


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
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
        (
            'BO_ 1 Mixed: 8 A\n SG_ Mixed_B : 7|16@0+ (1,0) [0|65535] "" B\n SG_ Mixed_L : 16|16@1+ (1,0) [0|0] "" B\n',
            "mixes little-endian and big-endian",
        ),
        ('BO_ 2 Long: 12 A\n SG_ Long_S : 0|16@1+ (1,0) [0|65535] "" B\n', "length 12"),
        (
            'BO_ 3 Mux: 8 A\n SG_ Mux_M M : 0|8@1+ (1,0) [0|255] "" B\n SG_ Mux_S m0 : 8|8@1+ (1,0) [0|255] "" B\n',
            "multiplexed",
        ),
        ('BO_ 4 Flt: 8 A\n SG_ Flt_S : 4|32@1- (1,0) [0|0] "" B\n\nSIG_VALTYPE_ 4 Flt_S : 1;\n', "byte-aligned"),
        ('BO_ 7 Half: 8 A\n SG_ Half_S : 0|16@1- (1,0) [0|0] "" B\n\nSIG_VALTYPE_ 7 Half_S : 1;\n', "16-bit float"),
        (
            'BO_ 8 E2e4: 4 A\n SG_ E2e4_Crc : 0|8@1+ (1,0) [0|255] "" B\n SG_ E2e4_Alive : 8|4@1+ (1,0) [0|15] "" B\n',
            "8-byte frame",
        ),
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


# --- float signals, big-endian signals, short frames ---------------------------------------------

FLT_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]

# ODrive CANSimple-like (node 0): little-endian float32 signals, a 4-byte frame, floats mixed with
# scaled integers, a ranged and scaled float, a float64, a big-endian float and a frame of 0 bytes.
FLOAT_DBC = (
    _HDR
    + """
BO_ 14 Axis0_Set_Input_Torque: 4 Host
 SG_ Input_Torque : 0|32@1- (1,0) [0|0] "Nm" Axis0

BO_ 9 Axis0_Get_Encoder_Estimates: 8 Axis0
 SG_ Pos_Estimate : 0|32@1- (1,0) [0|0] "rev" Host
 SG_ Vel_Estimate : 32|32@1- (1,0) [0|0] "rev/s" Host

BO_ 12 Axis0_Set_Input_Pos: 8 Host
 SG_ Input_Pos : 0|32@1- (1,0) [0|0] "rev" Axis0
 SG_ Vel_FF : 32|16@1- (0.001,0) [-32.768|32.767] "rev/s" Axis0
 SG_ Torque_FF : 48|16@1- (0.001,0) [-32.768|32.767] "Nm" Axis0

BO_ 20 Ranged: 8 Host
 SG_ Scaled : 0|32@1- (0.5,10) [-100|100] "" Axis0
 SG_ Limited : 32|32@1- (1,0) [-10|10] "Nm" Axis0

BO_ 21 Wide: 8 Host
 SG_ Dbl : 0|64@1- (1,0) [0|0] "" Axis0

BO_ 22 Gaps: 7 Host
 SG_ A : 0|12@1+ (1,0) [0|4095] "" Axis0
 SG_ F : 16|32@1- (-0.25,0) [0|0] "" Axis0
 SG_ B : 48|8@1- (1,0) [-128|127] "" Axis0

BO_ 23 BigFloat: 6 Host
 SG_ F : 7|32@0- (1,0) [0|0] "" Axis0
 SG_ N : 39|16@0+ (1,0) [0|65535] "" Axis0

BO_ 24 Empty: 0 Host

SIG_VALTYPE_ 14 Input_Torque : 1;
SIG_VALTYPE_ 9 Pos_Estimate : 1;
SIG_VALTYPE_ 9 Vel_Estimate : 1;
SIG_VALTYPE_ 12 Input_Pos : 1;
SIG_VALTYPE_ 20 Scaled : 1;
SIG_VALTYPE_ 20 Limited : 1;
SIG_VALTYPE_ 21 Dbl : 2;
SIG_VALTYPE_ 22 F : 1;
SIG_VALTYPE_ 23 F : 1;
"""
)

# CubeMars AK-series MIT mode: big-endian 16/12-bit fields. Command: P_des bytes 0-1, V_des byte 2
# and the high nibble of byte 3, Kp the low nibble of byte 3 and byte 4, Kd byte 5 and the high
# nibble of byte 6, T_ff the low nibble of byte 6 and byte 7. Reply (6 bytes): motor ID byte 0,
# position bytes 1-2, velocity byte 3 + high nibble of byte 4, current low nibble of byte 4 + byte 5.
# Plus signed big-endian fields across bytes in a 5-byte frame, with a one-byte signal declared
# little-endian, and a big-endian message with E2E fields.
BE_DBC = (
    _HDR
    + f"""
BO_ 1 AK_MitCmd: 8 Host
 SG_ P_des : 7|16@0+ ({25 / 65535!r},-12.5) [-12.5|12.5] "rad" AK
 SG_ V_des : 23|12@0+ ({100 / 4095!r},-50) [-50|50] "rad/s" AK
 SG_ Kp : 27|12@0+ ({500 / 4095!r},0) [0|500] "" AK
 SG_ Kd : 47|12@0+ ({5 / 4095!r},0) [0|5] "" AK
 SG_ T_ff : 51|12@0+ ({36 / 4095!r},-18) [-18|18] "Nm" AK

BO_ 2 AK_MitReply: 6 AK
 SG_ Id : 7|8@0+ (1,0) [0|255] "" Host
 SG_ P : 15|16@0+ ({25 / 65535!r},-12.5) [-12.5|12.5] "rad" Host
 SG_ V : 31|12@0+ ({100 / 4095!r},-50) [-50|50] "rad/s" Host
 SG_ I : 35|12@0+ ({36 / 4095!r},-18) [-18|18] "A" Host

BO_ 3 BeSigned: 5 Host
 SG_ Flag : 4|4@1+ (1,0) [0|15] "" AK
 SG_ S12 : 3|12@0- (0.1,0) [-204.8|204.7] "" AK
 SG_ S20 : 23|20@0- (1,0) [-524288|524287] "" AK
 SG_ U4 : 35|4@0+ (1,0) [0|15] "" AK

BO_ 4 BeE2e: 8 Host
 SG_ BeE2e_Crc : 7|8@0+ (1,0) [0|255] "" AK
 SG_ BeE2e_Alive : 11|4@0+ (1,0) [0|15] "" AK
 SG_ BeE2e_X : 23|24@0- (1,0) [-8388608|8388607] "" AK
"""
)

FDB = cantools.database.load_string(FLOAT_DBC, database_format="dbc", strict=True)
BDB = cantools.database.load_string(BE_DBC, database_format="dbc", strict=True)
EXTRA = [(FDB, m.name) for m in FDB.messages] + [(BDB, m.name) for m in BDB.messages]
EXTRA_IDS = [n for _, n in EXTRA]


def same(a, b):
    """Equal numbers, NaN equal to NaN."""
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def test_extra_layouts_compile_with_per_message_length_and_byte_order():
    fc, bc = CodecSet(FDB), CodecSet(BDB)
    assert {c.name: c.length for c in fc} == {m.name: m.length for m in FDB.messages}
    assert fc["Axis0_Set_Input_Torque"].length == 4 and fc["Gaps"].length == 7 and fc["Empty"].length == 0
    assert all(c.byte_order == "little_endian" for c in fc if c.name != "BigFloat")
    assert fc["BigFloat"].byte_order == "big_endian"
    assert all(c.byte_order == "big_endian" for c in bc)
    for c in list(fc) + list(bc):
        assert c.msg.dlc == c.length and len(c.msg.data) == c.length
    t = fc["Axis0_Set_Input_Torque"].signals[0]
    assert t.is_float and t.byte_offset == 0 and t.struct_format == "<f" and t.raw_max == FLT_MAX
    assert fc["Wide"].signals[0].struct_format == "<d"
    assert fc["BigFloat"].signals[0].struct_format == ">f"
    # the CubeMars command: LSB positions in the big-endian word int.from_bytes(data, 'big')
    assert [s.start for s in bc["AK_MitCmd"].signals] == [48, 36, 24, 12, 0]
    assert bc["BeE2e"].has_e2e and (bc["BeE2e"].crc_index, bc["BeE2e"].alive_index) == (0, 1)


# (database, message, raw values in signal order, expected bytes): computed by hand.
EXTRA_GOLDEN = [
    # 1.5 = 0x3FC00000 as float32, little-endian in a 4-byte frame
    (FDB, "Axis0_Set_Input_Torque", [1.5], "0000c03f"),
    # -2.0 = 0xC0000000, 0.25 = 0x3E800000
    (FDB, "Axis0_Get_Encoder_Estimates", [-2.0, 0.25], "000000c00000803e"),
    # 1.0 = 0x3F800000 | -1000 = 0xFC18 | 500 = 0x01F4
    (FDB, "Axis0_Set_Input_Pos", [1.0, -1000, 500], "0000803f18fcf401"),
    # 0xABC in bits 0..11 (bits 12..15 zero) | 0.5 = 0x3F000000 at byte 2 | -2 = 0xFE at byte 6
    (FDB, "Gaps", [0xABC, 0.5, -2], "bc0a0000003ffe"),
    # 1.5 big-endian at byte 0 | 0x1234 big-endian at bytes 4-5
    (FDB, "BigFloat", [1.5, 0x1234], "3fc000001234"),
    (FDB, "Empty", [], ""),
    # P A1B2 | V C3D | Kp 4E5 | Kd F67 | T 89A: bytes A1 B2 C3 (D<<4|4) E5 F6 (7<<4|8) 9A
    (BDB, "AK_MitCmd", [0xA1B2, 0xC3D, 0x4E5, 0xF67, 0x89A], "a1b2c3d4e5f6789a"),
    (BDB, "AK_MitCmd", [0xFFFF, 0, 0xFFF, 0, 0xFFF], "ffff000fff000fff"),
    # Id 05 | P 1234 | V 567 | I 89A: bytes 05 12 34 56 (7<<4|8) 9A
    (BDB, "AK_MitReply", [5, 0x1234, 0x567, 0x89A], "05123456789a"),
    # Flag 0xA high nibble of byte 0 | S12 0x123: low nibble of byte 0 + byte 1 | S20 0x89ABC (negative,
    # -0x76544): bytes 2, 3 and the high nibble of byte 4 | U4 3: low nibble of byte 4
    (BDB, "BeSigned", [0xA, 0x123, 0x89ABC - (1 << 20), 3], "a12389abc3"),
]


@pytest.mark.parametrize("db, name, raws, hexdata", EXTRA_GOLDEN, ids=[f"{g[1]}-{g[3]}" for g in EXTRA_GOLDEN])
def test_extra_golden_bytes(db, name, raws, hexdata):
    expected = bytes.fromhex(hexdata)
    c = MessageCodec(db.get_message_by_name(name))
    buf = bytearray(c.length)
    c.encode_raw_into(buf, *raws)
    assert bytes(buf) == expected
    assert c.decode_raw(expected) == raws
    phys = [s.to_physical(r) for s, r in zip(c.signals, raws)]
    c.encode_into(buf, *phys)
    assert bytes(buf) == expected and c.clamps == 0
    assert bytes(c.encode(*phys).data) == expected
    names = c.signal_names
    assert db.encode_message(name, dict(zip(names, raws)), scaling=False) == expected
    ref = db.decode_message(name, expected, decode_choices=False)
    assert all(same(a, ref[n]) or abs(a - ref[n]) <= 1e-12 for a, n in zip(c.decode(expected), names))
    for n, r in zip(names, raws):
        assert c.get_raw(expected, n) == r
        other = bytearray(expected)
        c.set_raw(other, n, 0)
        c.set_raw(other, n, r)
        assert bytes(other) == expected


def test_be_golden_fields_are_where_the_layout_says():
    """The CubeMars command fields, read back by hand from the bytes (not via cantools)."""
    c = MessageCodec(BDB.get_message_by_name("AK_MitCmd"))
    rng = random.Random(7)
    buf = bytearray(8)
    for _ in range(200):
        p, v, kp, kd, t = rng.getrandbits(16), *(rng.getrandbits(12) for _ in range(4))
        c.encode_raw_into(buf, p, v, kp, kd, t)
        b = buf
        assert (b[0] << 8 | b[1], b[2] << 4 | b[3] >> 4, (b[3] & 15) << 8 | b[4]) == (p, v, kp)
        assert (b[5] << 4 | b[6] >> 4, (b[6] & 15) << 8 | b[7]) == (kd, t)


def _random_in_range(rng, s):
    """A physical value of a signal within its range: on the raw grid, off it, or an edge."""
    k = rng.random()
    if s.is_float:
        lo, hi = s.to_physical(s.raw_min), s.to_physical(s.raw_max)
        lo, hi = min(lo, hi), max(lo, hi)
        if s.minimum is None and s.maximum is None:
            if k < 0.4:  # any finite float of the type, exactly representable
                n = s.length // 8
                while True:
                    x = struct.unpack("<f" if n == 4 else "<d", rng.randbytes(n))[0]
                    if math.isfinite(x):
                        return s.to_physical(x)
            if k < 0.5:
                return rng.choice([0.0, -0.0, 1e-45, -1e-40, 1.0, s.to_physical(s.raw_min), s.to_physical(s.raw_max)])
            return rng.uniform(-1e6, 1e6) * rng.choice([1e-6, 1.0, 1e20])
        if k < 0.1:
            return rng.choice([s.minimum, s.maximum])
        return rng.uniform(max(lo, s.minimum), min(hi, s.maximum))
    raw = rng.randint(s.raw_min, s.raw_max)
    if k < 0.1:
        raw = rng.choice([s.raw_min, s.raw_max])
    if s.identity or k < 0.5:
        return s.to_physical(raw)
    lo, hi = sorted((s.to_physical(s.raw_min), s.to_physical(s.raw_max)))
    return rng.uniform(lo, hi)


@pytest.mark.parametrize("db, name", EXTRA, ids=EXTRA_IDS)
def test_extra_encode_equals_cantools(db, name):
    c, r = MessageCodec(db.get_message_by_name(name)), MessageCodec(db.get_message_by_name(name), "raise")
    rng = random.Random(name)
    buf, strict_buf = bytearray(c.length), bytearray(c.length)
    for _ in range(400):
        vals = [_random_in_range(rng, s) for s in c.signals]
        c.encode_into(buf, *vals)
        ref = db.encode_message(name, dict(zip(c.signal_names, vals)), scaling=True, strict=True)
        assert bytes(buf) == ref, vals
        r.encode_into(strict_buf, *vals)
        assert strict_buf == buf
        assert bytes(c.encode(*vals).data) == ref
        raws = c.decode_raw(buf)
        again = bytearray(c.length)
        c.encode_raw_into(again, *raws)
        assert again == buf
        dec = db.decode_message(name, ref, decode_choices=False)
        for s, ours in zip(c.signals, c.decode(buf)):
            assert same(ours, dec[s.name]), s.name
            if s.is_float:  # rounding of the raw value: half an ulp, or of the least denormal
                eps, tiny = (2.0**-24, 2.0**-150) if s.length == 32 else (2.0**-53, 0.0)
                v = vals[s.index]
                tol = (abs(v - s.offset) * eps + tiny * abs(s.scale)) * (1 + 1e-9) + abs(v) * 2.0**-52
            else:  # half an LSB
                tol = abs(s.scale) / 2 * (1 + 1e-9)
            assert abs(ours - vals[s.index]) <= tol, s.name
    assert c.clamps == 0


@pytest.mark.parametrize("db, name", EXTRA, ids=EXTRA_IDS)
def test_extra_decode_equals_cantools(db, name):
    c = MessageCodec(db.get_message_by_name(name))
    rng = random.Random(name)
    patterns = [bytes(c.length), b"\xff" * c.length, bytes([0x7F, 0xC0] * 4)[: c.length]]
    for data in patterns + [rng.randbytes(c.length) for _ in range(400)]:
        ref = db.decode_message(name, data, decode_choices=False, scaling=True)
        raw_ref = db.decode_message(name, data, decode_choices=False, scaling=False)
        vals, raws = c.decode(data), c.decode_raw(bytearray(data))
        for i, n in enumerate(c.signal_names):
            assert same(vals[i], ref[n]), (n, data.hex())
            assert type(vals[i]) is type(ref[n]), n
            assert same(raws[i], raw_ref[n]), n
            assert same(c.get_raw(data, n), raw_ref[n]), n


def _clamp_cases(s):
    """(out-of-range physical value, the physical value cantools encodes as its clamp)."""
    lo, hi = sorted((s.to_physical(s.raw_min), s.to_physical(s.raw_max)))
    if s.is_float:
        lo = lo if s.minimum is None else s.minimum
        hi = hi if s.maximum is None else s.maximum
    span = hi - lo
    nan_to = s.to_physical(0.0 if s.raw_min <= 0 <= s.raw_max else s.raw_min)
    cases = [(math.inf, hi), (-math.inf, lo), (math.nan, nan_to)]
    if span < 1e300:
        cases += [(hi + span, hi), (lo - span, lo), (hi + 1e6 * span, hi), (lo - 1e6 * span, lo)]
    elif s.length == 32:  # beyond float32 (cantools would give inf for these)
        cases += [(1e39 * max(1.0, abs(s.scale)), hi), (-1e39 * max(1.0, abs(s.scale)), lo)]
    if s.is_float and s.maximum is not None:
        tol = abs(s.scale) * 1e-6
        cases += [(s.maximum + 2 * tol, s.maximum), (s.minimum - 2 * tol, s.minimum)]
    return cases


@pytest.mark.parametrize("db, name", [e for e in EXTRA if e[1] != "Empty"], ids=[n for n in EXTRA_IDS if n != "Empty"])
def test_extra_clamp_and_raise(db, name):
    c, r = MessageCodec(db.get_message_by_name(name)), MessageCodec(db.get_message_by_name(name), "raise")
    mids = [s.to_physical(round((s.raw_min + s.raw_max) / 2) if not s.is_float else 0.0) for s in c.signals]
    mids = [m if not s.is_float or s.lo_bound <= m <= s.hi_bound else s.minimum for s, m in zip(c.signals, mids)]
    buf = bytearray(c.length)
    for s in c.signals:
        names = c.signal_names
        for bad, to in _clamp_cases(s):
            vals = list(mids)
            vals[s.index] = bad
            before = c.clamps
            c.encode_into(buf, *vals)
            assert c.clamps == before + 1, (s.name, bad)
            vals[s.index] = to
            assert bytes(buf) == db.encode_message(name, dict(zip(names, vals)), strict=True), (s.name, bad)
            with pytest.raises(EncodeRangeError, match=s.name):
                vals[s.index] = bad
                r.encode_into(buf, *vals)
        # the range ends (and, for floats, within cantools' tolerance) are no clamps and no errors
        ends = [s.minimum, s.maximum] if s.minimum is not None else []
        if s.is_float and s.maximum is not None:
            tol = abs(s.scale) * 1e-6
            ends += [s.maximum + tol / 2, s.minimum - tol / 2]
        for v in ends:
            vals = list(mids)
            vals[s.index] = v
            before = c.clamps
            c.encode_into(buf, *vals)
            assert c.clamps == before, (s.name, v)
            assert bytes(buf) == db.encode_message(name, dict(zip(names, vals)), strict=True)
            r.encode_into(buf, *vals)


def test_float_clamp_policy():
    """Clamp mode sends no NaN nor infinity: NaN is 0.0, +-inf and beyond-float32 saturate."""
    c = MessageCodec(FDB.get_message_by_name("Axis0_Set_Input_Torque"))
    buf = bytearray(4)
    for v, out in [(math.nan, 0.0), (math.inf, FLT_MAX), (-math.inf, -FLT_MAX), (1e39, FLT_MAX), (-5e38, -FLT_MAX)]:
        c.encode_into(buf, v)
        assert c.decode(buf)[0] == out
    assert c.clamps == 5
    c.encode_into(buf, 1.1)  # in range: rounded to float32, no clamp
    assert c.decode(buf)[0] == f32(1.1) and c.clamps == 5
    c.encode_into(buf, 7)  # an int is accepted
    assert c.decode(buf) == [7.0]
    lim = MessageCodec(FDB.get_message_by_name("Ranged"))
    buf = bytearray(8)
    lim.encode_into(buf, 250.0, math.nan)
    assert lim.decode(buf) == [100.0, 0.0] and lim.clamps == 2
    lim.encode_into(buf, -math.inf, -11)
    assert lim.decode(buf) == [-100.0, -10.0] and lim.clamps == 4
    r = MessageCodec(FDB.get_message_by_name("Axis0_Set_Input_Torque"), "raise")
    for bad in (math.nan, math.inf, -1e39):
        with pytest.raises(EncodeRangeError):
            r.encode_into(bytearray(4), bad)


def test_short_and_empty_frames():
    c = MessageCodec(FDB.get_message_by_name("Axis0_Set_Input_Torque"))
    m = c.encode(-0.5)
    assert m.dlc == 4 and bytes(m.data) == struct.pack("<f", -0.5)
    assert c.decode(bytes(m.data)) == [-0.5]
    for bad in (bytes(8), bytes(3), b""):
        with pytest.raises(DecodeLengthError, match=f"{len(bad)}-byte payload, expected 4"):
            c.decode(bad)
        with pytest.raises(DecodeLengthError):
            c.decode_raw(bad)
    assert c.encode_dict({"Input_Torque": 2.0}) == bytearray(struct.pack("<f", 2.0))
    big = bytearray(b"\xee" * 8)  # a longer buffer: only the frame's bytes are written
    c.encode_into(big, 2.0)
    assert big == bytearray(struct.pack("<f", 2.0) + b"\xee" * 4)
    e = MessageCodec(FDB.get_message_by_name("Empty"))
    assert e.encode().dlc == 0 and e.decode(b"") == [] and e.encode_dict({}) == bytearray()
    with pytest.raises(DecodeLengthError):
        e.decode(b"\x00")
    r = MessageCodec(BDB.get_message_by_name("AK_MitReply"))
    with pytest.raises(DecodeLengthError, match="8-byte payload, expected 6"):
        r.decode(bytes(8))


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
def test_extra_hot_path_does_not_grow_the_heap():
    cmd = MessageCodec(BDB.get_message_by_name("AK_MitCmd"))
    pos = MessageCodec(FDB.get_message_by_name("Axis0_Set_Input_Pos"))
    est = MessageCodec(FDB.get_message_by_name("Axis0_Get_Encoder_Estimates"))
    b8 = bytearray(8)
    data = bytes.fromhex("000000c00000803e")

    def run(n):
        for i in range(n):
            cmd.encode_into(b8, 1.0, -2.0, 50.0, 1.0, i * 1e-3)
            cmd.decode(b8)
            pos.encode_into(b8, i * 0.5, 0.25, -0.125)
            pos.decode(b8)
            est.decode(data)

    run(1000)
    gc.collect()
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        run(20000)
        after = sys.getallocatedblocks()
    finally:
        gc.enable()
    assert after - before < 50
