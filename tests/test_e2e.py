"""hal.e2e: CRC-8 SAE J1850 vectors, protect layout, and every receiver classification."""

from __future__ import annotations

import gc
import sys

import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.codec import CodecSet
from hal.dbc import load_database
from hal.e2e import (
    CRC8_TABLE,
    VALID,
    E2EChecker,
    E2EProtector,
    E2EStatus,
    crc8_sae_j1850,
    e2e_crc,
    protect,
)

DB = load_database()
CODECS = CodecSet(DB)
HYP = settings(max_examples=150, deadline=None)

# AUTOSAR SWS CRC Library, CRC8 (SAE J1850) example results
AUTOSAR_VECTORS = [
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
]


@pytest.mark.parametrize("hexdata, crc", AUTOSAR_VECTORS)
def test_autosar_crc8_vectors(hexdata, crc):
    assert crc8_sae_j1850(bytes.fromhex(hexdata)) == crc


def test_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_table_is_the_bitwise_polynomial():
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        assert CRC8_TABLE[i] == c


@HYP
@given(st.binary(min_size=8, max_size=8), st.integers(0, 0x7FF))
def test_e2e_crc_definition(data, data_id):
    """CRC over [id lo, id hi] + bytes 1..7, checked against an independent implementation."""
    ref = Crc8SaeJ1850.calc(bytes([data_id & 0xFF, data_id >> 8]) + data[1:])
    assert e2e_crc(data, data_id) == ref == crc8_sae_j1850(bytes([data_id & 0xFF, data_id >> 8]) + data[1:])


@HYP
@given(st.binary(min_size=8, max_size=8), st.integers(0, 63), st.integers(0, 15))
def test_any_single_bit_error_is_detected(data, bit, alive):
    buf = bytearray(data)
    protect(buf, 0x030, alive)
    buf[bit // 8] ^= 1 << (bit % 8)
    chk = E2EChecker(0x030)
    assert chk.check(buf) is E2EStatus.WRONG_CRC


def test_protect_layout():
    c = CODECS["MotorCmd_R"]
    buf = c.encode_dict(
        {
            "MotorCmd_R_Crc": 0,
            "MotorCmd_R_Alive": 0,
            "MotorCmd_R_Mode": 1,
            "MotorCmd_R_TorqueCmd": -1.234,
            "MotorCmd_R_Tick": 4660,
        }
    )
    crc = protect(buf, c.frame_id, 0x1B)  # alive taken mod 16
    d = c.decode_dict(buf)
    assert d["MotorCmd_R_Alive"] == 0xB and d["MotorCmd_R_Mode"] == 1  # high nibble kept
    assert d["MotorCmd_R_Crc"] == crc == buf[0] == e2e_crc(buf, 0x020)
    assert d["MotorCmd_R_TorqueCmd"] == pytest.approx(-1.234)
    # cantools sees the same fields
    ref = DB.decode_message("MotorCmd_R", bytes(buf))
    assert ref["MotorCmd_R_Crc"] == crc and ref["MotorCmd_R_Alive"] == 0xB
    # the data ID is part of the CRC: the same payload on another ID fails
    assert E2EChecker(0x021).check(buf) is E2EStatus.WRONG_CRC
    assert E2EChecker(0x020).check(buf) is E2EStatus.INITIAL


def frames(data_id, alives, payload=b"\x00\x10\x22\x33\x44\x55\x66\x77"):
    out = []
    for a in alives:
        b = bytearray(payload)
        protect(b, data_id, a)
        out.append(bytes(b))
    return out


def test_classification_sequence():
    chk = E2EChecker(0x040, max_delta=2)
    f = frames(0x040, [0, 1, 1, 3, 7, 8, 15, 0])
    S = E2EStatus
    got = [chk.check(x) for x in f]
    assert got == [S.INITIAL, S.OK, S.REPEATED, S.OK_SOME_LOST, S.WRONG_SEQUENCE, S.OK, S.WRONG_SEQUENCE, S.OK]
    assert chk.counts[S.OK] == 3 and chk.counts[S.REPEATED] == 1
    assert chk.counts[S.OK_SOME_LOST] == 1 and chk.lost == 1
    assert chk.counts[S.WRONG_SEQUENCE] == 2 and chk.count(S.INITIAL) == 1
    assert chk.status is S.OK


def test_wrap_15_to_0_is_ok():
    chk = E2EChecker(0x040)
    assert [chk.check(x) for x in frames(0x040, [14, 15, 0, 1])] == [
        E2EStatus.INITIAL,
        E2EStatus.OK,
        E2EStatus.OK,
        E2EStatus.OK,
    ]


def test_wrong_crc_and_length_leave_state_alone():
    chk = E2EChecker(0x050)
    a, b = frames(0x050, [4, 5])
    assert chk.check(a) is E2EStatus.INITIAL
    bad = bytearray(b)
    bad[3] ^= 0x40
    assert chk.check(bad) is E2EStatus.WRONG_CRC
    assert chk.check(b[:7]) is E2EStatus.WRONG_LENGTH
    assert chk.check(b) is E2EStatus.OK  # the reference was still 4
    assert chk.counts[E2EStatus.WRONG_CRC] == 1 and chk.counts[E2EStatus.WRONG_LENGTH] == 1


def test_timeouts_widen_the_window_then_reinitialise():
    chk = E2EChecker(0x030, max_delta=1)
    f = frames(0x030, range(16))
    assert chk.check(f[0]) is E2EStatus.INITIAL
    assert chk.check(f[2]) is E2EStatus.WRONG_SEQUENCE  # delta 2 > max_delta 1
    assert chk.timeout_tick() is E2EStatus.NO_NEW_DATA
    assert chk.timeout_tick() is E2EStatus.NO_NEW_DATA
    assert chk.check(f[5]) is E2EStatus.OK_SOME_LOST  # delta 3 <= 1 + 2 missed
    assert chk.counts[E2EStatus.NO_NEW_DATA] == 2 and chk.lost == 2
    for _ in range(15):
        chk.timeout_tick()
    assert chk.check(f[9]) is E2EStatus.INITIAL  # gap too long to judge
    chk.reset()
    assert chk.check(f[10]) is E2EStatus.INITIAL


def test_protector_sequence_is_ok_and_codec_aware():
    c = CODECS["MotorFb_L"]
    tx = E2EProtector(c)
    rx = E2EChecker(c)
    assert tx.data_id == rx.data_id == 0x031
    statuses = []
    for k in range(40):
        m = c.encode(0, 0, 1, k * 100, 0.5, k & 0xFF)
        tx.protect(m.data)
        statuses.append(rx.check(m.data))
    assert statuses[0] is E2EStatus.INITIAL and set(statuses[1:]) == {E2EStatus.OK}
    assert all(s in VALID for s in statuses)
    with pytest.raises(ValueError):
        E2EProtector(CODECS["Sync"])
    with pytest.raises(ValueError):
        E2EChecker(0x020, max_delta=0)


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
def test_check_does_not_grow_the_heap():
    chk = E2EChecker(0x040)
    tx = E2EProtector(0x040)
    buf = bytearray(8)
    for _ in range(100):
        tx.protect(buf)
        chk.check(buf)
    gc.collect()
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        for i in range(20000):
            tx.protect(buf)
            chk.check(buf)
            if i % 7 == 0:
                chk.timeout_tick()
        after = sys.getallocatedblocks()
    finally:
        gc.enable()
    assert after - before < 50
