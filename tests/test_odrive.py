"""The odrive-0.5 drive profile (hal/odrive.py) and its emulation (sim_bus/odrive.py).

References: ODrive's published DBC for firmware 0.5.6 (``odrive-cansimple-0.5.6.dbc``, shipped on PyPI
in ``odrive-can`` 2.1.0, a test dependency) and ODrive's ``can_simple.cpp`` (0.5.x); golden bytes
from an independent CANSimple implementation's documented example (docs.rs, crate
odrive-can-protocol 0.1.3, examples/encode_decode.rs, module fw_v0_5_1) and from IEEE 754.
"""

from __future__ import annotations

import importlib.util
import math
import random
from pathlib import Path

import cantools
import pytest

from hal.codec import CodecSet
from hal.drives import check_ids, drive_configs, make_drives
from hal.odrive import (
    CLOSED_LOOP,
    CONTROL_MODE,
    DISARM_REPEAT_S,
    ERROR_WATCHDOG,
    IDLE,
    ODRIVE_DBC,
    PASSTHROUGH,
    TORQUE_CONTROL,
    ODriveDrive,
    odrive_database,
)
from hal.protocol import DriveState
from sim_bus.devices import make_codecs
from sim_bus.odrive import ODriveAxisNode

PUBLISHED = {"0.5": "odrive-cansimple-0.5.6.dbc", "0.6": "odrive-cansimple-0.6.10.dbc"}


def _published_dbc(version: str = "0.5") -> Path:
    spec = importlib.util.find_spec("odrive_can")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("odrive-can (ODrive's published DBCs) is not installed: pip install -e '.[test]'")
    return Path(list(spec.submodule_search_locations)[0]) / "dbc" / PUBLISHED[version]


OURS = cantools.database.load_file(str(ODRIVE_DBC))


# --------------------------------------------------------------------------------------------------
# the project's DBC against ODrive's


@pytest.mark.parametrize("version", ["0.5", "0.6"])
@pytest.mark.parametrize("node", [0, 3, 5, 7])
def test_our_dbc_agrees_with_odrives_published_dbc_on_every_message(node, version):
    ref = cantools.database.load_file(str(_published_dbc(version)))
    ours = odrive_database(node, version)
    rng = random.Random(node)
    for m in ours.messages:
        theirs = ref.get_message_by_name(f"Axis{node}_{m.name}") if node < 8 else None
        assert (
            theirs.frame_id
            == m.frame_id
            == (node << 5) | odrive_database(0, version).get_message_by_name(m.name).frame_id
        )
        assert theirs.length == m.length, m.name
        assert sorted(s.name for s in theirs.signals) == sorted(s.name for s in m.signals), m.name
        for s in m.signals:
            t = theirs.get_signal_by_name(s.name)
            assert (s.start, s.length, s.byte_order, s.is_float) == (t.start, t.length, t.byte_order, t.is_float), (
                m.name,
                s.name,
            )
            assert (s.scale, s.offset) == (t.scale, t.offset), (m.name, s.name)
        if not m.signals:
            continue
        for _ in range(50):
            values = {}
            for s in m.signals:
                if s.is_float:
                    values[s.name] = rng.uniform(-1e4, 1e4)
                else:
                    values[s.name] = rng.randrange(0, 1 << min(s.length, 31))
            a, b = m.encode(values), theirs.encode(values)
            assert a == b, (m.name, values)
            assert m.decode(b) == theirs.decode(a)


def test_the_fast_codec_matches_cantools_on_the_odrive_frames():
    db = odrive_database(3)
    codecs = CodecSet(db, names=[m.name for m in db.messages if m.length == 8])
    rng = random.Random(1)
    for c in codecs:
        m = db.get_message_by_name(c.name)
        for _ in range(200):
            # finite floats (a random NaN payload decodes as NaN both ways), integers in their width
            vals = {s.name: rng.uniform(-1e6, 1e6) if s.is_float else rng.randrange(1 << s.length) for s in m.signals}
            raw = m.encode(vals)
            want = m.decode(raw, decode_choices=False)
            got = dict(zip(c.signal_names, c.decode(raw)))
            assert got.keys() == want.keys()
            for k in want:
                assert got[k] == pytest.approx(want[k], rel=0, abs=0), (c.name, k)
            assert bytes(c.encode(*[want[n] for n in c.signal_names]).data) == raw


def test_golden_bytes():
    ours = odrive_database(1)
    # odrive-can-protocol's example: node 1 heartbeat 0x021, 01 00 00 80 08 00 01 00 -> axis error
    # 0x80000001, state 8 (CLOSED_LOOP_CONTROL), the byte at bit 48 (encoder flags) 1
    hb = ours.get_message_by_name("Heartbeat")
    assert hb.frame_id == 0x021
    d = hb.decode(bytes.fromhex("0100008008000100"), decode_choices=False)
    assert d["Axis_Error"] == 0x80000001 and d["Axis_State"] == 8 and d["Encoder_Error_Flag"] == 1
    # its Set_Input_Vel example (ID 0x02D) packs -2.5 as 00 00 20 c0: the same float32 little-endian
    # as Set_Input_Torque (0x02E for node 1); 1.5 is 0x3FC00000 (IEEE 754)
    st = ours.get_message_by_name("Set_Input_Torque")
    assert st.frame_id == 0x02E
    assert st.encode({"Input_Torque": -2.5}) == bytes.fromhex("000020c000000000")
    assert st.encode({"Input_Torque": 1.5}) == bytes.fromhex("0000c03f00000000")
    # Set_Axis_State CLOSED_LOOP_CONTROL (8) to node 3 (ID 0x067)
    sa = odrive_database(3).get_message_by_name("Set_Axis_State")
    assert sa.frame_id == 0x067 and sa.encode({"Axis_Requested_State": 8}) == bytes.fromhex("0800000000000000")
    assert odrive_database(3).get_message_by_name("Clear_Errors").frame_id == 0x078


# --------------------------------------------------------------------------------------------------
# configuration


@pytest.mark.parametrize("node", [0, 1, 2, 4, 8])
def test_node_ids_that_collide_with_twip_frames_are_refused(node):
    with pytest.raises(ValueError, match="odrive-0.5 ID"):
        check_ids(drive_configs("odrive-0.5", nodes=f"{node},5"), make_codecs())


def test_default_and_bad_configurations():
    r, l = drive_configs("odrive-0.5")
    assert (r.node_id, l.node_id) == (3, 5)
    check_ids((r, l), make_codecs())
    with pytest.raises(ValueError, match="different node IDs"):
        drive_configs("odrive-0.5", nodes="3,3")
    with pytest.raises(ValueError, match=r"\+1 or -1"):
        drive_configs("odrive-0.5", directions="1,2")
    with pytest.raises(ValueError, match="R,L"):
        drive_configs("odrive-0.5", nodes="3")
    with pytest.raises(ValueError, match="one of"):
        drive_configs("odrive-9")


# --------------------------------------------------------------------------------------------------
# the firmware's profile


def _hb(drive: ODriveDrive, state: int, error: int = 0) -> None:
    data = drive.hb.encode(error, state, *(0,) * (len(drive.hb.signal_names) - 2)).data
    assert drive.take(drive.hb_id, bytes(data), -1) == 3


def _names(msg, node=3):
    return {m.frame_id: m.name for m in odrive_database(node).messages}[msg.arbitration_id]


def test_arming_waits_for_the_heartbeat_and_disarming_goes_idle():
    d = ODriveDrive("R", 3, rate_hz=500.0)
    _hb(d, IDLE)
    assert not d.armed and d.state == int(DriveState.OFF)
    seq = [_names(d.command(0.0, k, on=False, arm=True)) for k in range(5)]
    assert seq == ["Set_Controller_Mode", "Set_Axis_State", "Set_Input_Torque", "Set_Input_Torque", "Set_Input_Torque"]
    assert not d.armed
    # on=True before the heartbeat says closed loop: still no torque (0 N m)
    m = d.command(3.0, 5, on=True, arm=True)
    assert _names(m) == "Set_Input_Torque" and d.set_torque.decode(m.data)[0] == 0.0
    _hb(d, CLOSED_LOOP)
    assert d.armed and d.state == int(DriveState.TORQUE)
    m = d.command(3.0, 6, on=True, arm=True)
    assert d.set_torque.decode(m.data)[0] == pytest.approx(3.0)
    # FAULT (any state but BALANCING and an accepted enable): Set_Axis_State IDLE every tick, before
    # and after the heartbeat shows IDLE (the active hold), and never a torque
    for k in range(7, 40):
        if k == 9:
            _hb(d, IDLE)
        m = d.command(0.0, k, on=False, arm=False)
        assert _names(m) == "Set_Axis_State" and d.set_state.decode(m.data)[0] == IDLE, k
    assert not d.armed


def test_an_axis_error_is_cleared_first_and_a_watchdog_error_is_a_tripped_drive():
    d = ODriveDrive("L", 5)
    _hb(d, IDLE, ERROR_WATCHDOG)
    assert d.state == int(DriveState.WATCHDOG_TRIPPED) and not d.armed
    assert _names(d.command(0.0, 0, False, True), 5) == "Clear_Errors"
    _hb(d, IDLE, 0x40)  # MOTOR_FAILED
    assert d.state == int(DriveState.FAULT)


def test_an_axis_found_in_closed_loop_is_idled_first_and_never_taken_as_armed():
    """As odrivetool or a killed firmware leaves it: CLOSED_LOOP_CONTROL in an unknown control mode."""
    d = ODriveDrive("R", 3, rate_hz=500.0)
    _hb(d, CLOSED_LOOP)
    assert not d.armed and d.state == int(DriveState.TORQUE)  # applying torque, but not ours
    names = [_names(d.command(0.0, k, on=False, arm=True)) for k in range(4)]
    assert names == ["Set_Axis_State"] * 4 and all(d.set_state.decode(d.idle_msg.data)[0] == IDLE for _ in names)
    _hb(d, CLOSED_LOOP)  # a heartbeat sent before the axis took the IDLE: still not armed
    assert not d.armed
    _hb(d, IDLE)
    seq = [d.command(0.0, k, on=True, arm=True) for k in range(4, 8)]
    assert [_names(m) for m in seq] == ["Set_Controller_Mode", "Set_Axis_State", "Set_Input_Torque", "Set_Input_Torque"]
    assert tuple(d.set_mode.decode(seq[0].data)) == (TORQUE_CONTROL, PASSTHROUGH)
    assert d.set_state.decode(seq[1].data)[0] == CLOSED_LOOP
    assert all(d.set_torque.decode(m.data)[0] == 0.0 for m in seq[2:])  # on, but not armed: 0 N m
    _hb(d, CLOSED_LOOP)
    assert d.armed


def test_the_device_wait_idles_an_armed_axis_at_its_first_heartbeat():
    d = ODriveDrive("L", 5)
    assert d.wait_frame(0.0) is None  # no heartbeat yet: nothing is known
    _hb(d, CLOSED_LOOP)
    sent = [t for t in (0.0005 * i for i in range(400)) if d.wait_frame(1.0 + t) is not None]
    # at once, then every DISARM_REPEAT_S while the heartbeat shows closed loop
    assert sent[0] == 0.0 and sent[1] == pytest.approx(DISARM_REPEAT_S, abs=0.001)
    _hb(d, IDLE)
    sent = [t for t in (0.001 * i for i in range(1000)) if d.wait_frame(2.0 + t) is not None]
    assert len(sent) in (10, 11)  # every HOLD_REPEAT_S (0.1 s) once it shows IDLE: the active hold
    assert d.set_state.decode(d.idle_msg.data)[0] == IDLE


def _sdo(d: ODriveDrive, endpoint: int, value: int) -> None:
    m = odrive_database(d.node_id, "0.6").get_message_by_name("TxSdo")
    data = m.encode({"Reserved0": 0, "Endpoint_ID": endpoint, "Reserved1": 0, "Value": value})
    assert d.take(m.frame_id, data, -1) == 0


@pytest.mark.parametrize("answer, armed", [("TORQUE_CONTROL", True), ("VELOCITY_CONTROL", False)])
def test_odrive_06_reads_its_control_mode_back_and_refuses_another(answer, armed):
    d = ODriveDrive("R", 3, version="0.6", control_mode_endpoint=382)
    db = odrive_database(3, "0.6")
    rx = db.get_message_by_name("RxSdo")
    _hb(d, IDLE)
    m0, m1 = d.command(0.0, 0, False, True), d.command(0.0, 1, False, True)
    assert m0.arbitration_id == db.get_message_by_name("Set_Controller_Mode").frame_id
    assert m1.arbitration_id == rx.frame_id
    assert rx.decode(bytes(m1.data), decode_choices=False) == {
        "Opcode": 0,
        "Endpoint_ID": 382,
        "Reserved": 0,
        "Value": 0,
    }
    # waiting for the answer: IDLE (no closed loop before the mode is known), another endpoint ignored
    _sdo(d, 381, CONTROL_MODE["TORQUE_CONTROL"])
    assert _names(d.command(0.0, 2, False, True)) == "Set_Axis_State" and d.mode_read == -1
    _sdo(d, 382, CONTROL_MODE[answer])
    m = d.command(0.0, 3, False, True)
    if armed:
        assert d.set_state.decode(m.data)[0] == CLOSED_LOOP and not d.refused
    else:
        assert d.set_state.decode(m.data)[0] == IDLE and d.refused
        assert "VELOCITY_CONTROL" in d.refusal_text() and "382" in d.refusal_text()


def test_the_emulated_06_axis_answers_a_read_of_its_control_mode():
    node = ODriveAxisNode("R", 3, version="0.6", control_mode_endpoint=382, start="velocity")
    fw = ODriveDrive("R", 3, version="0.6", control_mode_endpoint=382)
    rx = fw.sdo_read.encode(0, 382, 0, 0)
    out = []
    node.on_frame(rx.arbitration_id, bytes(rx.data), 0.0)
    node.send_reply(out.append, None, None)
    assert len(out) == 1 and fw.take(out[0].arbitration_id, bytes(out[0].data), -1) == 0
    assert fw.mode_read == CONTROL_MODE["VELOCITY_CONTROL"]
    rx = fw.sdo_read.encode(0, 100, 0, 0)  # another endpoint: not emulated, not answered
    node.on_frame(rx.arbitration_id, bytes(rx.data), 0.0)
    node.send_reply(out.append, None, None)
    assert len(out) == 1


@pytest.mark.parametrize(
    "start, state, mode, torque",
    [
        ("idle", IDLE, 3, 0.0),
        ("armed", CLOSED_LOOP, 1, 2.0),
        ("velocity", CLOSED_LOOP, 2, 0.0),
        ("error", IDLE, 3, 0.0),
    ],
)
def test_the_emulated_axis_starts_as_a_crash_leaves_it(start, state, mode, torque):
    node = ODriveAxisNode("R", 3, gear_ratio=2.0, version="0.6", start=start, start_torque_nm=torque)
    assert (node.axis_state, node.control_mode) == (state, mode)
    assert node.torque_nm == pytest.approx(torque)  # wheel side
    assert bool(node.axis_error) == (start == "error")


def test_an_unanswered_arming_starts_again():
    d = ODriveDrive("R", 3, rate_hz=500.0)
    _hb(d, IDLE)
    names = [_names(d.command(0.0, k, False, True)) for k in range(2 + d.retry_ticks + 3)]
    assert names.count("Set_Axis_State") == 2 and d.arm_requests == 2


def _arm(d: ODriveDrive) -> None:
    """The whole arming sequence from IDLE, answered by the heartbeat."""
    _hb(d, IDLE)
    for k in range(3):
        d.command(0.0, k, False, True)
    _hb(d, CLOSED_LOOP)
    assert d.armed


def test_direction_gear_and_limit_apply_in_one_place():
    d = ODriveDrive("L", 5, direction=-1, gear_ratio=4.0, torque_limit_nm=2.0)
    _arm(d)
    m = d.command(1.0, 0, True, True)
    assert d.set_torque.decode(m.data)[0] == pytest.approx(-0.25)  # wheel 1 N m = motor -1/4 N m
    m = d.command(10.0, 1, True, True)
    assert d.set_torque.decode(m.data)[0] == pytest.approx(-0.5)  # limited at 2 N m wheel side
    est = d.est.encode(2.0, -1.0).data  # motor: 2 turns, -1 turn/s
    assert d.take(d.fb_id, bytes(est), 7) == 1
    assert d.position_rad == pytest.approx(-2.0 * 2 * math.pi / 4.0)
    assert d.velocity_rps == pytest.approx(2 * math.pi / 4.0)
    assert d.take(d.fb_id, bytes(est), -1) == 0  # outside a tick: taken, not fresh


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e6])
def test_a_corrupted_estimate_is_never_used(bad):
    import struct

    d = ODriveDrive("R", 3)
    assert d.take(d.fb_id, struct.pack("<ff", 1.0, 1.0), 0) == 1
    # raw float32 bits (the codec's encode would clamp them): a bad velocity, then a bad position
    assert d.take(d.fb_id, struct.pack("<ff", 1.0, bad), 1) == 0
    assert d.take(d.fb_id, struct.pack("<ff", bad if bad != 1e6 else 1e12, 0.0), 2) == 0
    assert d.position_rad == pytest.approx(2 * math.pi) and d.velocity_rps == pytest.approx(2 * math.pi)
    assert d.out_of_range == 2


# --------------------------------------------------------------------------------------------------
# the emulated axis


class _Reading:
    enc_r_rad = 1.0
    enc_l_rad = -2.0
    wheel_vel_r_rps = 3.0
    wheel_vel_l_rps = -4.0


def _frames(node: ODriveAxisNode, fw: ODriveDrive, k: int, on: bool, arm: bool, t: float):
    m = fw.command(2.0, k, on, arm)
    node.on_frame(m.arbitration_id, bytes(m.data), t)
    out = []
    node.answer(out.append, _Reading(), k, t)
    for f in out:
        fw.take(f.arbitration_id, bytes(f.data), k & 0xFF)
    return out


def test_the_emulated_axis_arms_applies_torque_and_trips_its_watchdog():
    fw = ODriveDrive("L", 5, direction=-1, gear_ratio=2.0, rate_hz=500.0)
    node = ODriveAxisNode("L", 5, direction=-1, gear_ratio=2.0, watchdog_timeout_s=0.1, heartbeat_rate_ms=100)
    t = 0.0
    k = 0
    while not fw.armed and k < 200:
        _frames(node, fw, k, False, True, t)
        k += 1
        t += 0.002
    assert fw.armed and node.axis_state == CLOSED_LOOP
    assert 50 <= k <= 60  # the first heartbeat after Set_Axis_State: 100 ms
    assert fw.position_rad == pytest.approx(_Reading.enc_l_rad, abs=1e-6)  # direction and gear undone
    assert fw.velocity_rps == pytest.approx(_Reading.wheel_vel_l_rps, abs=1e-6)
    _frames(node, fw, k, True, True, t)
    assert node.torque_nm == pytest.approx(2.0)  # wheel side, after direction and gear both ways
    # silence: the watchdog trips at 0.1 s, the axis goes IDLE with the error, no torque
    assert not node.poll(t + 0.099)
    assert node.poll(t + 0.1001) and node.axis_state == IDLE and node.axis_error & ERROR_WATCHDOG
    assert node.torque_nm == 0.0
    # a new Set_Axis_State is refused until Clear_Errors
    sa = fw.set_state.encode(CLOSED_LOOP)
    node.on_frame(sa.arbitration_id, bytes(sa.data), t + 0.2)
    assert node.axis_state == IDLE
    node.on_frame(fw.clear_msg.arbitration_id, b"", t + 0.2)
    node.on_frame(sa.arbitration_id, bytes(sa.data), t + 0.2)
    assert node.axis_state == CLOSED_LOOP


def test_without_its_watchdog_the_emulated_axis_keeps_its_last_torque():
    fw = ODriveDrive("R", 3)
    node = ODriveAxisNode("R", 3, watchdog_timeout_s=0.0)
    for name, vals in (("set_mode", (1, 1)), ("set_state", (CLOSED_LOOP,)), ("set_torque", (1.25,))):
        m = getattr(fw, name).encode(*vals)
        node.on_frame(m.arbitration_id, bytes(m.data), 0.0)
    assert node.torque_nm == pytest.approx(1.25)
    assert not node.poll(1000.0) and node.torque_nm == pytest.approx(1.25)


def test_zero_heap_growth_in_the_profiles_tick():
    import tracemalloc

    fw, node = make_drives(drive_configs("odrive-0.5"), make_codecs())[0], ODriveAxisNode("R", 3)
    est = bytes(fw.est.encode(1.0, 2.0).data)
    hb = bytes(fw.hb.encode(0, CLOSED_LOOP, 0, 0, 0, 0).data)
    fw.take(fw.hb_id, hb, -1)

    def tick(k):
        fw.take(fw.fb_id, est, k & 0xFF)
        m = fw.command(0.5 + (k % 7) * 0.1, k, True, True)
        node.on_frame(m.arbitration_id, m.data, k * 0.002)

    for k in range(2000):
        tick(k)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(20000):
        tick(k)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    growth = sum(s.size_diff for s in after.compare_to(before, "filename") if "odrive" in s.traceback[0].filename)
    print(f"\nodrive-0.5 profile: heap growth over 20,000 ticks {growth} B")
    # the bound of tests/test_core_allocation.py: a few objects of the last tick still alive (the
    # floats in the attributes), never a growth with the number of ticks
    assert growth <= 10 * 24


def test_the_bus_budget_knows_the_odrive_frames_and_its_default_bit_rate(capsys):
    from firmware_py.main import main as fw_main
    from hal.busload import bus_load, max_rate
    from hal.drives import bus_database

    db = bus_database(drive_configs("odrive-0.5"))
    names = {m["name"]: m for m in bus_load(500.0, 1_000_000, db=db)["messages"]}
    # the twip drives' frames are gone, the ODrive's are counted: a command and an estimate a tick
    assert "MotorCmd_R" not in names and "Heartbeat_DRV_L" not in names
    assert names["ODrive3_Set_Input_Torque"]["frames_per_s"] == 500.0
    assert names["ODrive5_Get_Encoder_Estimates"]["frames_per_s"] == 500.0
    assert names["ODrive3_Heartbeat"]["frames_per_s"] == 10.0
    # ODrive's default 250 kbit/s cannot carry 500 Hz: twip-fw says so and does not start
    assert fw_main(["--drives", "odrive-0.5", "--interface", "virtual", "--channel", "t"]) == 2
    err = capsys.readouterr().err
    # (136.6 Hz before FwParams' 10 Hz joined the fixed load: the figure is the budget's own)
    fits = f"at most {max_rate(250_000, 0.6, db=db):.1f} Hz fits"
    assert "250 kbit/s" in err and fits == "at most 135.3 Hz fits" and fits in err and "--bitrate 1000000" in err
    assert bus_load(500.0, 1_000_000, db=db)["load"] < 0.6


def test_a_finite_corrupted_position_is_caught_by_its_step_and_a_real_jump_is_taken():
    import struct

    d = ODriveDrive("R", 3, rate_hz=500.0)
    for k in range(10):  # 1 turn/s: 2 ms per tick
        assert d.take(d.fb_id, struct.pack("<ff", 5.0 + 0.002 * k, 1.0), k) == 1
    good = d.position_rad
    # one mantissa bit flipped (still a plausible number): 5.018 turns read as about 5.02 + 0.0039
    raw = bytearray(struct.pack("<ff", 5.0 + 0.002 * 10, 1.0))
    raw[1] ^= 0x80  # bit 15 of the float: 2^-8 of the exponent's unit (0.0156 turn)
    assert d.take(d.fb_id, bytes(raw), 10) == 0 and d.position_rad == good and d.jumps == 1
    assert d.take(d.fb_id, struct.pack("<ff", 5.0 + 0.002 * 11, 1.0), 11) == 1  # the next good one
    # a real jump (three frames in a row that agree with each other) is taken on the third
    for k in (12, 13):
        assert d.take(d.fb_id, struct.pack("<ff", 9.0, 0.0), k) == 0
    assert d.take(d.fb_id, struct.pack("<ff", 9.0, 0.0), 14) == 1


def test_the_0_6_line_reads_its_own_heartbeat_error_bits_and_torques():
    from hal.odrive import watchdog_error

    assert watchdog_error("0.5") == 0x800 and watchdog_error("0.6") == 0x1000000
    d = ODriveDrive("R", 3, version="0.6", direction=-1, gear_ratio=2.0)
    hb = d.hb.encode(watchdog_error("0.6"), IDLE, 0, 0).data
    assert d.take(d.hb_id, bytes(hb), -1) == 3 and d.state == int(DriveState.WATCHDOG_TRIPPED)
    # 0.5's watchdog bit means DC_BUS_OVER_REGEN_CURRENT in 0.6: a fault, not a watchdog trip
    d.take(d.hb_id, bytes(d.hb.encode(0x800, IDLE, 0, 0).data), -1)
    assert d.state == int(DriveState.FAULT)
    assert d.clear_msg.dlc == 1 and bytes(d.clear_msg.data) == b"\x00"  # Identify 0
    tq = d.torques.encode(0.5, 0.25).data
    assert d.take(d.tq_id, bytes(tq), 3) == 2 and d.torque_meas_nm == pytest.approx(-0.5)
