"""The cubemars-mit drive profile end to end: the firmware's drive object (hal.cubemars.CubeMarsWheel)
and the simulator's node (sim_bus.cubemars.AkMotorNode) frame by frame, then twip-fw with
``--drives cubemars-mit`` against twip-sim's emulated AK motors over udp_multicast: the closed loop
in lockstep, and SIGKILL of twip-fw in real time. The left motor is mirrored (direction -1).

Numbers (AK80-9, [M] p.50 ranges, docs/devices/cubemars.md): torque LSB 36/4095 = 8.79 mN m,
position LSB 25/65535 = 0.381 mrad, velocity LSB 100/4095 = 0.0244 rad/s. The firmware truncates
([BK] float_to_uint), so a decoded value is within one LSB below the true one.
"""

from __future__ import annotations

import gc
import math
import os
import signal
import sys
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import can
import pytest
from conftest import bus_config, wait_balancing

from hal.cubemars import (
    DISARM_REPEAT_TICKS,
    ENTER_FRAME,
    EXIT_FRAME,
    MODELS,
    CubeMarsWheel,
    bus_ids,
    bus_messages,
    filter_alias_ids,
    is_special,
    master_id_for,
    record_commands,
    uint_to_float,
)
from hal.drives import DriveConfig, bus_database, check_ids, drive_configs, make_drives, profile_args
from hal.protocol import DriveState
from sim_bus.cubemars import AkMotorNode, EmulatedAk, make_node
from sim_bus.devices import make_codecs

ROOT = Path(__file__).resolve().parents[1]
AK = MODELS["AK80-9"]
T_LSB, P_LSB = AK.t_lsb, AK.p_lsb
DRIVES = drive_configs("cubemars-mit", nodes="6,7", directions="1,-1", model="AK80-9")
ZERO = bytes.fromhex("7fff7ff0000007ff")  # p = v = mid code, Kp = Kd = 0, torque 2047 (0 N m truncated)


def torque_of(data, model=AK) -> float:
    """The motor torque (t_ff) of a command frame."""
    return uint_to_float(((data[6] & 0xF) << 8) | data[7], model.t_min, model.t_max, 12)


def kp_kd_codes(data) -> tuple[int, int]:
    return ((data[3] & 0xF) << 8) | data[4], (data[5] << 4) | (data[6] >> 4)


def reading(pos_r=0.0, vel_r=0.0, pos_l=0.0, vel_l=0.0):
    return SimpleNamespace(enc_r_rad=pos_r, wheel_vel_r_rps=vel_r, enc_l_rad=pos_l, wheel_vel_l_rps=vel_l)


def plant(tau_r=0.0, tau_l=0.0):
    return SimpleNamespace(tau_r_applied_nm=tau_r, tau_l_applied_nm=tau_l)


def reply(pos=0.0, vel=0.0, tq=0.0, motor_id=1, error=0, length=8, direction=1, gear=1.0) -> bytes:
    emu = EmulatedAk(AK, motor_id, direction=direction, gear=gear, reply_length=length, error_code=error)
    return bytes(emu.reply(pos, vel, tq))


def armed_wheel(**kw) -> CubeMarsWheel:
    w = CubeMarsWheel("R", 1, **kw)
    w.command(0.0, 0, False, True)  # zero
    w.command(0.0, 1, False, True)  # enter
    assert w.take(w.reply_id, reply(), 2) == 4
    assert w.armed
    return w


# --- the firmware's drive object -----------------------------------------------------------------


def test_ids_the_master_id_is_the_motor_id_plus_8_and_clear_of_the_twip_dbc():
    r, l = make_drives(DRIVES, make_codecs())
    assert (r.tx_ids, r.read_ids, l.tx_ids, l.read_ids) == ({6}, {14}, {7}, {15})
    assert bus_ids(DRIVES[0]) == (6, 14) and master_id_for(119) == 127
    with pytest.raises(ValueError, match="1..119"):
        master_id_for(120)
    # motor 8 answers on 16, the twip Sync: refused by hal.drives.check_ids
    with pytest.raises(ValueError, match="0x010 Sync"):
        check_ids(drive_configs("cubemars-mit", nodes="8,3", model="AK80-9"), make_codecs())
    # motor 14 is motor 6's master ID: the two drives would share it
    with pytest.raises(ValueError, match="shares 0x00E"):
        check_ids(drive_configs("cubemars-mit", nodes="6,14", model="AK80-9"), make_codecs())
    # motor 1 would take FwTiming (0x101) for a command if it filters on the low 7 bits only
    with pytest.raises(ValueError, match="0x101 FwTiming"):
        check_ids(drive_configs("cubemars-mit", nodes="1,7", model="AK80-9"), make_codecs())


def test_the_model_is_required_and_passed_to_both_programs():
    """cubemars-mit needs --drive-model (as the robot file needs [drives] model); the other profiles
    refuse it; profile_args gives twip-fw and twip-sim the same model; the drive and the node use it."""
    with pytest.raises(ValueError, match="needs --drive-model"):
        drive_configs("cubemars-mit")
    with pytest.raises(ValueError, match=r"did you mean 'AK60-6'"):
        drive_configs("cubemars-mit", model="AK60-5")
    with pytest.raises(ValueError, match="only for --drives cubemars-mit"):
        drive_configs("odrive-0.6", model="AK80-9")
    with pytest.raises(ValueError, match="drive model"):
        DriveConfig("cubemars-mit", 6)
    six = drive_configs("cubemars-mit", model="AK60-6")
    assert profile_args(six)[-2:] == ["--drive-model", "AK60-6"]
    assert "--drive-model" not in profile_args(drive_configs("odrive-0.6"))
    r, _ = make_drives(six, make_codecs())
    assert r.model is MODELS["AK60-6"] and make_node("R", six[0], 0.1, {}).model is MODELS["AK60-6"]
    assert make_node("R", six[0], 0.1, {"ak_model": "AK80-9"}).model is MODELS["AK80-9"]  # [sim] drive_model
    fn = record_commands(six[0], "R")[6]
    r.armed = True
    assert abs(fn(r.command(14.0, 0, True, True).data) - 12.0) <= MODELS["AK60-6"].t_lsb  # the 12 N m limit
    assert abs(fn(r.command(10.0, 0, True, True).data) - 10.0) <= MODELS["AK60-6"].t_lsb
    assert abs(torque_of(r.cmd_msg.data) - 10.0 * 18 / 15) < 0.05  # what an AK80-9 would apply


def test_motor_ids_6_and_7_are_clear_of_the_7_bit_filter_aliases():
    """docs/devices/cubemars.md section 10: if the motor filters as [BK] does (the low 7 bits of the ID),
    motors 1 and 2 would take twip frames (FwTiming 0x101, FwCounters 0x102, Heartbeat_FW 0x701) for
    commands; motors 6 and 7 (master IDs 14 and 15) take none."""
    twip = {c.frame_id: c.name for c in make_codecs()}
    hit = {m: sorted(twip[i] for i in filter_alias_ids(m) if i in twip) for m in (1, 2, 6, 7)}
    assert {"FwTiming", "Heartbeat_FW"} <= set(hit[1]) and "FwCounters" in hit[2]
    assert hit[6] == hit[7] == []
    check_ids(drive_configs("cubemars-mit", nodes="6,7", model="AK80-9"), make_codecs())


def test_arming_is_zero_enter_zero_until_a_reply_then_torque():
    w = CubeMarsWheel("R", 1)
    assert not w.armed and w.state == DriveState.OFF
    frames = [bytes(w.command(2.0, k, True, True).data) for k in range(2)]
    assert frames == [ZERO, ENTER_FRAME]
    # no reply yet: zero torque while waiting, whatever the controller asks
    assert bytes(w.command(2.0, 2, True, True).data) == ZERO and not w.armed
    assert w.take(w.reply_id, reply(), 3) == 4  # a reply after the enter frame
    assert w.armed and w.state == DriveState.TORQUE
    m = w.command(2.0, 3, True, True)
    assert m.arbitration_id == 1 and not is_special(m.data)
    assert 2.0 - T_LSB <= torque_of(m.data) <= 2.0 and kp_kd_codes(m.data) == (0, 0)
    # READY, armed, not yet BALANCING: zero torque
    assert bytes(w.command(2.0, 4, False, True).data) == ZERO


def test_a_reply_before_the_enter_frame_does_not_arm():
    w = CubeMarsWheel("R", 1)
    w.command(0.0, 0, False, True)  # zero
    assert w.take(w.reply_id, reply(), 1) == 4 and not w.armed  # answers the zero, not the enter
    assert bytes(w.command(0.0, 1, False, True).data) == ENTER_FRAME
    w.take(w.reply_id, reply(), 2)
    assert w.armed


def test_the_enter_frame_is_sent_again_without_a_reply():
    w = CubeMarsWheel("R", 1, rate_hz=500.0)
    sent = [bytes(w.command(0.0, k, False, True).data) for k in range(2 + w.retry_ticks + 2)]
    assert w.retry_ticks == 250  # ARM_RETRY_S = 0.5 s at 500 Hz
    assert sent[:2] == [ZERO, ENTER_FRAME] and set(sent[2 : 2 + w.retry_ticks]) == {ZERO}
    assert sent[2 + w.retry_ticks :] == [ZERO, ENTER_FRAME] and w.arm_requests == 2


def test_disarm_is_zero_then_exit_repeated_until_a_reply():
    w = armed_wheel()
    w.command(3.0, 3, True, True)
    sent = [bytes(w.command(0.0, k, False, False).data) for k in range(4, 4 + 2 + 2 * DISARM_REPEAT_TICKS)]
    assert sent[0] == ZERO and sent[1] == EXIT_FRAME  # zero first: no torque left latched [DF, BKm]
    assert not w.armed and w.state == DriveState.OFF
    exits = [i for i, f in enumerate(sent) if f == EXIT_FRAME]
    assert exits == [1, 1 + DISARM_REPEAT_TICKS, 1 + 2 * DISARM_REPEAT_TICKS]  # no reply came
    assert set(sent) == {ZERO, EXIT_FRAME}
    w.take(w.reply_id, reply(), 0)  # the motor answered (the exit frame reached it)
    assert {bytes(w.command(0.0, k, False, False).data) for k in range(3 * DISARM_REPEAT_TICKS)} == {ZERO}
    # a fresh drive (the motor's mode unknown, a previous host may have left it on) disarms the same way
    f = CubeMarsWheel("R", 1)
    assert [bytes(f.command(0.0, k, False, False).data) for k in range(2)] == [ZERO, EXIT_FRAME]


def test_disarm_now_is_the_exit_frame_and_the_sequence_is_zero_then_exit():
    w = armed_wheel()
    w.command(3.0, 3, True, True)
    assert bytes(w.disarm_now(4).data) == EXIT_FRAME and not w.armed
    assert [bytes(m.data) for m in w.disarm_sequence] == [ZERO, EXIT_FRAME]
    assert all(m.arbitration_id == 1 for m in w.disarm_sequence)


def test_the_probe_moves_nothing_on_or_off():
    w = CubeMarsWheel("R", 1)
    p = w.probe()
    assert p.arbitration_id == 1 and bytes(p.data) == ZERO and kp_kd_codes(p.data) == (0, 0)
    emu = EmulatedAk(AK, 1)
    assert emu.on_frame(p.data, 0.0) and emu.commands_while_off == 1  # off: dropped [BKm], answered
    assert emu.applied_torque_nm(1.0, 2.0) == 0.0
    emu.on_frame(ENTER_FRAME, 0.0)
    emu.on_frame(p.data, 0.0)  # on: zero torque (0 N m has no code: 2047 = -4.4 mN m), whatever the state
    assert abs(emu.applied_torque_nm(1.0, 2.0)) <= T_LSB / 2 + 1e-12


@pytest.mark.parametrize("direction,gear", [(1, 1.0), (-1, 1.0), (-1, 2.0), (1, 3.0)])
def test_direction_gear_and_limit_in_one_place(direction, gear):
    w = armed_wheel(direction=direction, gear_ratio=gear, torque_limit_nm=5.0)
    for wheel_nm, expect in ((3.0, 3.0), (100.0, 5.0), (-100.0, -5.0), (-1.25, -1.25), (math.nan, 0.0)):
        motor = torque_of(w.command(wheel_nm, 3, True, True).data)
        want = direction * expect / gear
        assert want - T_LSB <= motor <= want + 1e-12, (wheel_nm, motor, want)
    # wheel side through the emulated motor and back
    node = AkMotorNode("R", 1, direction, gear)
    for f in (ENTER_FRAME, bytes(w.command(2.5, 4, True, True).data)):
        node.on_frame(1, f, 0.0)
    assert abs(node.torque_nm - 2.5) <= T_LSB * gear + 1e-12
    sent = []
    node.send_reply(sent.append, reading(pos_r=0.7, vel_r=-3.0), plant(tau_r=1.5))
    assert w.take(9, sent[0].data, 5) == 4
    assert abs(w.position_rad - 0.7) <= P_LSB / gear + 1e-9
    assert abs(w.velocity_rps + 3.0) <= AK.v_lsb / gear + 1e-9
    assert abs(w.torque_meas_nm - 1.5) <= T_LSB * gear + 1e-9


def test_bad_length_wrong_motor_and_out_of_range_replies_are_rejected():
    w = armed_wheel(max_wheel_rate_rps=10.0)
    assert w.take(9, reply(0.5, 1.0), 3) == 4
    before = (w.position_rad, w.velocity_rps, w.updates)
    assert w.take(9, reply(0.5, 1.0)[:7], 4) == 0  # 7 bytes
    assert w.take(9, reply(0.6, 1.0, motor_id=2), 4) == 0  # another motor's ID in byte 0
    assert w.take(9, reply(0.6, 20.0), 4) == 0  # 20 rad/s > the plausible 10
    assert w.take(10, reply(0.6, 1.0), 4) == 0  # not this drive's ID: not counted either
    assert (w.rejected, w.out_of_range) == (2, 1)
    assert (w.position_rad, w.velocity_rps, w.updates) == before
    assert w.take(9, reply(0.6, 1.0, length=6), 5) == 4  # 6-byte firmware
    assert w.armed and w.state == DriveState.TORQUE


def test_an_error_code_is_a_fault_and_disarms():
    w = armed_wheel()
    assert w.take(9, reply(error=2), 3) == 4  # over current ([TC] codes)
    assert w.state == DriveState.FAULT and w.faults == 2 and not w.armed
    # the firmware goes FAULT and disarms: zero, exit
    assert [bytes(w.command(0.0, k, False, False).data) for k in range(2)] == [ZERO, EXIT_FRAME]
    assert w.state == DriveState.FAULT
    # error gone, READY again: armed anew
    frames = [bytes(w.command(0.0, k, False, True).data) for k in range(2)]
    assert frames == [ZERO, ENTER_FRAME]
    w.take(9, reply(), 4)
    assert w.armed and w.state == DriveState.TORQUE and w.faults == 0


def test_record_commands_and_bus_messages():
    fn = record_commands(DRIVES[1], "L")[7]  # mirrored
    w = armed_wheel(direction=-1)
    for t in (0.0, 1.0, -7.5):
        assert abs(fn(w.command(t, 3, True, True).data) - t) <= T_LSB + 1e-12
    assert fn(bytearray(ENTER_FRAME)) == fn(bytearray(EXIT_FRAME)) == 0.0
    with pytest.raises(ValueError):
        fn(b"\x00" * 6)
    names = {m.name: m.frame_id for m in bus_messages(DRIVES[0])}
    assert names == {"CubeMars6_Set_Input_Torque": 6, "CubeMars6_Get_Encoder_Estimates": 14}
    from hal.busload import schedule

    rules = {s["name"]: s["rule"] for s in schedule(db=bus_database(DRIVES))}
    assert rules["CubeMars7_Set_Input_Torque"] == rules["CubeMars7_Get_Encoder_Estimates"] == "tick"
    assert "MotorCmd_R" not in rules and "Heartbeat_DRV_L" not in rules


# --- the simulator's node ------------------------------------------------------------------------


def test_the_node_answers_every_frame_it_takes_with_the_applied_torque():
    node = make_node("L", DRIVES[1], 0.1, {"encoder_rate_ms": 2.0})  # ODrive options ignored
    assert (node.read_ids, node.tx_ids, node.replies) == ({7}, {15}, True)
    sent = []
    for data in (ZERO, ENTER_FRAME, ZERO):
        node.on_frame(7, data, 0.0)
        node.send_reply(sent.append, reading(pos_l=-0.4, vel_l=1.0), plant(tau_l=0.25))
    assert len(sent) == 3 and all(m.arbitration_id == 15 and m.dlc == 8 for m in sent)
    assert sent[0] is sent[1]  # one reusable message
    # mirrored: the motor's own position is the opposite of the wheel's
    d = sent[-1].data
    assert d[0] == 7 and uint_to_float((d[1] << 8) | d[2], AK.p_min, AK.p_max, 16) == pytest.approx(0.4, abs=P_LSB)
    # a frame the motor does not take (7 bytes) is not answered
    assert not node.on_frame(7, ZERO[:7], 0.0)
    node.send_reply(sent.append, reading(), plant())
    assert len(sent) == 3 and node.bad_frames == 1
    assert node.answer(sent.append, reading(), 0, 0.0) is None and len(sent) == 3  # nothing cyclic


def test_without_a_can_timeout_the_motor_keeps_its_torque_through_silence():
    """The documented default (CAN timeout 0 = none, [AF]): a host that stops sending leaves the
    motor applying its last torque, for ever."""
    w = armed_wheel()
    node = AkMotorNode("R", 1)
    for f in (ENTER_FRAME, bytes(w.command(4.0, 3, True, True).data)):
        node.on_frame(1, f, 1.0)
    t = node.torque_nm
    assert 4.0 - T_LSB <= t <= 4.0
    for now in (1.1, 10.0, 3600.0):
        assert not node.poll(now) and node.deadline() == math.inf
    assert node.torque_nm == t and not node.tripped and node.trips == 0


def test_with_a_can_timeout_set_the_motor_zeroes_its_torque_until_the_next_command():
    """[BK] fsm.c, [BKm]: after more than ``timeout_cycles`` 40 kHz cycles without a frame, in motor
    mode, Kp = Kd = t_ff = 0; the next command applies again."""
    node = make_node(
        "R", drive_configs("cubemars-mit", nodes="1,7", model="AK80-9")[0], 0.1, {"ak_timeout_cycles": 4000}
    )  # 0.1 s
    w = armed_wheel()
    cmd = bytes(w.command(4.0, 3, True, True).data)
    node.on_frame(1, ENTER_FRAME, 0.0)
    assert node.on_frame(1, cmd, 0.0) and node.deadline() == pytest.approx(0.1)
    assert not node.poll(0.1)
    assert node.poll(0.1001) and node.torque_nm == 0.0 and node.tripped and node.trips == 1
    assert not node.poll(1.0)
    assert node.on_frame(1, cmd, 1.0) and node.torque_nm > 3.9 and not node.tripped


def test_fault_aliases_put_the_twip_drive_faults_on_the_reply():
    """sim_bus.faults with the node's aliases: a fault on MotorFb_R (or the node DRV_R) hits the reply."""
    from sim_bus.faults import FaultInjector

    node = AkMotorNode("R", 1)
    for aliases, passed in ((None, [1, 1]), (node.fault_aliases(), [1, 0])):
        for spec in ("drop:msg=MotorFb_R,at=1", "silence:node=DRV_R,at=1"):
            out = []
            inj = FaultInjector([spec], codecs=make_codecs(), out=out.append, aliases=aliases)
            got = []
            for t_s in (0.5, 1.5):  # before the window, in it
                inj.t_s = t_s
                node.on_frame(1, ZERO, 0.0)
                node.send_reply(inj.send, reading(), plant())
                got.append(len(out))
                out.clear()
            assert got == passed, (spec, aliases is not None, got)


# --- no allocation in the profile's tick ---------------------------------------------------------


@pytest.mark.parametrize("model", ["AK80-9", "AK60-6"])
def test_zero_heap_growth_in_the_profiles_tick(model):
    w = armed_wheel(model=model)
    node = AkMotorNode("R", 1, model=model)
    node.on_frame(1, ENTER_FRAME, 0.0)
    rd, pl = reading(), plant()
    sent = []

    def send(m):
        sent.append(m)

    def tick(k):
        m = w.command(0.5 + (k % 7) * 0.1, k, True, True)
        node.on_frame(m.arbitration_id, m.data, k * 0.002)
        rd.enc_r_rad = 0.001 * (k % 5000)
        node.send_reply(send, rd, pl)
        w.take(9, sent.pop().data, k & 0xFF)

    gc.collect()
    gc.disable()
    tracemalloc.start()
    try:
        for k in range(2000):  # warm-up while tracing (the attributes' live values are traced too)
            tick(k)
        before = tracemalloc.take_snapshot()
        for k in range(20_000):
            tick(k)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
        gc.enable()
    mine = [tracemalloc.Filter(True, str(ROOT / p / "cubemars.py")) for p in ("hal", "sim_bus")]
    growth = sum(s.size_diff for s in after.filter_traces(mine).compare_to(before.filter_traces(mine), "filename"))
    print(f"\ncubemars-mit profile: heap growth over 20,000 ticks {growth} B")
    # the bound of tests/test_odrive.py: the floats of the last tick still alive, no growth per tick
    assert growth <= 10 * 24
    assert w.updates == 22_001 and node.replies_sent == 22_000


# --- over the bus --------------------------------------------------------------------------------

#: tolerances against the twip drives in process (same seed), docs/devices/cubemars.md section 10:
#: 5 % of the value, plus 1 mm/s / 1 mm (the bus record's resolution: TruthVel 0.001 m/s). The
#: profile differs from the twip drive by the torque LSB (8.8 mN m, truncated: 0.2 % of the climb's
#: mean 2 N m), the position LSB (0.38 mrad, the twip encoder's 2 pi/16384 = 0.38 mrad too) and the
#: one-tick age of the wheel positions (the reply answers the previous tick's command); each moves
#: these metrics by about 1 % in process, both together by 1.5 % (the velocity LSB does not count:
#: the controller differentiates the positions), and arming delays BALANCING by 2 ticks
TOL = {"velocity_rmse_mps": 0.05, "max_velocity_drop_mps": 0.05, "standstill_drift_m": 0.05}


@pytest.mark.bus
@pytest.mark.slow
# make test: the first 12 s of the climb (the run-up and 5 s of the ramp) with the AK80-9; make
# test-all: the whole scenarios, and the AK60-6's climb
@pytest.mark.parametrize(
    "scenario,model",
    [
        pytest.param("ramp-climb", "AK80-9", id="ramp-climb", marks=pytest.mark.full),
        pytest.param("ramp-standstill", "AK80-9", id="ramp-standstill", marks=pytest.mark.full),
        pytest.param("ramp-climb", "AK60-6", id="ramp-climb-AK60-6", marks=pytest.mark.full),
        pytest.param("ramp-climb:12", "AK80-9", id="ramp-climb-12s"),
    ],
)
def test_cubemars_closed_loop_agrees_with_the_twip_drives(tmp_path, scenario, model):
    """Both programs with the same model (profile_args passes --drive-model), the simulator emulating
    it: an AK60-6 (T +-15 N m, LSB 7.3 mN m; V +-45) balances the climb as the AK80-9 does."""
    from conftest import scenario_of

    from tools import metrics
    from tools.busrun import run_over_bus
    from tools.inprocess import run as run_inprocess

    sc = scenario_of(scenario)
    drives = drive_configs("cubemars-mit", nodes="6,7", directions="1,-1", model=model)
    rec, info = run_over_bus(sc, "ndob-pitchref", bus="udp", drives=drives, out_dir=tmp_path)
    assert not info["errors"], info["errors"]
    st = info["status"]
    # tick 0 has no reply to collect (no command before it) unless a last WAIT_DEVICES probe's is
    # still queued: at most that one tick misses the drives' feedback
    assert st["state"] == "BALANCING" and st["missed_feedback"] <= 1 and st["unknown_frames"] == 0, st
    assert st["bad_length"] == 0 and st["out_of_range"]["drv_r"] == st["out_of_range"]["drv_l"] == 0, st
    ref = metrics.compute(run_inprocess(sc, "ndob-pitchref"), sc)
    got = metrics.compute(rec, sc)
    print(f"\n{scenario}: cubemars-mit {model} over udp vs twip in process (missed feedback {st['missed_feedback']})")
    for k in ("velocity_rmse_mps", "max_velocity_drop_mps", "standstill_drift_m", "fell", "recovered"):
        print(f"  {k:24s} {got.get(k)!s:>10} {ref.get(k)!s:>10}")
    assert not got["fell"]
    for k, tol in TOL.items():
        if ref.get(k) is not None:
            assert abs(got[k] - ref[k]) <= tol * abs(ref[k]) + 1e-3, (k, got[k], ref[k])


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.full  # real time: make test-all
def test_killing_twip_fw_leaves_the_ak_motors_applying_their_last_torque(tmp_path):
    """SIGKILL of twip-fw in real time while BALANCING: nothing more is sent to the motors, so the last
    frame each motor got is the torque command of the last tick (no exit frame after it; its torque
    is whatever the controller asked then, printed), and the replies stop
    with the frames (one reply per frame). Nothing on the bus shows the torque after that (MIT mode has
    no cyclic frame); that the emulated motor, without a CAN timeout, keeps applying it is
    test_without_a_can_timeout_the_motor_keeps_its_torque_through_silence."""
    from sim_bus.scenarios import build
    from tools.buslog import BusLogger
    from tools.busrun import bus_args, scenario_args
    from tools.procs import ProcessGroup

    sc = build("ramp-climb")
    cfg = bus_config("udp")
    py = sys.executable
    prof = profile_args(DRIVES)
    with BusLogger(cfg, tmp_path) as logger:
        with ProcessGroup(grace_s=2.0) as pg:
            pg.start(
                "sim",
                [py, "-m", "sim_bus.main", *scenario_args(sc), "--realtime", *bus_args(cfg), *prof]
                + ["--idle-timeout", "30", "--max-wall", "60"],
            )
            fw = pg.start(
                "fw", [py, "-m", "firmware_py.main", "--realtime", "--max-missed", "100", *bus_args(cfg), *prof]
            )
            wait_balancing(cfg, min_ticks=1500)
            os.kill(fw.pid, signal.SIGKILL)
            time.sleep(1.5)
        time.sleep(0.1)
    with can.LogReader(str(logger.paths["candump"])) as reader:
        frames = list(reader)
    for side, c in zip("RL", DRIVES):
        motor, master = bus_ids(c)
        to_motor = [m for m in frames if m.arbitration_id == motor]
        replies = [m for m in frames if m.arbitration_id == master]
        last = to_motor[-1]
        t_last = last.timestamp
        after = [m for m in replies if m.timestamp > t_last + 0.05]
        tq = record_commands(c, side)[motor](last.data)
        print(
            f"\nmotor {motor}: {len(to_motor)} frames, {len(replies)} replies; last frame {bytes(last.data).hex()} "
            f"(wheel torque {tq:+.3f} N m); replies more than 50 ms after it: {len(after)}"
        )
        assert not is_special(last.data), "the dead firmware sent an exit (or enter) frame last"
        assert kp_kd_codes(last.data) == (0, 0), "the last frame was no torque-only command"
        assert not after, after[:3]
        assert replies and replies[-1].timestamp >= t_last  # the last frame was answered


def test_the_simulator_can_emulate_another_model_than_the_file(tmp_path):
    """[sim] drive_model (or twip-sim --config FILE --drive-model NAME) is the motor the simulator
    emulates; the firmware keeps the file's [drives] model."""
    from firmware_py.main import parse_args as fw_parse_args
    from hal.drives import configs_with_file
    from sim_bus.main import emulated_drive_options
    from sim_bus.main import parse_args as sim_parse_args

    f = tmp_path / "robot.toml"
    f.write_text(
        '[drives]\nprofile = "cubemars-mit"\nmodel = "AK60-6"\n[drives.right]\nnode_id = 6\n'
        '[drives.left]\nnode_id = 7\ndirection = -1\n[sim]\ndrive_model = "AK80-9"\n'
    )
    args, rf, _plant = sim_parse_args(["ramp-climb", "--config", str(f)])
    assert emulated_drive_options(args, rf) == {"ak_model": "AK80-9"}
    drives = configs_with_file(rf.drives, args)
    assert [d.model for d in drives] == ["AK60-6", "AK60-6"] and drives[1].direction == -1
    assert make_node("R", drives[0], 0.1, emulated_drive_options(args, rf)).model is MODELS["AK80-9"]
    args, rf, _plant = sim_parse_args(["ramp-climb", "--config", str(f), "--drive-model", "AK10-9"])
    assert emulated_drive_options(args, rf) == {}
    assert [d.model for d in configs_with_file(rf.drives, args)] == ["AK10-9", "AK10-9"]
    fw_args, fw_rf = fw_parse_args(["--config", str(f)])
    assert [d.model for d in configs_with_file(fw_rf.drives, fw_args)] == ["AK60-6", "AK60-6"]
