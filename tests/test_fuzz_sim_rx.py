"""Fuzzing the simulator's receive path (hypothesis), as tests/test_fuzz_rx.py fuzzes the firmware's:
random IDs, lengths, flags and bytes; torque commands, Syncs and firmware heartbeats with a valid
alive counter and CRC and random values. ``SimServer._take`` (every frame the simulator reads goes
through it) never raises, counts every frame, never stops on anything but the firmware's STOPPED
heartbeat, and the plant stays finite with the drives' torque within the DBC's range."""

import math
import uuid

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.bus import BusConfig, open_node_bus
from hal.codec import CodecSet
from hal.e2e import E2EProtector
from hal.protocol import NmtState
from sim_bus.scenarios import Command, Scenario
from sim_bus.server import SimServer

CODECS = CodecSet.from_dbc()
# what the firmware sends (and the simulator reads), and the host-side frames another node could put on the bus
RX = ("Sync", "MotorCmd_R", "MotorCmd_L", "Heartbeat_FW", "DriveCmd", "FwStatus")
TORQUE = CODECS["MotorCmd_R"].signals[3]
T_MAX = max(abs(TORQUE.to_physical(TORQUE.bit_min)), abs(TORQUE.to_physical(TORQUE.bit_max)))
STOPPED = CODECS["Heartbeat_FW"]
STATE_STOPPED = int(NmtState["STOPPED"])  # Heartbeat_FW_State of a firmware that ended
SC = Scenario(
    name="fuzz",
    figure="",
    description="flat, standing",
    duration_s=10.0,
    terrain=((-1.0, 0.0),),
    commands=(Command(0.0, 0.0),),
    seed=3,
)


@pytest.fixture(scope="module")
def bus():
    b = open_node_bus(BusConfig("virtual", f"twip-simfuzz-{uuid.uuid4().hex}"))
    yield b
    b.shutdown()


def check(server, n):
    st = server.stats
    assert st.frames_received == n
    p = server.plant
    for name in ("x_m", "theta_rad", "psi_rad", "v_mps", "theta_rate_rps", "yaw_rate_rps", "t_s"):
        assert math.isfinite(getattr(p, name)), name
    for d in (server.drv_r, server.drv_l):
        assert math.isfinite(d.torque_nm) and abs(d.torque_nm) <= T_MAX + 1e-9
    assert math.isfinite(p.tau_r_applied_nm) and math.isfinite(p.tau_l_applied_nm)


# IDs: mostly those the simulator reads (a random 11-bit ID hits one of them once in 500 draws)
READ_IDS = sorted({CODECS[n].frame_id for n in RX})
RARE = st.sampled_from((False, False, False, True))  # extended, remote, error: a quarter each
raw = st.lists(
    st.tuples(
        st.one_of(st.sampled_from(READ_IDS), st.integers(0, 0x7FF)),
        st.one_of(st.sampled_from((0, 8)), st.integers(0, 8)),
        st.binary(min_size=8, max_size=8),
        RARE,
        RARE,
        RARE,
    ),
    min_size=1,
    max_size=40,
)


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(raw)
def test_random_frames_never_raise(bus, fr):
    server = SimServer(SC, bus, idle_timeout_s=2.0)
    n = 0
    for aid, dlc, data, ext, remote, err in fr:
        msg = can.Message(
            arbitration_id=aid,
            data=b"" if remote else data[:dlc],
            dlc=dlc,
            is_extended_id=ext,
            is_remote_frame=remote,
            is_error_frame=err,
        )
        stop = server._take(msg)
        n += 1
        is_stop = aid == STOPPED.frame_id and not (ext or remote or err) and dlc == 8 and data[0] == STATE_STOPPED
        assert stop == ("fw-stopped" if is_stop else "")
    check(server, n)


def signal_values(codec):
    """One frame of ``codec``: every signal anywhere in its raw range."""
    return st.tuples(*[st.integers(s.bit_min, s.bit_max).map(lambda r, s=s: s.to_physical(r)) for s in codec.signals])


valid = st.lists(
    st.sampled_from(RX).flatmap(lambda n: st.tuples(st.just(n), signal_values(CODECS[n]))), min_size=1, max_size=60
)


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(valid)
def test_valid_crc_frames_with_random_values_keep_the_plant_finite(bus, fr):
    server = SimServer(SC, bus, idle_timeout_s=2.0)
    prot = {n: E2EProtector(CODECS[n]) for n in RX if CODECS[n].has_e2e}
    n = 0
    for name, values in fr:
        m = CODECS[name].encode(*values)
        if name in prot:
            prot[name].protect(m.data)
        server._take(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
        n += 1
    check(server, n)


def test_a_valid_torque_command_is_applied_and_a_corrupted_one_is_not(bus):
    """The fuzzing's counterpart: the receive path does act on good frames (not a path that ignores all)."""
    server = SimServer(SC, bus, idle_timeout_s=2.0)
    p = E2EProtector(CODECS["MotorCmd_R"])
    m = CODECS["MotorCmd_R"].encode(0, 0, 1, 3.0, 0)
    p.protect(m.data)
    server._take(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
    assert server.drv_r.torque_nm == pytest.approx(3.0)
    m = CODECS["MotorCmd_R"].encode(0, 0, 1, 9.0, 1)
    p.protect(m.data)
    m.data[3] ^= 0x40
    server._take(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
    assert server.drv_r.torque_nm == pytest.approx(3.0) and server.drv_r.bad_frames == 1
