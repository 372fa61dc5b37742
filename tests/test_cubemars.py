"""The cubemars-mit profile: hal/cubemars.py (host), sim_bus/cubemars.py (emulated motor) and
dbc/cubemars-mit.dbc, against the published documents (sources [M], [BK], [BKm], [DF], [TC], [AF] as
listed in hal/cubemars.py).

Golden bytes: the three special frames are the manual's own ([M] p.48). The manual shows no example of a
command or a reply, so those golden frames are hand-computed from the reference formula
``(int)((x - min) * (2^bits - 1) / span)`` ([BK] math_ops.c); each test shows the arithmetic.

One LSB per field, AK80-9 ([M] p.50 ranges): position 25/65535 = 0.000381 rad, velocity 100/4095 =
0.0244 rad/s, Kp 500/4095 = 0.122 Nm/rad, Kd 5/4095 = 0.00122 Nm s/rad, torque 36/4095 = 0.00879 Nm.
Truncation puts every decoded value in [x - 1 LSB, x]: that is the round-trip tolerance.
"""

from __future__ import annotations

import gc
import math
import random
import tracemalloc
from pathlib import Path

import cantools
import pytest

from hal.cubemars import (
    ENTER_FRAME,
    ERROR_CODES,
    EXIT_FRAME,
    MODELS,
    ZERO_FRAME,
    CubeMarsDrive,
    float_to_uint,
    get_model,
    is_special,
    pack_command,
    uint_to_float,
    unpack_reply,
)
from sim_bus.cubemars import LOOP_HZ, EmulatedAk, firmware_uint

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "cubemars-mit.dbc"
AK80_9 = MODELS["AK80-9"]
EPS = 1e-9  # float slack on top of the one-LSB bounds (double rounding of the decode)


def fields(data):
    """The five raw codes of a command frame, by the layout of [M] p.49."""
    return (
        (data[0] << 8) | data[1],
        (data[2] << 4) | (data[3] >> 4),
        ((data[3] & 0xF) << 8) | data[4],
        (data[5] << 4) | (data[6] >> 4),
        ((data[6] & 0xF) << 8) | data[7],
    )


def decode_command(data, m):
    p, v, kp, kd, t = fields(data)
    return (
        uint_to_float(p, m.p_min, m.p_max, 16),
        uint_to_float(v, m.v_min, m.v_max, 12),
        uint_to_float(kp, m.kp_min, m.kp_max, 12),
        uint_to_float(kd, m.kd_min, m.kd_max, 12),
        uint_to_float(t, m.t_min, m.t_max, 12),
    )


def lsbs(m):
    return (m.p_lsb, m.v_lsb, m.kp_lsb, m.kd_lsb, m.t_lsb)


def ranges(m):
    return ((m.p_min, m.p_max), (m.v_min, m.v_max), (m.kp_min, m.kp_max), (m.kd_min, m.kd_max), (m.t_min, m.t_max))


# --- golden frames -------------------------------------------------------------------------------


def test_special_frames_are_the_manuals():
    # [M] p.48: Enter {0xFF x7, 0XFC}, Exit {.., 0XFD}, set zero {.., 0XFE}
    assert ENTER_FRAME == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert EXIT_FRAME == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert ZERO_FRAME == bytes.fromhex("FFFFFFFFFFFFFFFE")
    d = CubeMarsDrive("AK80-9", motor_id=3)
    assert (d.enter_frame, d.exit_frame, d.zero_frame) == (ENTER_FRAME, EXIT_FRAME, ZERO_FRAME)
    assert (d.frame_id, d.reply_id) == (3, 0)  # to the motor's ID; replies on the master ID 0 [BK, AF]
    assert all(is_special(f) for f in (ENTER_FRAME, EXIT_FRAME, ZERO_FRAME))
    assert not is_special(bytes.fromhex("FFFFFFFFFFFFFFFF")) and not is_special(bytes.fromhex("FFFFFFFFFFFFFFFB"))


def test_zero_torque_command_hand_computed():
    # AK80-9, p = v = kp = kd = t = 0:
    #   p: (0 + 12.5) * 65535 / 25 = 32767.5 -> 32767 = 0x7FFF
    #   v: (0 + 50) * 4095 / 100   = 2047.5  -> 2047  = 0x7FF
    #   kp = kd = 0; t: (0 + 18) * 4095 / 36 = 2047.5 -> 2047 = 0x7FF
    #   bytes: 7F FF | 7F | F<<4|0 = F0 | 00 | 00 | 0<<4|7 = 07 | FF
    d = CubeMarsDrive("AK80-9")
    assert bytes(d.command(0.0)) == bytes.fromhex("7FFF7FF0000007FF")
    assert d.clamped == 0


def test_general_command_hand_computed():
    # AK80-9, p = 1.0, v = 2.0, kp = 10, kd = 1, t = 3:
    #   p: 13.5 * 65535 / 25 = 35388.9 -> 35388 = 0x8A3C
    #   v: 52 * 4095 / 100   = 2129.4  -> 2129  = 0x851
    #   kp: 10 * 4095 / 500  = 81.9    -> 81    = 0x051
    #   kd: 1 * 4095 / 5     = 819     -> 819   = 0x333
    #   t: 21 * 4095 / 36    = 2388.75 -> 2388  = 0x954
    #   bytes: 8A 3C | 85 | 1<<4|0 = 10 | 51 | 33 | 3<<4|9 = 39 | 54
    buf = bytearray(8)
    assert pack_command(buf, AK80_9, 1.0, 2.0, 10.0, 1.0, 3.0) == 0
    assert bytes(buf) == bytes.fromhex("8A3C851051333954")


def test_torque_command_ends_clamping_and_nan():
    d = CubeMarsDrive("AK80-9")
    assert bytes(d.command(18.0))[6:] == b"\x0f\xff"  # (36) * 4095 / 36 = 4095
    assert bytes(d.command(-18.0))[6:] == b"\x00\x00"
    assert d.clamped == 0
    assert bytes(d.command(100.0))[6:] == b"\x0f\xff" and d.clamped == 1
    assert bytes(d.command(-1e9))[6:] == b"\x00\x00" and d.clamped == 2
    assert bytes(d.command(float("nan"))) == bytes.fromhex("7FFF7FF0000007FF") and d.clamped == 3  # NaN: zero
    assert bytes(d.command(float("inf")))[6:] == b"\x0f\xff" and d.clamped == 4
    assert d.command(1.0) is d.command(2.0) is d.buf  # one preallocated buffer
    assert bytes(d.buf)[:6] == bytes.fromhex("7FFF7FF00000")  # p, v, kp, kd never change


def test_reply_hand_computed():
    # id 1, position code 0x8000 = 32768 -> 32768 * 25 / 65535 - 12.5 = +0.00019074 rad,
    # velocity 0x800 = 2048 -> 2048 * 100 / 4095 - 50 = +0.012210 rad/s,
    # torque 0x800 -> 2048 * 36 / 4095 - 18 = +0.0043956 Nm, temperature 0x19 = 25, error 0
    frame = bytes.fromhex("0180008008001900")
    mid, p, v, t, temp, err = unpack_reply(frame, AK80_9)
    assert mid == 1 and temp == 25 and err == 0
    assert p == pytest.approx(32768 * 25 / 65535 - 12.5, abs=1e-15)
    assert v == pytest.approx(2048 * 100 / 4095 - 50, abs=1e-12)
    assert t == pytest.approx(2048 * 36 / 4095 - 18, abs=1e-12)
    d = CubeMarsDrive("AK80-9")
    assert d.on_reply(frame)
    assert (d.position_rad, d.velocity_rps, d.torque_nm) == pytest.approx((p, v, t), abs=1e-12)
    assert (d.temperature_c, d.error_code, d.replies) == (25, 0, 1)
    assert d.on_reply(frame[:6]) and (d.temperature_c, d.error_code) == (-1, -1)  # 6-byte firmware
    assert ERROR_CODES[0] == "no error"


# --- the integer map -----------------------------------------------------------------------------


def test_float_to_uint_truncates_and_clamps_like_the_reference():
    assert float_to_uint(12.5, -12.5, 12.5, 16) == 65535  # max -> 2^bits - 1
    assert float_to_uint(-12.5, -12.5, 12.5, 16) == 0
    assert float_to_uint(99.0, -12.5, 12.5, 16) == 65535  # clamped first (pack_cmd's fminf/fmaxf)
    assert float_to_uint(-99.0, -12.5, 12.5, 16) == 0
    assert float_to_uint(float("nan"), -18.0, 18.0, 12) == 0
    lsb = 36 / 4095
    assert float_to_uint(-18.0 + 0.999 * lsb, -18.0, 18.0, 12) == 0  # truncated, not rounded
    assert float_to_uint(-18.0 + 1.001 * lsb, -18.0, 18.0, 12) == 1
    # [M] p.51's variant multiplies by (1<<bits)/span: the top value packs to 2^bits, one too many,
    # which the byte stores turn into position code 0 (= P_MIN). Shown here, not used by hal/cubemars.py.
    manual = int((12.5 - -12.5) * ((1 << 16) / 25.0))
    assert manual == 65536 and (manual >> 8) & 0xFF == 0 and manual & 0xFF == 0


def test_the_firmware_map_wraps_unclamped_values():
    # sim side: the firmware packs its reply unclamped; the byte stores keep the low bits [BK pack_reply]
    assert firmware_uint(12.5 + 25 * 1 / 65535, -12.5, 12.5, 16) & 0xFFFF == 0  # one LSB past +12.5 -> 0
    assert firmware_uint(-12.5 - 1.5 * 25 / 65535, -12.5, 12.5, 16) & 0xFFFF == 0xFFFF  # C cast toward zero
    assert firmware_uint(-12.5 - 0.5 * 25 / 65535, -12.5, 12.5, 16) == 0  # (int)(-0.5) == 0
    assert firmware_uint(float("nan"), -1.0, 1.0, 12) == 0


def test_pack_unpack_round_trip_within_one_lsb_per_field():
    rng = random.Random(20240611)
    for m in MODELS.values():
        for _ in range(2000 if m is AK80_9 else 200):
            values = [rng.uniform(lo, hi) for lo, hi in ranges(m)]
            buf = bytearray(8)
            assert pack_command(buf, m, *values) == 0
            for x, y, lsb in zip(values, decode_command(buf, m), lsbs(m)):
                assert x - lsb - EPS * lsb * 4096 <= y <= x + EPS, (m.name, x, y, lsb)


def test_the_one_special_command_is_not_sent_as_a_special_frame():
    m = AK80_9
    for t_code in (0xFFC, 0xFFD, 0xFFE):
        t = uint_to_float(t_code, m.t_min, m.t_max, 12) + 0.5 * m.t_lsb
        buf = bytearray(8)
        assert pack_command(buf, m, m.p_max, m.v_max, m.kp_max, m.kd_max, t) == 1
        assert not is_special(buf) and fields(buf)[4] == 0xFFB
    buf = bytearray(8)
    pack_command(buf, m, m.p_max, m.v_max, m.kp_max, m.kd_max, m.t_max)
    assert bytes(buf) == b"\xff" * 8 and not is_special(buf)  # all ones is a valid command


# --- the reply, unwrapped ------------------------------------------------------------------------


def test_reply_round_trip_within_one_lsb():
    rng = random.Random(7)
    for name in ("AK80-9", "AK10-9", "AK80-64", "AK80-9-V2"):
        m = get_model(name)
        emu = EmulatedAk(m, motor_id=5)
        for _ in range(500):
            drive = CubeMarsDrive(m, motor_id=5)
            p = rng.uniform(m.p_min, m.p_max)
            v = rng.uniform(m.v_min, m.v_max)
            t = rng.uniform(m.t_min, m.t_max)
            assert drive.on_reply(emu.reply(p, v, t))
            for x, y, lsb in ((p, drive.position_rad, m.p_lsb), (v, drive.velocity_rps, m.v_lsb)):
                assert x - lsb - EPS <= y <= x + EPS, (name, x, y)
            assert t - m.t_lsb - EPS <= drive.torque_nm <= t + EPS


@pytest.mark.parametrize("direction,gear", [(1, 1.0), (-1, 1.0), (1, 3.0), (-1, 2.5)])
def test_position_unwraps_across_several_wraps_both_ways(direction, gear):
    m = AK80_9
    emu = EmulatedAk(m, direction=direction, gear=gear)
    drive = CubeMarsDrive(m, direction=direction, gear=gear)
    lsb_wheel = m.p_lsb / gear
    wraps_seen = 0
    last_raw = None
    # 0 -> +3.5 wraps -> -3.5 wraps -> 0 (motor side), 0.37 rad steps of the motor shaft
    span = 3.5 * m.p_wrap / gear
    step = 0.37 / gear
    path = [i * step for i in range(int(span / step))]
    path += [span - i * step for i in range(int(2 * span / step))]
    path += [-span + i * step for i in range(int(span / step) + 1)]
    for x in path:
        assert drive.on_reply(emu.reply(x, 0.0, 0.0))
        # truncation toward zero: below -12.5 (motor side, each wrap) the C cast rounds up, not down,
        # and direction -1 mirrors it, so the bound is one LSB either way
        assert abs(drive.position_rad - x) <= lsb_wheel + EPS, (x, drive.position_rad)
        raw = drive.raw_position
        if last_raw is not None and abs(raw - last_raw) > 32768:
            wraps_seen += 1
        last_raw = raw
    assert wraps_seen == 12  # 3 boundaries out, 6 back, 3 again: the code really wrapped
    assert drive.replies == len(path) and drive.out_of_range == 0


def test_a_jump_of_more_than_half_a_wrap_is_aliased():
    """What the unwrapping cannot do: 13 rad between two replies reads as 13 - 25.0004 rad."""
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    drive.on_reply(emu.reply(0.0, 0.0, 0.0))
    drive.on_reply(emu.reply(13.0, 0.0, 0.0))
    assert drive.position_rad == pytest.approx(13.0 - m.p_wrap, abs=m.p_lsb)


def test_reset_restarts_the_unwrapping():
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    for x in (0.0, 10.0, 20.0, 30.0):
        drive.on_reply(emu.reply(x, 0.0, 0.0))
    assert drive.position_rad == pytest.approx(30.0, abs=m.p_lsb)
    drive.reset()
    drive.on_reply(emu.reply(30.0, 0.0, 0.0))
    assert drive.position_rad == pytest.approx(30.0 - m.p_wrap, abs=m.p_lsb)  # only known modulo a wrap


def test_rejected_replies_are_counted_and_change_nothing():
    m = AK80_9
    emu = EmulatedAk(m, motor_id=2)
    drive = CubeMarsDrive(m, motor_id=2, max_velocity_rps=10.0)
    good = bytes(emu.reply(1.0, 2.0, 3.0))
    assert drive.on_reply(good)
    before = (drive.position_rad, drive.velocity_rps, drive.torque_nm, drive.counts, drive.replies)
    assert not drive.on_reply(good[:5]) and not drive.on_reply(good[:7]) and not drive.on_reply(good + b"\x00")
    assert drive.bad_length == 3
    other = bytes(EmulatedAk(m, motor_id=3).reply(5.0, 0.0, 0.0))
    assert not drive.on_reply(other) and drive.wrong_id == 1
    fast = bytes(emu.reply(1.0, 20.0, 0.0))
    assert not drive.on_reply(fast) and drive.out_of_range == 1
    assert (drive.position_rad, drive.velocity_rps, drive.torque_nm, drive.counts, drive.replies) == before


def test_default_velocity_limit_accepts_the_whole_range():
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m, gear=2.0)
    assert drive.max_velocity_rps == 25.0  # the model's 50 rad/s, wheel side
    assert drive.on_reply(emu.reply(0.0, 25.0, 0.0)) and drive.on_reply(emu.reply(0.0, -25.0, 0.0))


def test_a_replayed_or_stuck_reply_is_undetectable():
    """No counter, no timestamp, no CRC beyond CAN's: an old reply is taken as new (the documented gap)."""
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    old = bytes(emu.reply(1.0, 0.5, 0.1))
    drive.on_reply(old)
    drive.on_reply(emu.reply(1.2, 0.5, 0.1))
    assert drive.on_reply(old)  # replayed: accepted
    assert drive.position_rad == pytest.approx(1.0, abs=m.p_lsb)
    assert drive.bad_length == drive.wrong_id == drive.out_of_range == 0


# --- the emulated motor --------------------------------------------------------------------------


def torque_frame(m, t, p=0.0, v=0.0, kp=0.0, kd=0.0):
    buf = bytearray(8)
    pack_command(buf, m, p, v, kp, kd, t)
    return bytes(buf)


def test_emulator_is_off_until_enter_and_zero_after_exit():
    m = AK80_9
    emu = EmulatedAk(m)
    drive = CubeMarsDrive(m)
    assert not emu.enabled
    assert emu.on_frame(drive.command(5.0), 0.0)  # for it, answered, but not taken while off [BKm]
    assert emu.commands_while_off == 1 and emu.applied_torque_nm(0.0, 0.0) == 0.0
    assert emu.on_frame(drive.enter_frame, 0.001) and emu.enabled
    assert emu.applied_torque_nm(0.0, 0.0) == 0.0  # the command sent while off was dropped
    assert emu.on_frame(drive.command(5.0), 0.002)
    assert 5.0 - m.t_lsb - EPS <= emu.applied_torque_nm(0.3, 1.0) <= 5.0 + EPS
    assert emu.on_frame(drive.exit_frame, 0.003) and not emu.enabled
    assert emu.applied_torque_nm(0.3, 1.0) == 0.0
    assert (emu.enters, emu.exits, emu.commands, emu.frames) == (1, 1, 1, 4)
    assert not emu.on_frame(drive.command(1.0), 0.004, frame_id=drive.frame_id + 1)  # another motor's
    assert not emu.on_frame(b"\x00" * 6, 0.004) and emu.not_handled == 1


def test_emulator_keeps_the_last_command_across_exit_and_enter():
    """[BKm]: exit does not clear the command, so re-entering applies it again; [DF] saw the 'kick'.
    Sending zero torque before the exit frame avoids it."""
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    emu.on_frame(drive.enter_frame, 0.0)
    emu.on_frame(drive.command(4.0), 0.0)
    emu.on_frame(drive.exit_frame, 0.0)
    emu.on_frame(drive.enter_frame, 0.0)
    assert emu.applied_torque_nm(0.0, 0.0) == pytest.approx(4.0, abs=m.t_lsb)
    emu.on_frame(drive.command(0.0), 0.0)
    emu.on_frame(drive.exit_frame, 0.0)
    emu.on_frame(drive.enter_frame, 0.0)
    assert abs(emu.applied_torque_nm(0.0, 0.0)) <= m.t_lsb  # zero has no exact code: 2047 = -0.0044 Nm


def test_emulator_torque_only_control_matches_t_ff():
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    emu.on_frame(drive.enter_frame, 0.0)
    rng = random.Random(3)
    for _ in range(500):
        t = rng.uniform(-20.0, 20.0)
        emu.on_frame(drive.command(t), 0.0)
        target = min(max(t, m.t_min), m.t_max)
        # Kp = Kd = 0: position and velocity do not matter
        got = emu.applied_torque_nm(rng.uniform(-100, 100), rng.uniform(-40, 40))
        assert target - m.t_lsb - EPS <= got <= target + EPS
        assert got == emu.t_ff and emu.kp == 0.0 and emu.kd == 0.0


def test_emulator_kp_kd_terms_and_torque_limit():
    m = AK80_9
    emu = EmulatedAk(m)
    emu.on_frame(ENTER_FRAME, 0.0)
    frame = torque_frame(m, 0.2, p=1.0, v=0.5, kp=10.0, kd=1.0)
    emu.on_frame(frame, 0.0)
    p_des, v_des, kp, kd, t_ff = decode_command(frame, m)
    assert (emu.p_des, emu.v_des, emu.kp, emu.kd, emu.t_ff) == (p_des, v_des, kp, kd, t_ff)
    got = emu.applied_torque_nm(0.3, 0.1)
    assert got == pytest.approx(kp * (p_des - 0.3) + kd * (v_des - 0.1) + t_ff, abs=1e-12)
    # the same in round numbers, within what one LSB of each of the five fields can move it
    bound = m.kp_lsb * 0.7 + 10.0 * m.p_lsb + m.kd_lsb * 0.4 + 1.0 * m.v_lsb + m.t_lsb
    assert got == pytest.approx(10.0 * 0.7 + 1.0 * 0.4 + 0.2, abs=bound)
    assert got < 10.0 * 0.7 + 1.0 * 0.4 + 0.2  # truncation: every term is read low
    assert emu.applied_torque_nm(-5.0, 0.0) == m.t_max  # 10 Nm/rad * 6 rad: limited to +18
    assert emu.applied_torque_nm(8.0, 0.0) == m.t_min


def test_emulator_zero_frame_sets_the_position_zero():
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    drive.on_reply(emu.reply(3.0, 0.0, 0.0))
    assert drive.position_rad == pytest.approx(3.0, abs=m.p_lsb)
    assert emu.on_frame(drive.zero_frame, 0.0) and emu.zeros == 1 and not emu.enabled  # in any mode [BKm]
    drive.reset()  # the host forgets its unwrapping at a zero
    drive.on_reply(emu.reply(3.0, 0.0, 0.0))
    assert abs(drive.position_rad) <= m.p_lsb
    drive.on_reply(emu.reply(3.5, 0.0, 0.0))
    assert drive.position_rad == pytest.approx(0.5, abs=m.p_lsb)


def test_emulator_has_no_watchdog_by_default_and_the_documented_one_when_set():
    m = AK80_9
    emu, drive = EmulatedAk(m), CubeMarsDrive(m)
    emu.on_frame(drive.enter_frame, 0.0)
    emu.on_frame(drive.command(6.0), 0.0)
    # the host dies: with the timeout at 0 (none, as on the AK80-9 of [AF]) the torque stays
    assert emu.applied_torque_nm(0.0, 0.0, now_s=3600.0) == pytest.approx(6.0, abs=m.t_lsb)
    assert emu.timeouts == 0
    timed = EmulatedAk(m, timeout_cycles=400)  # 400 cycles at 40 kHz = 10 ms [BK fsm.c, BKm]
    assert LOOP_HZ == 40_000 and timed.timeout_s == pytest.approx(0.010)
    timed.on_frame(drive.enter_frame, 0.0)
    timed.on_frame(drive.command(6.0), 0.001)
    assert timed.applied_torque_nm(0.0, 0.0, now_s=0.0109) == pytest.approx(6.0, abs=m.t_lsb)
    assert timed.applied_torque_nm(0.0, 0.0, now_s=0.0111) == 0.0 and timed.timeouts == 1
    assert timed.applied_torque_nm(0.0, 0.0, now_s=0.0112) == 0.0 and timed.timeouts == 1
    timed.on_frame(drive.command(2.0), 0.02)  # the next command brings the torque back
    assert timed.applied_torque_nm(0.0, 0.0, now_s=0.021) == pytest.approx(2.0, abs=m.t_lsb)


def test_emulator_answers_every_frame_on_its_id():
    m = AK80_9
    emu = EmulatedAk(m, motor_id=9, reply_length=6)
    for f in (ENTER_FRAME, torque_frame(m, 1.0), ZERO_FRAME, EXIT_FRAME, torque_frame(m, 1.0)):
        assert emu.on_frame(f, 0.0, frame_id=9)
        r = emu.reply(0.0, 0.0, emu.applied_torque_nm(0.0, 0.0))
        assert len(r) == 6 and r[0] == 9
    assert emu.frames == 5


def test_direction_and_gear_round_trip_through_the_emulator():
    m = AK80_9
    drive = CubeMarsDrive(m, direction=-1, gear=3.0)
    emu = EmulatedAk(m, direction=-1, gear=3.0)
    emu.on_frame(ENTER_FRAME, 0.0)
    emu.on_frame(drive.command(9.0), 0.0)  # wheel 9 Nm = motor -3 Nm
    assert emu.t_ff == pytest.approx(-3.0, abs=m.t_lsb)
    wheel = emu.applied_torque_nm(0.0, 0.0)
    assert 9.0 - 3 * m.t_lsb - EPS <= wheel <= 9.0 + 3 * m.t_lsb + EPS
    assert drive.on_reply(emu.reply(2.0, -4.0, wheel))
    assert drive.position_rad == pytest.approx(2.0, abs=m.p_lsb / 3)
    assert drive.velocity_rps == pytest.approx(-4.0, abs=m.v_lsb / 3)
    assert drive.torque_nm == pytest.approx(wheel, abs=3 * m.t_lsb)
    assert drive.command(1e6)[6:] == b"\x00\x00"  # +wheel torque is -motor torque: clamped at T_MIN


def test_single_precision_emulation_stays_within_two_lsb():
    m = AK80_9
    rng = random.Random(11)
    emu, drive = EmulatedAk(m, single_precision=True), CubeMarsDrive(m)
    double = EmulatedAk(m)
    x = 0.0
    differ = 0
    for _ in range(3000):
        x += rng.uniform(-0.2, 0.5)  # drifts to about +450 rad: 18 wraps
        drive.on_reply(emu.reply(x, 0.0, 0.0))
        assert abs(drive.position_rad - x) <= 2 * m.p_lsb, x
        differ += bytes(emu.buf) != bytes(double.reply(x, 0.0, 0.0))
    assert x > 300
    assert differ > 20  # really single precision: codes differ where its rounding crosses a code boundary (82 here)


# --- the DBC -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), database_format="dbc", strict=True)


def test_dbc_bit_layout(db):
    cmd, rep = db.get_message_by_frame_id(1), db.get_message_by_frame_id(0)
    assert (cmd.name, cmd.length, rep.name, rep.length) == ("AkMitCmd", 8, "AkMitReply", 8)
    layout = {s.name: (s.start, s.length, s.byte_order, s.is_signed) for s in cmd.signals + rep.signals}
    big = "big_endian"
    assert layout == {
        "AkMitCmd_Position": (7, 16, big, False),
        "AkMitCmd_Velocity": (23, 12, big, False),
        "AkMitCmd_Kp": (27, 12, big, False),
        "AkMitCmd_Kd": (47, 12, big, False),
        "AkMitCmd_Torque": (51, 12, big, False),
        "AkMitReply_MotorId": (7, 8, big, False),
        "AkMitReply_Position": (15, 16, big, False),
        "AkMitReply_Velocity": (31, 12, big, False),
        "AkMitReply_Torque": (35, 12, big, False),
        "AkMitReply_Temperature": (55, 8, big, False),
        "AkMitReply_Error": (63, 8, big, False),
    }
    sig = {s.name: s for s in cmd.signals}
    for name, (lo, hi), lsb in zip(("Position", "Velocity", "Kp", "Kd", "Torque"), ranges(AK80_9), lsbs(AK80_9)):
        s = sig[f"AkMitCmd_{name}"]
        assert (s.scale, s.offset, s.minimum, s.maximum) == (lsb, lo, lo, hi), name  # exact doubles


def test_dbc_agrees_with_pack_and_unpack(db):
    cmd = db.get_message_by_name("AkMitCmd")
    names = [f"AkMitCmd_{n}" for n in ("Position", "Velocity", "Kp", "Kd", "Torque")]
    rng = random.Random(5)
    diffs = {0: 0, 1: 0}
    for _ in range(3000):
        values = [rng.uniform(lo, hi) for lo, hi in ranges(AK80_9)]
        buf = bytearray(8)
        pack_command(buf, AK80_9, *values)
        # the DBC decodes our bytes to the values the motor reads [BK uint_to_float] ...
        decoded = cmd.decode(bytes(buf))
        for n, y in zip(names, decode_command(buf, AK80_9)):
            assert decoded[n] == pytest.approx(y, abs=1e-12)
        # ... and encodes those values back to the same bytes
        assert cmd.encode(decoded) == bytes(buf)
        # the original values: cantools rounds where the firmware truncates, so its code is ours or one more
        ours = fields(buf)
        theirs = fields(cmd.encode(dict(zip(names, values))))
        for a, b in zip(ours, theirs):
            assert b - a in (0, 1), (values, ours, theirs)
            diffs[b - a] += 1
    assert diffs[0] > 5000 and diffs[1] > 5000  # both happen, about half each (uniform fractions)


def test_dbc_special_frames_and_replies(db):
    cmd, rep = db.get_message_by_name("AkMitCmd"), db.get_message_by_name("AkMitReply")
    for f, t in ((ENTER_FRAME, 4092), (EXIT_FRAME, 4093), (ZERO_FRAME, 4094)):
        raw = cmd.decode(f, scaling=False)
        assert raw == {
            "AkMitCmd_Position": 65535,
            "AkMitCmd_Velocity": 4095,
            "AkMitCmd_Kp": 4095,
            "AkMitCmd_Kd": 4095,
            "AkMitCmd_Torque": t,
        }
    emu8, emu6 = EmulatedAk(AK80_9, temperature_c=41, error_code=1), EmulatedAk(AK80_9, reply_length=6)
    rng = random.Random(9)
    for _ in range(500):
        p, v, t = rng.uniform(-12.5, 12.5), rng.uniform(-50, 50), rng.uniform(-18, 18)
        mid, pp, vv, tt, temp, err = unpack_reply(bytes(emu8.reply(p, v, t)), AK80_9)
        d = rep.decode(bytes(emu8.buf), decode_choices=False)
        assert (d["AkMitReply_MotorId"], d["AkMitReply_Temperature"], d["AkMitReply_Error"]) == (mid, 41, 1)
        assert (d["AkMitReply_Position"], d["AkMitReply_Velocity"], d["AkMitReply_Torque"]) == pytest.approx(
            (pp, vv, tt), abs=1e-12
        )
        d6 = rep.decode(bytes(emu6.reply(p, v, t)), allow_truncated=True)
        assert d6["AkMitReply_Position"] == pytest.approx(pp, abs=1e-12) and "AkMitReply_Error" not in d6
    assert rep.decode(bytes(emu8.buf))["AkMitReply_Error"] == "OVER_TEMPERATURE"


# --- no allocation on the hot path ---------------------------------------------------------------


@pytest.mark.parametrize("model", list(MODELS))
def test_command_and_on_reply_do_not_grow_the_heap(model):
    """Every model (the robot file's [drives] model picks one): the same code, other constants."""
    m = MODELS[model]
    drive = CubeMarsDrive(m)
    emu = EmulatedAk(m)
    replies = [bytes(emu.reply(0.37 * i, 0.01 * (i % 100), 0.1 * (i % 30))) for i in range(200)]
    torques = [0.05 * (i % 700) - 17.5 for i in range(200)]
    # no collection inside the measurement: a collection of other tests' garbage (a failed fixture's
    # traceback, say) can leave a freelisted tuple charged to whatever line was running
    gc.collect()
    gc.disable()
    tracemalloc.start()
    try:
        # warm-up while tracing, so the objects the attributes hold at the first snapshot are traced
        # too and the comparison sees replacement, not the one live value per attribute (long
        # enough for the counters to leave the small ints: an AK60-6 clamps a quarter of these)
        for i in range(2000):
            drive.command(torques[i % 200])
            drive.on_reply(replies[i % 200])
        before = tracemalloc.take_snapshot()
        for i in range(10_000):
            drive.command(torques[i % 200])
            drive.on_reply(replies[i % 200])
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
        gc.enable()
    mine = [tracemalloc.Filter(True, str(ROOT / "hal" / "cubemars.py"))]
    growth = after.filter_traces(mine).compare_to(before.filter_traces(mine), "lineno")
    grown = [s for s in growth if s.size_diff > 0 or s.count_diff > 0]
    assert not grown, grown
    assert drive.replies == 12_000 and math.isfinite(drive.position_rad)
