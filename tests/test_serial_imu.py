"""Serial IMUs (hal/serial_imu.py, sim_bus/serial_imu.py): golden bytes from the documents, round
trips, mounting signs against independent geometry, resync and counters over a real pty, silence,
non-blocking polls, zero heap growth.

Tolerances of the round trips (the encoder rounds to the nearest LSB, so a value comes back within
half an LSB; a device that truncated would be within one):

- WitMotion: angle LSB 180/32768 deg = 9.59e-5 rad, gyro LSB 2000/32768 deg/s = 1.065e-3 rad/s,
  acceleration LSB 16/32768 g = 4.785e-3 m/s^2 (g = 9.8 as the document writes it);
- BNO08x RVC: angle LSB 0.01 deg = 1.745e-4 rad, acceleration LSB 1 mg = 9.807e-3 m/s^2; the
  differenced rate over d samples is within one angle LSB / (d * 0.01 s) of the truth's own
  difference quotient (two half-LSB errors): 0.01745 rad/s for d = 1.
"""

from __future__ import annotations

import gc
import math
import os
import random
import select
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

from hal.serial_imu import (
    BNO08X_RVC,
    PROFILES,
    WITMOTION,
    BnoRvcParser,
    Mounting,
    SerialImu,
    WitMotionParser,
)
from sim_bus.serial_imu import BnoRvcEncoder, BodyTruth, PtyPort, WitMotionEncoder, boot_banner

DEG = math.pi / 180.0
WIT_ANGLE_LSB = 180.0 / 32768.0 * DEG
WIT_GYRO_LSB = 2000.0 / 32768.0 * DEG
WIT_ACC_LSB = 16.0 / 32768.0 * 9.8
RVC_ANGLE_LSB = 0.01 * DEG
RVC_ACC_LSB = 9.80665e-3
EPS = 1e-9

# Mountings as (Mounting, M): M's columns are the sensor's x, y, z axes in body coordinates.
DEFAULT = (Mounting(), np.eye(3))
TURNED_180 = (Mounting(roll=("x", -1), pitch=("y", -1), yaw=("z", 1)), np.diag([-1.0, -1.0, 1.0]))
# sensor x along body y (left), sensor y along body -x (back): turned 90 deg counter-clockwise about z
TURNED_90 = (Mounting(roll=("y", -1), pitch=("x", 1), yaw=("z", 1)), np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
# sensor x along body -y (right), sensor y along body x: turned 90 deg clockwise about z
TURNED_270 = (Mounting(roll=("y", 1), pitch=("x", -1), yaw=("z", 1)), np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]))
MOUNTINGS = {"default": DEFAULT, "turned_180": TURNED_180, "turned_90": TURNED_90, "turned_270": TURNED_270}


class MemPort:
    """An in-memory stand-in for a pyserial port (``in_waiting``, ``readinto``, ``close``)."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.reads = 0
        self.closed = False

    @property
    def in_waiting(self) -> int:
        return len(self.data)

    def readinto(self, b) -> int:
        n = min(len(b), len(self.data))
        b[:n] = self.data[:n]
        del self.data[:n]
        self.reads += 1
        return n

    def write(self, data) -> None:
        self.data += data

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def pty():
    p = PtyPort()
    yield p
    p.close()


def open_imu(request, profile, path, **kw):
    imu = SerialImu(profile, path, **kw)
    request.addfinalizer(imu.close)
    return imu


def poll_until(imu, cond, now_s=0.0, timeout_s=5.0):
    """Poll (at the simulated time ``now_s``) until ``cond()``: the pty delivers asynchronously."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        imu.poll(now_s)
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting for the pty")
    return True


def wit_packet(kind: int, w0: int, w1: int, w2: int, w3: int) -> bytes:
    """A WitMotion packet built from [WT901] 5.1.2-5.1.4 as written: 0x55, type, four words low
    byte first, Sum = 0x55 + type + the eight data bytes (low byte kept)."""
    data = b"".join((w & 0xFFFF).to_bytes(2, "little") for w in (w0, w1, w2, w3))
    body = bytes((0x55, kind)) + data
    return body + bytes((sum(body) & 0xFF,))


def rvc_frame(index: int, yaw: int, pitch: int, roll: int, ax: int, ay: int, az: int, res=(0, 0, 0)) -> bytes:
    """A UART-RVC frame from [BNO080DS] 1.3.5.2 as written: 0xAAAA, index, yaw, pitch, roll (0.01
    deg), x/y/z acceleration (mg), LSB first, three reserved bytes, Csum = sum of index ... reserved."""
    data = bytes((index,)) + b"".join((v & 0xFFFF).to_bytes(2, "little") for v in (yaw, pitch, roll, ax, ay, az))
    data += bytes(res)
    return b"\xaa\xaa" + data + bytes((sum(data) & 0xFF,))


# -- golden bytes from the documents ---------------------------------------------------------------
# [BNO080DS] 1.3.5.2: "Message: 0xAA AA DE 01 00 92 FF 25 08 8D FE EC FF D1 03 00 00 00 E7"
RVC_EXAMPLE = bytes.fromhex("AAAADE010092FF25088DFEECFFD103000000E7")


def test_rvc_datasheet_example_decodes_as_the_datasheet_says():
    p = BnoRvcParser()
    assert p.feed(RVC_EXAMPLE, len(RVC_EXAMPLE)) == 1
    assert (p.frames, p.checksum_errors, p.garbage_bytes, p.torn) == (1, 0, 0, 0)
    assert p.index == 0xDE == 222
    assert p.angle_rad[2] == pytest.approx(0.01 * DEG)  # Yaw = 00.01 deg
    assert p.angle_rad[1] == pytest.approx(-1.10 * DEG)  # Pitch = -1.10 deg
    assert p.angle_rad[0] == pytest.approx(20.85 * DEG)  # Roll = 20.85 deg
    assert round(p.accel_mps2[0], 3) == -3.638  # X-acceleration = -371 mg = -3.638 m/s^2
    assert p.accel_mps2[1] == pytest.approx(-20 * 9.80665e-3)  # EC FF
    assert p.accel_mps2[2] == pytest.approx(977 * 9.80665e-3)  # D1 03
    assert p.reserved == [0, 0, 0]


def test_rvc_datasheet_example_checksum_is_the_sum_of_index_through_reserved():
    assert sum(RVC_EXAMPLE[2:18]) & 0xFF == RVC_EXAMPLE[18] == 0xE7
    assert rvc_frame(222, 1, -110, 2085, -371, -20, 977) == RVC_EXAMPLE
    bad = bytearray(RVC_EXAMPLE)
    bad[18] ^= 0x01
    p = BnoRvcParser()
    assert p.feed(bad, len(bad)) == 0
    assert (p.frames, p.checksum_errors) == (0, 1)


def test_rvc_checksum_covers_the_reserved_bytes():
    """The example's reserved bytes are zero; these are not: the sum must run through byte 17."""
    frame = rvc_frame(5, 1, 2, 3, 4, 5, 6, res=(0x10, 0x20, 0x40))
    p = BnoRvcParser()
    assert p.feed(frame, len(frame)) == 1
    assert (p.frames, p.checksum_errors, p.reserved) == (1, 0, [0x10, 0x20, 0x40])


def test_rvc_encoder_writes_the_datasheet_example():
    t = BodyTruth()  # default mounting: body axes = sensor axes
    t.yaw_rad, t.pitch_rad, t.roll_rad = 0.01 * DEG, -1.10 * DEG, 20.85 * DEG
    t.force_mps2 = [-371 * RVC_ACC_LSB, -20 * RVC_ACC_LSB, 977 * RVC_ACC_LSB]
    enc = BnoRvcEncoder(index=222)
    buf = bytearray(25)
    assert enc.encode(t, buf, 3) == 19
    assert bytes(buf[3:22]) == RVC_EXAMPLE
    assert enc.index == 223


def test_rvc_third_party_example_stream_resyncs_around_the_frame():
    """lib.rs crate bno08x-rvc's README example: 3 bytes of noise, the datasheet frame, FF BB AA."""
    stream = bytes((0x34, 0x45, 0x32)) + RVC_EXAMPLE + bytes((0xFF, 0xBB, 0xAA))
    p = BnoRvcParser()
    assert p.feed(stream, len(stream)) == 1
    assert (p.frames, p.garbage_bytes, p.pending) == (1, 5, 1)  # the trailing AA may start a frame
    assert p.drop_partial() and (p.garbage_bytes, p.torn, p.pending) == (6, 0, 0)


# WitMotion's documents give formulas, no example packet: these are built by hand from them.
# 0x51: ax 0x0800 = 2048 -> 2048/32768*16 g = 1 g, ay -2048 -> -1 g, az 0x4000 -> 8 g, T 0x09C4 = 2500 -> 25.00 degC
WIT_ACC_GOLDEN = bytes.fromhex("5551000800F80040C409B3")
# 0x52: wx 0x0100 = 256 -> 256/32768*2000 = 15.625 deg/s, wy -15.625, wz 0x2000 -> 500 deg/s, T 25.00 degC
WIT_GYRO_GOLDEN = bytes.fromhex("5552000100FF0020C40994")
# 0x53: roll 0, pitch 0x1000 = 4096 -> 4096/32768*180 = 22.5 deg, yaw 0xC000 -> -90 deg, version 0x1234
WIT_ANGLE_GOLDEN = bytes.fromhex("55530000001000C03412BE")


@pytest.mark.parametrize(
    "golden,words",
    [
        (WIT_ACC_GOLDEN, (0x51, 2048, -2048, 16384, 2500)),
        (WIT_GYRO_GOLDEN, (0x52, 256, -256, 8192, 2500)),
        (WIT_ANGLE_GOLDEN, (0x53, 0, 4096, -16384, 0x1234)),
    ],
    ids=["acceleration", "angular_rate", "angle"],
)
def test_witmotion_golden_packets_follow_the_document_checksum(golden, words):
    assert wit_packet(*words) == golden
    assert sum(golden[:10]) & 0xFF == golden[10]  # Sum=0x55+0x5x+...: low byte of the ten bytes


def test_witmotion_golden_cycle_decodes_to_the_document_formulas():
    cycle = WIT_ACC_GOLDEN + WIT_GYRO_GOLDEN + WIT_ANGLE_GOLDEN
    p = WitMotionParser()
    assert p.feed(cycle, len(cycle)) == 1
    assert (p.frames, p.checksum_errors, p.garbage_bytes, p.samples) == (3, 0, 0, 1)
    assert p.accel_mps2 == pytest.approx([9.8, -9.8, 8 * 9.8])
    assert p.gyro_rps == pytest.approx([15.625 * DEG, -15.625 * DEG, 500 * DEG])
    assert p.angle_rad == pytest.approx([0.0, 22.5 * DEG, -90 * DEG])
    assert p.temperature_c == pytest.approx(25.0)
    assert p.version == 0x1234


def test_witmotion_encoder_writes_the_golden_cycle():
    t = BodyTruth()
    t.force_mps2 = [9.8, -9.8, 8 * 9.8]
    t.roll_rate_rps, t.pitch_rate_rps, t.yaw_rate_rps = 15.625 * DEG, -15.625 * DEG, 500 * DEG
    t.roll_rad, t.pitch_rad, t.yaw_rad = 0.0, 22.5 * DEG, -90 * DEG
    buf = bytearray(40)
    assert WitMotionEncoder(temperature_c=25.0, version=0x1234).encode(t, buf, 2) == 33
    assert bytes(buf[2:35]) == WIT_ACC_GOLDEN + WIT_GYRO_GOLDEN + WIT_ANGLE_GOLDEN


def test_witmotion_angle_of_plus_180_deg_is_sent_as_minus_180():
    t = BodyTruth()
    t.yaw_rad = math.pi
    buf = bytearray(33)
    WitMotionEncoder().encode(t, buf)
    assert buf[22 + 6 : 22 + 8] == b"\x00\x80"  # -32768 = -180 deg: the same angle


# -- WitMotion cycles ------------------------------------------------------------------------------
def test_an_angle_packet_without_its_cycle_s_rates_is_no_sample():
    p = WitMotionParser()
    cycle = WIT_ACC_GOLDEN + WIT_GYRO_GOLDEN + WIT_ANGLE_GOLDEN
    assert p.feed(cycle, len(cycle)) == 1
    before = list(p.angle_rad), list(p.gyro_rps)
    other = wit_packet(0x51, 1, 2, 3, 2500) + wit_packet(0x53, 100, 200, 300, 7)  # the 0x52 packet lost
    assert p.feed(other, len(other)) == 0
    assert p.incomplete == 1
    assert (list(p.angle_rad), list(p.gyro_rps)) == before


def test_a_new_cycle_forgets_the_rates_of_an_unfinished_one():
    """Cycle k loses its angle packet, cycle k+1 its angular rate: k's rate must not join k+1's angle."""
    p = WitMotionParser()
    k = wit_packet(0x51, 1, 1, 1, 0) + wit_packet(0x52, 5, 5, 5, 0)  # 0x53 lost
    k1 = wit_packet(0x51, 2, 2, 2, 0) + wit_packet(0x53, 10, 10, 10, 0)  # 0x52 lost
    assert p.feed(k + k1, len(k + k1)) == 0
    assert (p.frames, p.incomplete, p.samples) == (4, 1, 0)


def test_other_witmotion_packet_types_verify_and_are_ignored():
    enc = WitMotionEncoder(with_mag=True)  # 0x51 0x52 0x53 0x54, the default output content
    buf = bytearray(44 * 5)
    t = BodyTruth()
    n = sum(enc.encode(t, buf, 44 * i) for i in range(5))
    p = WitMotionParser()
    assert p.feed(buf, n) == 5
    assert (p.frames, p.samples, p.incomplete, p.checksum_errors, p.garbage_bytes) == (20, 5, 0, 0, 0)


# -- round trips -----------------------------------------------------------------------------------
def body_force(imu: SerialImu):
    ra, rs, pa, ps, ya, ys = imu.mounting.resolved()
    a = imu.parser.accel_mps2
    return [rs * a[ra], ps * a[pa], ys * a[ya]]


@pytest.mark.parametrize("mount", list(MOUNTINGS), ids=list(MOUNTINGS))
def test_witmotion_round_trip_over_random_values(mount):
    mounting = MOUNTINGS[mount][0]
    rng = random.Random(7)
    port = MemPort()
    imu = SerialImu(WITMOTION, port, mounting=mounting, max_rate_rps=30.0)
    enc = WitMotionEncoder(mounting)
    t, buf = BodyTruth(), bytearray(33)
    for k in range(500):
        # |roll| < 90 deg: turned 90 deg, the body's roll is the sensor's pitch (+-90 deg)
        t.roll_rad, t.pitch_rad, t.yaw_rad = rng.uniform(-1.5, 1.5), rng.uniform(-1.4, 1.4), rng.uniform(-3.14, 3.14)
        t.roll_rate_rps, t.pitch_rate_rps, t.yaw_rate_rps = (rng.uniform(-30, 30) for _ in range(3))
        t.force_mps2 = [rng.uniform(-150, 150) for _ in range(3)]
        port.write(buf[: enc.encode(t, buf)])
        assert imu.poll(0.01 * k)
        assert abs(imu.pitch_rad - t.pitch_rad) <= WIT_ANGLE_LSB / 2 + EPS
        assert abs(imu.roll_rad - t.roll_rad) <= WIT_ANGLE_LSB / 2 + EPS
        assert abs(imu.yaw_rad - t.yaw_rad) <= WIT_ANGLE_LSB / 2 + EPS
        assert abs(imu.pitch_rate_rps - t.pitch_rate_rps) <= WIT_GYRO_LSB / 2 + EPS
        assert abs(imu.yaw_rate_rps - t.yaw_rate_rps) <= WIT_GYRO_LSB / 2 + EPS
        assert body_force(imu) == pytest.approx(t.force_mps2, abs=WIT_ACC_LSB / 2 + EPS)
    assert (imu.updates, imu.rejected, imu.parser.garbage_bytes) == (500, 0, 0)


@pytest.mark.parametrize("mount", list(MOUNTINGS), ids=list(MOUNTINGS))
def test_rvc_round_trip_over_random_values_with_derived_rates(mount):
    """A random walk (rates up to 5 rad/s, yaw across +-180 deg) with random lost samples."""
    mounting = MOUNTINGS[mount][0]
    rng = random.Random(11)
    port = MemPort()
    imu = SerialImu(BNO08X_RVC, port, mounting=mounting, max_pitch_rad=1.6)
    enc = BnoRvcEncoder(mounting, index=250)
    t, buf = BodyTruth(), bytearray(19)
    t.yaw_rad, t.roll_rad = 3.1, 0.0
    prev = None
    lost = 0
    for k in range(600):
        d = 1 if rng.random() < 0.8 else rng.randint(2, 4)
        if k:
            enc.index = (enc.index + d - 1) & 0xFF  # d - 1 samples lost on the line
            lost += d - 1
        dt = d * 0.01
        t.yaw_rad = math.remainder(t.yaw_rad + rng.uniform(-5, 5) * dt, 2 * math.pi)
        t.pitch_rad = max(-1.5, min(1.5, t.pitch_rad + rng.uniform(-5, 5) * dt))
        t.roll_rad = max(-1.5, min(1.5, t.roll_rad + rng.uniform(-5, 5) * dt))
        t.force_mps2 = [rng.uniform(-150, 150) for _ in range(3)]
        port.write(buf[: enc.encode(t, buf)])
        used = imu.poll(0.01 * k)
        assert used == (k > 0)  # the first sample has no rate: not used
        if not used:
            prev = (t.pitch_rad, t.yaw_rad)
            continue
        assert abs(imu.pitch_rad - t.pitch_rad) <= RVC_ANGLE_LSB / 2 + EPS
        assert abs(math.remainder(imu.yaw_rad - t.yaw_rad, 2 * math.pi)) <= RVC_ANGLE_LSB / 2 + EPS
        assert abs(math.remainder(imu.roll_rad - t.roll_rad, 2 * math.pi)) <= RVC_ANGLE_LSB / 2 + EPS
        rate_tol = RVC_ANGLE_LSB / dt + EPS
        assert abs(imu.pitch_rate_rps - (t.pitch_rad - prev[0]) / dt) <= rate_tol
        assert abs(imu.yaw_rate_rps - math.remainder(t.yaw_rad - prev[1], 2 * math.pi) / dt) <= rate_tol
        assert body_force(imu) == pytest.approx(t.force_mps2, abs=RVC_ACC_LSB / 2 + EPS)
        prev = (t.pitch_rad, t.yaw_rad)
    assert imu.parser.lost_samples == lost > 0
    assert (imu.updates, imu.rejected, imu.out_of_range, imu.parser.reprimes) == (599, 0, 0, 0)


# -- mounting: signs against independent geometry -----------------------------------------------------
def rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def sensor_reading(theta: float, psi: float, m: np.ndarray, theta_rate: float = 0.0, psi_rate: float = 0.0):
    """What a sensor mounted with axes ``m`` (columns in body coordinates) reads on a body pitched
    by ``theta`` (right-hand about body y: top forward, docs/model.md) and yawed by ``psi``, at rest
    apart from the rates: Z-Y-X Euler angles (roll, pitch, yaw), gyro, specific force, all computed
    from rotation matrices here, not by the code under test."""
    rb = rot(2, psi) @ rot(1, theta)  # world <- body
    rs = rb @ m  # world <- sensor
    euler = (math.atan2(rs[2, 1], rs[2, 2]), math.asin(-rs[2, 0]), math.atan2(rs[1, 0], rs[0, 0]))
    # body angular velocity of psi' about world z and theta' about the heading frame's y
    w_body = rb.T @ np.array([0.0, 0.0, psi_rate]) + np.array([0.0, theta_rate, 0.0])
    gyro = m.T @ w_body
    force = m.T @ (rb.T @ np.array([0.0, 0.0, 9.8]))  # at rest: the reaction to gravity, +g up
    return euler, gyro, force


def wit_bytes(euler, gyro, force) -> bytes:
    q = round
    return (
        wit_packet(0x51, *(q(f / WIT_ACC_LSB) for f in force), 2500)
        + wit_packet(0x52, *(q(w / WIT_GYRO_LSB) for w in gyro), 2500)
        + wit_packet(0x53, *(q(a / WIT_ANGLE_LSB) for a in euler), 0)
    )


def rvc_bytes(index: int, euler, force) -> bytes:
    roll, pitch, yaw = (round(a / RVC_ANGLE_LSB) for a in euler)
    return rvc_frame(index, yaw, pitch, roll, *(round(f / RVC_ACC_LSB) for f in force))


@pytest.mark.parametrize("mount", list(MOUNTINGS), ids=list(MOUNTINGS))
def test_a_body_pitched_forward_reads_positive_pitch_and_rate(mount):
    """theta > 0 (top forward) and theta' > 0 must come out positive through the mounting, for both
    profiles, from sensor readings built by geometry."""
    mounting, m = MOUNTINGS[mount]
    theta, rate, psi = 0.05, 0.3, 0.4
    euler, gyro, force = sensor_reading(theta, psi, m, theta_rate=rate)
    if mount == "default":  # the physics the default mapping rests on: nose down, x reads -g sin(theta)
        assert euler[1] > 0 and force[0] < 0 and force[0] == pytest.approx(-9.8 * math.sin(theta))
    wit = SerialImu(WITMOTION, MemPort(), mounting=mounting)
    wit.port.write(wit_bytes(euler, gyro, force))
    assert wit.poll(0.0)
    tol = 1e-4
    assert wit.pitch_rad == pytest.approx(theta, abs=tol) and wit.pitch_rad > 0
    assert wit.pitch_rate_rps == pytest.approx(rate, abs=2e-3) and wit.pitch_rate_rps > 0

    rvc = SerialImu(BNO08X_RVC, MemPort(), mounting=mounting)
    e0, _, f0 = sensor_reading(theta, psi, m)
    e1, _, f1 = sensor_reading(theta + rate * 0.01, psi, m)
    rvc.port.write(rvc_bytes(7, e0, f0) + rvc_bytes(8, e1, f1))
    assert rvc.poll(0.0)
    assert rvc.pitch_rad == pytest.approx(theta + rate * 0.01, abs=max(tol, 2e-4)) and rvc.pitch_rad > 0
    assert rvc.pitch_rate_rps == pytest.approx(rate, abs=RVC_ANGLE_LSB / 0.01)
    assert rvc.pitch_rate_rps > 0


@pytest.mark.parametrize("mount", list(MOUNTINGS), ids=list(MOUNTINGS))
def test_turning_left_reads_positive_yaw_rate(mount):
    mounting, m = MOUNTINGS[mount]
    euler, gyro, force = sensor_reading(0.0, 0.2, m, psi_rate=0.5)
    wit = SerialImu(WITMOTION, MemPort(), mounting=mounting)
    wit.port.write(wit_bytes(euler, gyro, force))
    assert wit.poll(0.0) and wit.yaw_rate_rps == pytest.approx(0.5, abs=2e-3)
    rvc = SerialImu(BNO08X_RVC, MemPort(), mounting=mounting)
    e0, _, f0 = sensor_reading(0.0, 0.2, m)
    e1, _, f1 = sensor_reading(0.0, 0.2 + 0.005, m)
    rvc.port.write(rvc_bytes(1, e0, f0) + rvc_bytes(2, e1, f1))
    assert rvc.poll(0.0) and rvc.yaw_rate_rps == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"pitch": ("x", 1)}, "each sensor axis once"),
        ({"roll": ("x", 1), "pitch": ("z", -1), "yaw": ("y", 1)}, r"Mounting\.yaw must be \('z', 1\)"),
        ({"roll": ("x", -1), "yaw": ("z", -1)}, r"Mounting\.yaw"),
        ({"roll": ("x", 0)}, r"Mounting\.roll"),
        ({"yaw": ("w", 1)}, r"Mounting\.yaw"),
        ({"pitch": ("y", -1)}, "mirror"),
        ({"roll": ("y", 1), "pitch": ("x", 1)}, "mirror"),
    ],
)
def test_a_mounting_that_is_no_rotation_is_refused_by_name(kw, match):
    with pytest.raises(ValueError, match=match):
        Mounting(**kw)


def test_profiles_and_parsers_refuse_bad_arguments():
    with pytest.raises(ValueError, match="known"):
        SerialImu("no-such-imu", MemPort())
    with pytest.raises(ValueError, match="silence_timeout_s"):
        SerialImu("witmotion", MemPort(), silence_timeout_s=0.0)
    with pytest.raises(ValueError, match="max_gap_samples"):
        BnoRvcParser(max_gap_samples=0)
    assert set(PROFILES) == {"witmotion", "bno08x-rvc"}


# -- RVC derived rates -----------------------------------------------------------------------------
def rvc_imu(**kw):
    return SerialImu(BNO08X_RVC, MemPort(), **kw)


def send(imu, enc, t, now_s=0.0):
    buf = bytearray(19)
    imu.port.write(buf[: enc.encode(t, buf)])
    return imu.poll(now_s)


def test_yaw_rate_has_no_spike_where_yaw_wraps_at_180_deg():
    imu, enc, t = rvc_imu(), BnoRvcEncoder(), BodyTruth()
    t.yaw_rad = 178 * DEG
    rates, yaws = [], []
    for _ in range(10):
        if send(imu, enc, t):
            rates.append(imu.yaw_rate_rps)
        yaws.append(imu.parser.angle_rad[2])
        t.yaw_rad = math.remainder(t.yaw_rad + 2.0 * 0.01, 2 * math.pi)  # 2 rad/s left, through +180
    assert len(rates) == 9 and max(yaws) > 179 * DEG and min(yaws) < -179 * DEG  # it did wrap
    assert all(abs(r - 2.0) <= RVC_ANGLE_LSB / 0.01 + EPS for r in rates)


def test_a_skipped_index_counts_lost_samples_and_stretches_the_interval():
    imu, enc, t = rvc_imu(), BnoRvcEncoder(index=254), BodyTruth()
    send(imu, enc, t)
    t.pitch_rad = 0.01
    enc.index = (enc.index + 2) & 0xFF  # two samples lost, and the index wraps 255 -> 0
    assert send(imu, enc, t)
    assert imu.parser.lost_samples == 2
    assert imu.pitch_rate_rps == pytest.approx(0.01 / 0.03, abs=RVC_ANGLE_LSB / 0.03)


@pytest.mark.parametrize("jump", [0, 11, 200])
def test_no_rate_is_derived_across_a_repeated_index_or_a_long_gap(jump):
    imu, enc, t = rvc_imu(), BnoRvcEncoder(), BodyTruth()
    send(imu, enc, t)
    assert send(imu, enc, t) and imu.updates == 1
    t.pitch_rad = 0.5  # a rate across the gap would read 0.5 rad / (jump * 10 ms)
    enc.index = (enc.index + jump - 1) & 0xFF
    assert not send(imu, enc, t)
    assert (imu.updates, imu.parser.reprimes, imu.pitch_rad) == (1, 1, 0.0)
    assert send(imu, enc, t) and imu.pitch_rad == pytest.approx(0.5, abs=RVC_ANGLE_LSB)
    assert imu.pitch_rate_rps == pytest.approx(0.0, abs=EPS)


def test_a_sample_out_of_the_plausible_range_is_counted_and_not_used():
    imu = SerialImu(WITMOTION, MemPort(), max_pitch_rad=0.5, max_rate_rps=2.0)
    enc, t, buf = WitMotionEncoder(), BodyTruth(), bytearray(33)
    t.pitch_rad, t.pitch_rate_rps = 0.2, 0.1
    imu.port.write(buf[: enc.encode(t, buf)])
    assert imu.poll(1.0)
    for name, value in (("pitch_rad", 0.6), ("pitch_rate_rps", 2.5), ("yaw_rate_rps", -2.5)):
        t2 = BodyTruth()
        t2.pitch_rad, t2.pitch_rate_rps = 0.2, 0.1
        setattr(t2, name, value)
        imu.port.write(buf[: enc.encode(t2, buf)])
        assert not imu.poll(2.0)
    assert (imu.out_of_range, imu.updates, imu.last_sample_s) == (3, 1, 1.0)
    assert (imu.pitch_rad, imu.pitch_rate_rps) == pytest.approx((0.2, 0.1), abs=1e-3)


# -- resync, torn frames, silence (in memory) ------------------------------------------------------
@pytest.mark.parametrize("profile", ["witmotion", "bno08x-rvc"])
def test_noise_full_of_header_bytes_never_changes_the_outputs(profile):
    rng = random.Random(3)
    imu = SerialImu(profile, MemPort())
    enc = WitMotionEncoder() if profile == "witmotion" else BnoRvcEncoder()
    t, buf = BodyTruth(), bytearray(64)
    t.pitch_rad = 0.1
    for _ in range(2):
        imu.port.write(buf[: enc.encode(t, buf)])
        imu.poll(0.0)
    assert imu.updates == (2 if profile == "witmotion" else 1)  # the first RVC sample only primes
    state = (imu.pitch_rad, imu.pitch_rate_rps, imu.yaw_rate_rps, imu.updates)
    header = 0x55 if profile == "witmotion" else 0xAA
    noise = bytes(rng.choice((header, 0x51, 0x53, rng.randrange(256))) for _ in range(5000))
    imu.port.write(noise)
    imu.poll(0.0)
    assert (imu.pitch_rad, imu.pitch_rate_rps, imu.yaw_rate_rps, imu.updates) == state
    # a good sample after the noise is found and used (a partial frame left by the noise is torn)
    t.pitch_rad = -0.2
    for _ in range(2):
        imu.port.write(buf[: enc.encode(t, buf)])
        imu.poll(0.0)
    assert imu.pitch_rad == pytest.approx(-0.2, abs=2e-4)


def test_a_frame_cut_by_the_next_good_frame_counts_as_torn_and_the_next_is_used():
    p = BnoRvcParser()
    cut = rvc_frame(1, 100, 200, 300, 1, 2, 3)[:10]
    good = rvc_frame(2, 10, 20, 30, 4, 5, 6)
    stream = cut + good
    assert p.feed(stream, len(stream)) == 1
    assert (p.torn, p.checksum_errors, p.garbage_bytes, p.frames, p.index) == (1, 0, 0, 1, 2)


def test_a_frame_cut_by_a_frame_that_fails_too_is_two_checksum_errors():
    p = WitMotionParser()
    bad = bytearray(wit_packet(0x52, 1, 2, 3, 4))
    bad[10] ^= 0xFF
    stream = wit_packet(0x51, 7, 8, 9, 10)[:6] + bytes(bad)
    assert p.feed(stream, len(stream)) == 0
    assert (p.torn, p.checksum_errors, p.garbage_bytes, p.frames) == (0, 2, 0, 0)


def test_silence_timeout_and_a_half_frame_dropped_at_silence():
    imu = SerialImu(BNO08X_RVC, MemPort(), silence_timeout_s=0.1)
    assert imu.silent(0.0)  # no sample yet
    enc, t = BnoRvcEncoder(), BodyTruth()
    send(imu, enc, t, 0.90)
    assert send(imu, enc, t, 1.0)
    assert imu.last_sample_s == 1.0
    assert not imu.silent(1.05) and not imu.silent(1.099)
    assert imu.silent(1.101)
    buf = bytearray(19)
    enc.encode(t, buf)
    imu.port.write(buf[:8])  # half a frame, then the line goes quiet
    assert not imu.poll(1.2) and imu.parser.pending == 8
    assert not imu.poll(1.25) and imu.parser.pending == 8  # within the timeout: still waiting
    assert not imu.poll(1.31) and imu.parser.pending == 0 and imu.parser.torn == 1
    imu.port.write(buf[8:])  # the rest, late: no header, garbage, never a sample
    assert not imu.poll(1.32)
    assert (imu.parser.garbage_bytes, imu.updates, imu.last_sample_s) == (11, 1, 1.0)


# -- through a real pseudo-terminal and pyserial ---------------------------------------------------
def no_header_inside(frame: bytes, profile: str) -> bool:
    """True if the test frame holds no header byte past its own header (the counts below are exact
    only then: a header byte inside a rejected frame is rescanned as a possible frame start)."""
    return (0x55 not in frame[1:]) if profile == "witmotion" else (0xAA not in frame[2:])


@pytest.mark.parametrize("profile", ["witmotion", "bno08x-rvc"])
def test_garbage_torn_bad_checksum_and_banner_are_counted_and_change_nothing(request, pty, profile):
    imu = open_imu(request, profile, pty.slave_path, silence_timeout_s=10.0)
    assert imu.port.timeout == 0  # pyserial, non-blocking
    wit = profile == "witmotion"
    enc = WitMotionEncoder() if wit else BnoRvcEncoder(index=40)
    t, buf = BodyTruth(), bytearray(64)
    sent = 0

    def put(data) -> None:
        nonlocal sent
        assert pty.write(data, len(data)) == len(data)
        sent += len(data)

    def frame(pitch, rate, yaw_rate) -> bytes:
        t.pitch_rad, t.pitch_rate_rps, t.yaw_rate_rps = pitch, rate, yaw_rate
        return bytes(buf[: enc.encode(t, buf)])

    if not wit:  # the first RVC sample only primes the differencing
        put(frame(0.10, 0.0, 0.0))
        poll_until(imu, lambda: imu.bytes_read == sent)
        assert imu.updates == 0
    put(frame(0.11, 0.2, 0.3))
    poll_until(imu, lambda: imu.updates == 1)
    state = (imu.pitch_rad, imu.pitch_rate_rps, imu.yaw_rate_rps, imu.last_sample_s)
    p = imu.parser
    counts = {"garbage": 0, "checksum": 0, "torn": 0}

    def check(**expected) -> None:
        counts.update(expected)
        poll_until(imu, lambda: imu.bytes_read == sent)
        assert (p.garbage_bytes, p.checksum_errors, p.torn) == (counts["garbage"], counts["checksum"], counts["torn"])
        assert imu.rejected == p.checksum_errors
        assert (imu.pitch_rad, imu.pitch_rate_rps, imu.yaw_rate_rps, imu.last_sample_s) == state
        assert imu.updates == 1

    garbage = bytes(b for b in range(256) if b not in (0x55, 0xAA))
    put(garbage)
    check(garbage=len(garbage))
    bad = bytearray(frame(-0.5, -1.0, 1.0)[-11:] if wit else frame(-0.5, -1.0, 1.0))  # a 0x53 / a frame
    bad[-1] ^= 0x5A
    assert no_header_inside(bytes(bad), profile)
    put(bad)
    check(checksum=1)
    banner = boot_banner()
    assert banner.startswith(b"%Hillcrest Labs") and 0x55 not in banner and 0xAA not in banner
    put(banner)
    check(garbage=len(garbage) + len(banner))
    cut = frame(0.9, 3.0, -3.0)[11:17] if wit else frame(0.9, 3.0, -3.0)[:10]  # half a 0x52 / a frame
    assert no_header_inside(cut, profile)
    put(cut)
    check()
    assert p.pending == len(cut)
    good = frame(0.12, 0.25, 0.35)
    put(good)
    poll_until(imu, lambda: imu.updates == 2)
    assert (p.garbage_bytes, p.checksum_errors, p.torn) == (len(garbage) + len(banner), 1, 1)
    assert imu.pitch_rad == pytest.approx(0.12, abs=2e-4)
    if wit:
        assert (imu.pitch_rate_rps, imu.yaw_rate_rps) == pytest.approx((0.25, 0.35), abs=WIT_GYRO_LSB)
    else:  # differenced from the last good sample (0.11 rad): the rejected frames were samples lost
        assert p.lost_samples == 2  # the bad-checksum frame and the torn one each took an index
        assert imu.pitch_rate_rps == pytest.approx((0.12 - 0.11) / 0.03, abs=RVC_ANGLE_LSB / 0.03)


def test_the_pty_passes_binary_bytes_unchanged_before_pyserial_opens_it(pty):
    """Raw from the start: no CR/NL translation, no line buffering, no signal or XON/XOFF bytes eaten."""
    data = b"\xaa\xaa\r\x03\x11\x13\x7f\x00\x55\x1a\x04"
    assert pty.write(data, len(data)) == len(data)
    got = b""
    deadline = time.monotonic() + 5.0
    while len(got) < len(data) and time.monotonic() < deadline:
        if select.select([pty.slave_fd], [], [], 0.1)[0]:
            got += os.read(pty.slave_fd, 64)
    assert got == data


def test_a_poll_on_an_empty_port_returns_at_once_and_reads_nothing(request, pty):
    imu = open_imu(request, "bno08x-rvc", pty.slave_path)
    assert (imu.port.timeout, imu.port.baudrate) == (0, 115200)
    result = []
    th = threading.Thread(target=lambda: result.append(imu.poll(0.0)), daemon=True)
    th.start()
    th.join(5.0)  # a blocking read would still be waiting
    assert not th.is_alive()
    assert result == [False]
    assert (imu.bytes_read, imu.parser.garbage_bytes, imu.parser.pending) == (0, 0, 0)


def test_the_witmotion_profile_opens_at_its_default_or_the_given_baud(request, pty):
    assert open_imu(request, "witmotion", pty.slave_path).port.baudrate == 9600
    assert open_imu(request, "witmotion", pty.slave_path, baud=115200).port.baudrate == 115200


# -- heap growth -----------------------------------------------------------------------------------
def _stream(profile: str, n: int) -> bytearray:
    enc = WitMotionEncoder(with_mag=True) if profile == "witmotion" else BnoRvcEncoder()
    t = BodyTruth()
    step = 44 if profile == "witmotion" else 19
    buf = bytearray(step * n)
    for k in range(n):
        t.pitch_rad = 0.3 * math.sin(0.01 * k)
        t.yaw_rad = math.remainder(0.05 * k, 2 * math.pi)
        t.pitch_rate_rps = t.yaw_rate_rps = 0.5 * math.cos(0.01 * k)
        enc.encode(t, buf, step * k)
    return buf


def _growth(run, filters):
    """(allocated blocks, traced bytes in ``filters``) that survive ``run(k0, n)`` over 10,000 frames."""
    run(0, 2000)  # warm-up
    gc.collect()
    gc.disable()
    try:
        run(2000, 2000)
        b0 = sys.getallocatedblocks()
        b1 = sys.getallocatedblocks()
        before = sys.getallocatedblocks()
        run(4000, 10_000)
        after = sys.getallocatedblocks()
        tracemalloc.start()
        run(14_000, 1000)
        snap0 = tracemalloc.take_snapshot()
        run(15_000, 10_000)
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
    finally:
        gc.enable()
    flt = [tracemalloc.Filter(True, f) for f in filters]
    diff = snap1.filter_traces(flt).compare_to(snap0.filter_traces(flt), "filename")
    return after - before - (b1 - b0), sum(s.size_diff for s in diff)


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
@pytest.mark.parametrize("profile", ["witmotion", "bno08x-rvc"])
def test_feed_holds_no_new_memory_over_10000_frames(profile):
    p = PROFILES[profile].parser()
    step = 44 if profile == "witmotion" else 19
    stream = _stream(profile, 25_000)

    def run(k0, n):
        off, end = k0 * step, (k0 + n) * step
        while off < end:
            m = min(64, end - off)  # reads of 64 bytes: frames split across feeds
            p.feed(stream, m, off)
            off += m

    blocks, traced = _growth(run, ["*hal/serial_imu.py"])
    assert p.samples == 25_000 and p.checksum_errors == 0
    # one object kept per frame would be >= 10,000 blocks / 240 kB; a few floats may sit in the
    # interpreter's free list (24 B each)
    assert blocks <= 0, f"allocated blocks grew by {blocks}"
    assert traced <= 10 * 24, f"traced growth in hal/serial_imu.py: {traced} B"


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
def test_poll_over_a_pty_holds_no_new_memory_over_10000_frames(request, pty):
    imu = open_imu(request, "bno08x-rvc", pty.slave_path)
    frames = [bytearray(19) for _ in range(256)]
    enc, t = BnoRvcEncoder(), BodyTruth()
    for k, f in enumerate(frames):
        t.pitch_rad = 0.2 * math.sin(0.05 * k)
        enc.encode(t, f)
    write, poll, p = pty.write, imu.poll, imu.parser

    def run(k0, n):
        for k in range(k0, k0 + n):
            write(frames[k & 0xFF], 19)
            s = p.samples
            while p.samples == s:  # the pty delivers asynchronously
                poll(0.0)

    blocks, traced = _growth(run, ["*hal/serial_imu.py", "*serial/*"])
    assert imu.updates == 25_000 - 1 and imu.rejected == 0 and imu.parser.garbage_bytes == 0
    assert blocks <= 0, f"allocated blocks grew by {blocks}"
    assert traced <= 10 * 24, f"traced growth in hal/serial_imu.py and pyserial: {traced} B"
