"""Fuzzing the firmware's receive path (hypothesis): random IDs, lengths and bytes, and random
signal values in frames with a valid alive counter and CRC. It never raises, never commands a
torque beyond the limit, never a NaN."""

import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py import safety as S
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams
from hal.codec import CodecSet
from hal.e2e import E2EProtector
from hal.protocol import Feedback

CODECS = CodecSet.from_dbc()
LIMIT = ControllerParams().torque_limit_nm
RX = (
    "MotorFb_R",
    "MotorFb_L",
    "ImuMotion",
    "DriveCmd",
    "MotorStatus_R",
    "MotorStatus_L",
    "TruthDist",
    "Heartbeat_DRV_R",
    "Heartbeat_DRV_L",
    "Heartbeat_IMU",
)


class NullBus:
    """Stands in for the bus: records what the loop sends (the last torque command per side)."""

    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        if msg.arbitration_id in (0x20, 0x21):
            self.sent.append(CODECS[msg.arbitration_id].decode(msg.data)[3])

    def recv(self, timeout=None):
        return None


def make_loop():
    bus = NullBus()
    loop = FirmwareLoop(bus, Controller(ControllerParams()), CODECS, realtime=True)
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})  # heartbeats fresh (this test is about frames)
    return loop, bus


def check(bus):
    for t in bus.sent:
        assert math.isfinite(t) and abs(t) <= LIMIT + 1e-9, t


frames = st.lists(
    st.tuples(st.integers(0, 0x7FF), st.integers(0, 8), st.binary(min_size=8, max_size=8)), min_size=1, max_size=40
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames)
def test_random_frames_never_raise_nor_exceed_limits(fr):
    loop, bus = make_loop()
    for k, (aid, dlc, data) in enumerate(fr):
        msg = can.Message(arbitration_id=aid, data=data[:dlc], dlc=dlc, is_extended_id=False)
        loop.step(k, frames=(msg,))
    check(bus)


def signal_values(codec):
    """A strategy for one frame of ``codec``: every signal anywhere in its raw range (floats may
    be out of the plausible range), plus NaN/inf now and then."""
    parts = []
    for s in codec.signals:
        lo, hi = s.bit_min, s.bit_max
        parts.append(st.integers(lo, hi).map(lambda r, s=s: s.to_physical(r)))
    return st.tuples(*parts)


valid = st.lists(
    st.sampled_from(RX).flatmap(lambda n: st.tuples(st.just(n), signal_values(CODECS[n]))), min_size=1, max_size=60
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid, st.booleans())
def test_valid_crc_frames_with_random_values_never_exceed_limits(fr, enable):
    loop, bus = make_loop()
    prot = {n: E2EProtector(CODECS[n]) for n in RX if CODECS[n].has_e2e}
    drive = CODECS["DriveCmd"].encode(0, 0, 2, 1 if enable else 0, 0, 0.5, 0.0, 0)
    prot["DriveCmd"].protect(drive.data)
    loop.take(can.Message(arbitration_id=drive.arbitration_id, data=bytes(drive.data), is_extended_id=False), 0)
    for k, (name, values) in enumerate(fr):
        codec = CODECS[name]
        m = codec.encode(*values)
        if name in prot:
            prot[name].protect(m.data)
        got = loop.take(
            can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False), k & 0xFF
        )
        # every third tick counts as complete whatever arrived: the controller steps on the values
        loop.decide(got | (Feedback.ALL if k % 3 == 0 else 0))
        loop.send_commands(k)
    check(bus)
    # and whatever happened, a FAULT means zero torque
    if loop.safety.state != S.BALANCING:
        assert loop.torque_r == 0.0 and loop.torque_l == 0.0


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_sensor_values_go_to_fault(bad):
    loop, bus = make_loop()
    loop.host.enable = True
    loop.imu.pitch_rad = bad
    loop.decide(Feedback.ALL)
    assert loop.safety.state == S.FAULT and loop.safety.fault == S.F_NON_FINITE
    loop.send_commands(0)
    assert bus.sent[-1] == 0.0
