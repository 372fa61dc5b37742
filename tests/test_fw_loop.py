"""The firmware loop against fake devices on python-can's virtual bus (one process, a thread).

Nothing here depends on the machine's load: the fake ends each answer with the simulator's
end-of-answer marker (TruthDist with the tick), so a withheld or corrupted frame is missing at once,
as against twip-sim, and the wall-clock waits (the lockstep timeout, the heartbeat timeout) are long
enough for a thread that a loaded machine starves for seconds. The heartbeat timeout's own behaviour
is tested where it is the claim (test_safety_table, test_bus_faults)."""

import dataclasses
import threading
import time
import uuid

import can
import pytest

from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams, SafetyParams
from hal.codec import CodecSet
from hal.e2e import E2EProtector
from hal.param_table import by_name
from hal.paramreq import ParamAnsRx, ParamReqTx
from hal.protocol_enums import ParamResult

CODECS = CodecSet.from_dbc()


class FakeDevices(threading.Thread):
    """Answers Sync(k) with DriveCmd, MotorFb_R/L and ImuMotion for tick k; heartbeats first.

    ``pitch_rad`` is reported by the IMU; ``drop`` is a set of ticks whose IMU frame is withheld;
    ``corrupt`` a set of ticks whose IMU frame gets a bad CRC (and a wild pitch).
    """

    def __init__(self, channel, pitch_rad=0.02, drop=(), corrupt=(), replay=(), stop_after=None, params=None):
        super().__init__(daemon=True)
        self.codecs = CodecSet.from_dbc()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.pitch = pitch_rad
        self.drop, self.corrupt, self.replay = set(drop), set(corrupt), set(replay)
        self.sent_imu = {}  # tick -> bytes of the IMU frame sent for it
        self.stop_after = stop_after
        self.cmds = []
        self.status_ticks = []
        self.running = True
        c = self.codecs
        self.prot = {n: E2EProtector(c[n]) for n in ("MotorFb_R", "MotorFb_L", "ImuMotion", "DriveCmd")}
        #: live tuning: tick -> (op, id, value) of a ParamReq sent with that tick's answer; the answers
        self.params = dict(params or {})
        self.param_tx = ParamReqTx(c)
        self.param_rx = ParamAnsRx(c)
        self.param_answers = []  # (the Sync tick last seen, ParamAnswer)
        self.last_sync = -1

    def send(self, name, *values):
        msg = self.codecs[name].encode(*values)
        if name in self.prot:
            self.prot[name].protect(msg.data)
        self.bus.send(msg)

    def run(self):
        c = self.codecs
        for n in ("DRV_R", "DRV_L", "IMU"):
            self.send(f"Heartbeat_{n}", 5, 1)
        last_hb = time.monotonic()
        while self.running:
            now = time.monotonic()
            if now - last_hb > 0.05:  # heartbeats of their own, at 20 Hz, as real devices do
                last_hb = now
                for n in ("DRV_R", "DRV_L", "IMU"):
                    self.send(f"Heartbeat_{n}", 5, 1)
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            aid = msg.arbitration_id
            if aid == c["Heartbeat_FW"].frame_id:
                for n in ("DRV_R", "DRV_L", "IMU"):
                    self.send(f"Heartbeat_{n}", 5, 1)
            elif aid == c["ParamAns"].frame_id:
                self.param_answers.append((self.last_sync, self.param_rx.check(msg.data)))
            elif aid == c["Sync"].frame_id:
                k = c["Sync"].decode(msg.data)[0]
                self.last_sync = k
                if k in self.params:
                    self.bus.send(self.param_tx.encode(*self.params[k]))
                if self.stop_after is not None and k >= self.stop_after:
                    continue
                self.send("DriveCmd", 0, 0, 0, 1, 0, 0.0, 0.0, 0)
                self.send("MotorFb_R", 0, 0, 1, 100 + k, 0.0, k & 0xFF)
                self.send("MotorFb_L", 0, 0, 1, 100 + k, 0.0, k & 0xFF)
                if k in self.drop:
                    self.send("TruthDist", 0.0, 0.0, 0.0, k & 0xFFFF)  # the answer is complete without it
                    continue
                if k in self.corrupt:
                    m = c["ImuMotion"].encode(0, 0, 0, 1.0, 0.0, 0.0, k & 0xFF)
                    self.prot["ImuMotion"].protect(m.data)
                    m.data[0] ^= 0x5A
                    self.bus.send(m)
                    self.send("TruthDist", 0.0, 0.0, 0.0, k & 0xFFFF)
                    continue
                # a real IMU's output is never frozen bit for bit: a little jitter (1e-4 rad)
                m = self.codecs["ImuMotion"].encode(0, 0, 0, self.pitch + 1e-4 * (k % 3), 0.0, 0.0, k & 0xFF)
                self.prot["ImuMotion"].protect(m.data)
                self.sent_imu[k] = bytes(m.data)
                self.bus.send(m)
                if k in self.replay and k - 5 in self.sent_imu:
                    # replay: the IMU frame of 5 ticks ago again, valid CRC, old alive counter
                    self.bus.send(
                        can.Message(arbitration_id=m.arbitration_id, data=self.sent_imu[k - 5], is_extended_id=False)
                    )
                self.send("TruthDist", 0.0, 0.0, 0.0, k & 0xFFFF)
            elif aid in (c["MotorCmd_R"].frame_id, c["MotorCmd_L"].frame_id):
                name = "MotorCmd_R" if aid == c["MotorCmd_R"].frame_id else "MotorCmd_L"
                v = c[name].decode(msg.data)
                self.cmds.append((name, v[4], v[2], v[3]))  # tick, mode, torque
            elif aid == c["FwStatus"].frame_id:
                self.status_ticks.append(c["FwStatus"].decode(msg.data)[4])

    def close(self):
        self.running = False
        self.join(2)
        self.bus.shutdown()


def run_loop(n, safety=None, **fake_kw):
    ch = f"fw-{uuid.uuid4().hex}"
    fake = FakeDevices(ch, **fake_kw)
    fake.start()
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        # wall-clock waits a starved thread cannot run out (the marker ends each tick's wait)
        safety = dataclasses.replace(safety or SafetyParams(), heartbeat_timeout_s=10.0)
        loop = FirmwareLoop(
            bus, Controller(ControllerParams(mode="pid")), CODECS, lockstep_timeout_s=10.0, safety=safety
        )
        assert loop.wait_devices(2.0)
        status = loop.run(n)
        time.sleep(0.2)  # let the fake devices read the last frames
    finally:
        bus.shutdown()
        fake.close()
    return loop, status, fake


def test_lockstep_ticks_commands_and_status():
    loop, status, fake = run_loop(50)
    assert status["ticks"] == 50 and status["state"] == "BALANCING"
    assert status["missed_feedback"] == 0
    r = [c for c in fake.cmds if c[0] == "MotorCmd_R"]
    # one command per tick, answering that tick, plus the final zero-torque command
    assert [c[1] for c in r[:50]] == list(range(50))
    # leaning forward 0.02 rad: positive torque in torque mode
    assert all(c[2] == 1 and c[3] > 0 for c in r[5:50])
    assert r[-1][2] == 0 and r[-1][3] == 0.0
    assert fake.status_ticks[:10] == list(range(0, 50, 5))


def test_lost_feedback_is_tolerated_then_faults_with_zero_torque():
    """Without ride-through (ride_through_s 0): the last torques held for max_missed_ticks."""
    hold = SafetyParams(ride_through_s=0.0)
    # one lost IMU frame: held, counted, still balancing
    loop, status, fake = run_loop(30, safety=hold, drop={10})
    assert status["state"] == "BALANCING" and status["missed_feedback"] == 1
    assert status["ride_through"]["predicted_ticks"] == 0
    # max_missed (5) + 1 in a row: FAULT, zero torque from then on
    loop, status, fake = run_loop(40, safety=hold, drop=set(range(10, 30)))
    assert status["state"] == "FAULT" and status["fault"] == "imu timeout"
    r = [c for c in fake.cmds if c[0] == "MotorCmd_R"]
    # ticks 10..14 held (5 missed), the 6th in a row (tick 15) trips
    assert all(c[3] == 0.0 and c[2] == 0 for c in r if c[1] >= 15)
    assert all(c[2] == 1 for c in r if 5 <= c[1] < 15)
    assert len({c[3] for c in r if 9 <= c[1] < 15}) == 1  # the last torque, held


def test_ride_through_predicts_a_gap_within_the_budget():
    """Ten IMU frames lost in a row (20 ms, within the 25 ms budget): the controller steps on the
    model's prediction (the torques follow it, not one held value), the run keeps balancing and
    its status says how often and how long it predicted."""
    loop, status, fake = run_loop(60, drop=set(range(20, 30)))
    assert status["state"] == "BALANCING" and status["missed_feedback"] == 10
    rt = status["ride_through"]
    assert rt == {
        "budget_s": 0.025,
        "budget_ticks": 12,
        "gaps": 1,
        "predicted_ticks": 10,
        "longest_ticks": 10,
        "longest_s": 0.02,
    }
    r = [c for c in fake.cmds if c[0] == "MotorCmd_R"]
    assert all(c[2] == 1 for c in r if c[1] < 60)
    assert len({c[3] for c in r if 20 <= c[1] < 30}) > 1  # predicted, not held


def test_ride_through_faults_past_the_budget():
    """A gap longer than the budget (12 ticks at 500 Hz): FAULT on its 13th tick, zero torque."""
    loop, status, fake = run_loop(60, drop=set(range(20, 50)))
    assert status["state"] == "FAULT" and status["fault"] == "imu timeout"
    r = [c for c in fake.cmds if c[0] == "MotorCmd_R"]
    assert all(c[2] == 1 for c in r if c[1] < 32)
    assert all(c[3] == 0.0 and c[2] == 0 for c in r if c[1] >= 32)
    assert status["ride_through"]["longest_ticks"] == 12


def test_corrupted_frame_is_never_used():
    # a bad-CRC IMU frame carrying pitch 1.0 rad must not reach the controller: the commands
    # are identical to those of a run where that frame was simply lost
    loop_c, status_c, fake_c = run_loop(30, corrupt={8})
    loop_d, status_d, fake_d = run_loop(30, drop={8})
    assert loop_c.imu.rejected == 1 and loop_c.imu.checker.count(4) == 1  # WRONG_CRC
    assert status_c["state"] == status_d["state"] == "BALANCING"
    assert _torques(fake_c) == _torques(fake_d)


def test_replayed_frame_is_never_used():
    # a valid-CRC replay of an old IMU frame after the fresh one: rejected (old alive counter,
    # another tick), the commands are identical to the run without it
    loop_r, status_r, fake_r = run_loop(30, replay={12, 20})
    loop_n, status_n, fake_n = run_loop(30)
    assert loop_r.imu.stale == 2 and loop_r.imu.rejected == 0
    assert status_r["state"] == status_n["state"] == "BALANCING"
    assert _torques(fake_r) == _torques(fake_n)


def _torques(fake):
    """(tick, side, torque) of every command a fake bus received."""
    return [(c[0], c[1], c[3]) for c in fake.cmds]


def test_fw_counters_roll_over_so_every_new_event_shows():
    """FwCounters are rolling (the DBC): a count past 2^8 is sent modulo 256, so a reader that
    differences two frames modulo 256 sees each new event; a saturating 255 hid every event after
    the 255th (the 2-hour soak counted 135 of 375 faults detected)."""
    loop, status, fake = run_loop(10)
    sent = []

    class Capture:
        def send(self, msg):
            sent.append((msg.arbitration_id, bytes(msg.data)))

    loop.bus = Capture()
    fc = CODECS["FwCounters"]
    mods = [1 << s.length for s in fc.signals]
    seen = []
    for unknown in (254, 255, 256, 300, 511, 512):
        loop.unknown_frames = unknown
        del sent[:]
        loop._send_status(10)
        data = next(d for i, d in sent if i == fc.frame_id)
        seen.append(fc.decode(data)[4])  # BadFrames: bad lengths + unknown IDs + out of range
    base = seen[0] - 254
    assert [(v - base) % mods[4] for v in seen] == [254, 255, 0, 44, 255, 0]
    # differences modulo 256 between consecutive frames count the events between them
    assert [(b - a) % mods[4] for a, b in zip(seen, seen[1:])] == [1, 1, 44, 211, 1]


def test_a_parameter_request_on_the_bus_is_answered_between_ticks():
    """Lockstep run() on the virtual bus: a GET and a SET of kp_vel sent with a tick's feedback are
    taken in that tick's collect and answered after its torques, before the next Sync; the gain is
    in force for the next tick, and FwParams counts the change."""
    kp = by_name("kp_vel_nms_per_m")
    loop, status, fake = run_loop(120, params={10: (0, kp.id, 0.0), 30: (1, kp.id, 1.2 * kp.default)})
    assert status["state"] == "BALANCING"
    (k_get, get), (k_set, sset) = fake.param_answers
    assert get.valid and get.result == ParamResult.OK and get.value == pytest.approx(kp.default, rel=1e-6)
    assert sset.result == ParamResult.APPLIED and sset.value == pytest.approx(1.2 * kp.default, rel=1e-6)
    assert (k_get, k_set) == (10, 30)  # answered before the next tick's Sync
    assert loop.ctrl.pid_vel.kp == pytest.approx(1.2 * kp.default)
    assert status["params"]["changes"] == 1 and status["params"]["last_changes"][0]["tick"] == 30
