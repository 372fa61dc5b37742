"""Live tuning in the firmware (firmware_py/paramserver.py): the rules, the E2E check and the
new-requester handshake, the request ring under a flood, the FwParams counters, and the bumpless
change of a gain while balancing. Whole firmware ticks on prepared frames (FirmwareLoop.step with
frames given, the request served between ticks as run() does): deterministic, lockstep."""

from __future__ import annotations

import math

import can
import pytest

from firmware_py import safety as S
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams
from hal.codec import CodecSet
from hal.e2e import E2EProtector
from hal.param_table import PARAMS, by_name
from hal.paramreq import ParamAnsRx, ParamReqTx
from hal.protocol_enums import ParamResult as R

CODECS = CodecSet.from_dbc()
ANS_ID = CODECS["ParamAns"].frame_id
FWP_ID = CODECS["FwParams"].frame_id


class RecordingBus:
    """Keeps a copy of every ParamAns / FwParams frame sent; nothing to receive."""

    def __init__(self) -> None:
        self.answers: list[bytes] = []
        self.fw_params: list[bytes] = []

    def send(self, msg, timeout=None):
        if msg.arbitration_id == ANS_ID:
            self.answers.append(bytes(msg.data))
        elif msg.arbitration_id == FWP_ID:
            self.fw_params.append(bytes(msg.data))
        return True

    def recv(self, timeout=None):
        return None


class Rig:
    """A firmware loop fed one tick of frames at a time; requests go in with the next tick."""

    def __init__(
        self, enable: bool = True, transfer: str = "bumpless", torque_ceiling_nm: float | None = None, mode: int = 2
    ):
        self.mode = mode  # DriveCmd_Mode: 2 the proposed controller, 0 PID
        self.bus = RecordingBus()
        self.loop = FirmwareLoop(
            self.bus,
            Controller(ControllerParams(mode=("pid", "ndob", "ndob-pitchref")[mode])),
            CODECS,
            param_transfer=transfer,
            torque_ceiling_nm=torque_ceiling_nm,
        )
        lp = self.loop
        lp.safety.boot_done()
        lp.safety.devices_seen()
        lp.hb_seen.update({n: 1e18 for n in lp.hb_seen})
        self.prot = {n: E2EProtector(CODECS[n]) for n in ("MotorFb_R", "MotorFb_L", "ImuMotion", "DriveCmd")}
        self.enable = enable
        self.k = 0
        self.tx = ParamReqTx(CODECS)
        self.rx = ParamAnsRx(CODECS)
        self.torque_sum: list[float] = []
        self.pos = 0

    def frame(self, name, *values):
        m = CODECS[name].encode(*values)
        if name in self.prot:
            self.prot[name].protect(m.data)
        return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)

    def tick(self, extra=()):
        k = self.k
        t = k * 0.002
        # the wheels roll at 1.2 m/s against a 0.3 m/s reference (a velocity error for the loop)
        self.pos += 19  # counts per tick: 19 / 16384 rev * 2 pi * 0.127 m / 2 ms = 0.46 m/s
        fr = [
            self.frame("DriveCmd", 0, 0, self.mode, 1 if self.enable else 0, 0, 0.3, 0.0, 0),
            self.frame("MotorFb_R", 0, 0, 1, self.pos, 1.0, k & 0xFF),
            self.frame("MotorFb_L", 0, 0, 1, self.pos, 1.0, k & 0xFF),
            self.frame("ImuMotion", 0, 0, 0, 0.01 * math.sin(t) + 1e-4 * (k % 3), 0.01 * math.cos(t), 0.0, k & 0xFF),
            *extra,
        ]
        self.loop.step(k, frames=fr)
        lp = self.loop
        self.torque_sum.append(lp.torque_r + lp.torque_l)
        ps = lp.params
        if ps.n_in != ps.n_out:  # between ticks, as FirmwareLoop.run does
            ps.serve(k)
        self.k += 1

    def ticks(self, n):
        for _ in range(n):
            self.tick()

    def msg(self, m):
        return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)

    def ask(self, m):
        """Send one request with the next tick; the answer it got."""
        n = len(self.bus.answers)
        self.tick((self.msg(m),))
        assert len(self.bus.answers) == n + 1
        return self.rx.check(self.bus.answers[-1])

    def balancing(self) -> bool:
        return self.loop.safety.state == S.BALANCING


@pytest.fixture
def rig():
    r = Rig()
    r.ticks(50)
    assert r.balancing(), S.FAULT_NAMES[r.loop.safety.fault]
    a = r.ask(r.tx.get(0))  # the handshake: the first frame of a requester is INITIAL here
    assert a.result == R.OK
    return r


KP = by_name("kp_vel_nms_per_m")


def test_the_rules_while_balancing(rig):
    """Each refusal's result code, and the value in force it answers with."""
    r = rig
    kp = KP.default
    m = r.msg  # a copy: the encoder reuses one message
    rows = [
        (m(r.tx.get(KP.id)), R.OK, kp),
        (m(r.tx.set(KP.id, kp * 1.5)), R.STEP_TOO_LARGE, kp),  # 50 % > 25 % of the value in force
        (m(r.tx.set(KP.id, 5000.0)), R.OUT_OF_RANGE, kp),  # beyond 1000
        (m(r.tx.set(by_name("torque_limit_nm").id, 10.0)), R.NOT_ALLOWED_IN_STATE, 12.0),
        (m(r.tx.set(by_name("max_speed_mps").id, 1.0)), R.NOT_ALLOWED_IN_STATE, 2.0),
        (m(r.tx.set(by_name("rate_hz").id, 400.0)), R.RESTART_REQUIRED, 500.0),
        (m(r.tx.set(250, 1.0)), R.UNKNOWN, 0.0),
        (m(r.tx.get(250)), R.UNKNOWN, 0.0),
        (m(r.tx.list(3)), R.OK, PARAMS[3].default),
        (m(r.tx.list(len(PARAMS))), R.END_OF_LIST, float(len(PARAMS))),
        (m(r.tx.set(KP.id, 8.7)), R.APPLIED, 8.7),  # +20 %: within the bound, applied
    ]
    for req, result, value in rows:
        a = r.ask(req)
        assert a.valid and (a.result, a.seq) == (result, req.data[3]), (a.describe(), R(result).name)
        assert a.value == pytest.approx(value, rel=1e-6), a.describe()
    # the value in force is the decimal typed (8.7), not its float32 (8.69999980926...)
    assert r.loop.ctrl.params.kp_vel_nms_per_m == 8.7 == r.loop.ctrl.pid_vel.kp
    st = r.loop.status()["params"]
    assert st["changes"] == 1 and st["refused"] == 7 and st["dropped"] == 0
    assert st["last_changes"][-1] == {"id": KP.id, "name": KP.name, "old": kp, "new": 8.7, "tick": r.k - 1}


def test_the_rules_while_not_balancing():
    """Safety limits may change while not balancing (and reach what the supervisor derived from
    them); a cross-field check of the class, or the drives' torque limit, is OUT_OF_RANGE; the step
    bound applies only while balancing."""
    r = Rig(enable=False, torque_ceiling_nm=12.0)
    r.ticks(20)
    assert r.loop.safety.state == S.READY
    r.ask(r.tx.get(0))
    a = r.ask(r.tx.set(by_name("max_missed_ticks").id, 8))
    assert a.result == R.APPLIED and r.loop.sup.max_missed == 12  # the ride-through budget is 12 ticks
    assert r.ask(r.tx.set(by_name("max_missed_ticks").id, 20)).result == R.APPLIED
    assert r.loop.sup.max_missed == 20 and r.loop.sp.max_missed_ticks == 20
    assert r.ask(r.tx.set(by_name("max_missed_ticks").id, 5.5)).result == R.OUT_OF_RANGE  # an integer
    a = r.ask(r.tx.set(by_name("host_timeout_s").id, 1.0))
    assert a.result == R.APPLIED and r.loop.sup.host_timeout_ticks == 500
    assert r.ask(r.tx.set(by_name("max_speed_mps").id, 1.0)).result == R.APPLIED and r.loop.host.max_speed == 1.0
    assert r.ask(r.tx.set(by_name("torque_limit_nm").id, 8.0)).result == R.APPLIED and r.loop.ctrl.limit == 8.0
    assert r.ask(r.tx.set(by_name("torque_limit_nm").id, 15.0)).result == R.OUT_OF_RANGE  # above the drives'
    assert r.ask(r.tx.set(KP.id, 3 * KP.default)).result == R.APPLIED  # no step bound while not balancing
    assert r.ask(r.tx.set(by_name("ki_yaw_nm_per_rad").id, 0.0)).result == R.APPLIED


def test_e2e_rejection_and_the_new_requester_handshake(rig):
    r = rig
    m = r.tx.get(KP.id)
    good = bytes(m.data)
    bad = bytearray(good)
    bad[4] ^= 0x10
    m2 = can.Message(arbitration_id=m.arbitration_id, data=bad, is_extended_id=False)
    a = r.ask(m2)
    assert a.result == R.E2E_REJECTED and (a.id, a.seq) == (KP.id, good[3])  # as received
    assert r.ask(m).result == R.OK
    a = r.ask(m)  # the same frame again: a replayed counter
    assert a.result == R.E2E_REJECTED
    # a set that is replayed is not applied twice
    s = r.tx.set(KP.id, 8.0)
    replay = r.msg(s)
    assert r.ask(s).result == R.APPLIED
    assert r.ask(replay).result == R.E2E_REJECTED and r.loop.ctrl.params.kp_vel_nms_per_m == 8.0
    # a new requester starts its counter at 0: its first frame is out of sequence and refused, the
    # checker resynchronises on it, and its next frame is taken
    for _ in range(5):
        r.ask(r.tx.get(0))
    new = ParamReqTx(CODECS)
    assert r.ask(new.get(KP.id)).result == R.E2E_REJECTED
    assert r.ask(new.get(KP.id)).result == R.OK
    assert r.ask(new.set(KP.id, 8.5)).result == R.APPLIED
    counts = r.loop.params.checker.counts
    assert counts[3] >= 1 and counts[1] >= 2 and counts[4] == 1  # WRONG_SEQUENCE, REPEATED, WRONG_CRC


def test_a_flood_fills_the_ring_drops_the_rest_and_the_counters_show_it(rig):
    """50 requests in one tick: 4 wait in the ring (one served per tick after), 46 dropped and
    counted; FwParams carries the rolling counters and the table's CRC."""
    r = rig
    ps = r.loop.params
    flood = [r.msg(r.tx.get(KP.id)) for _ in range(50)]
    n = len(r.bus.answers)
    r.tick(flood)
    assert ps.dropped == 46 and len(r.bus.answers) == n + 1
    r.ticks(5)
    assert len(r.bus.answers) == n + 4 and ps.pending == 0
    answers = [r.rx.check(b) for b in r.bus.answers[n:]]
    assert [a.result for a in answers] == [R.OK] * 4  # the first four, in order
    # the requester's next frame comes 46 counter values on (the dropped ones): out of sequence,
    # refused once, and the checker resynchronises
    assert r.ask(r.tx.get(KP.id)).result == R.E2E_REJECTED
    assert r.ask(r.tx.get(KP.id)).result == R.OK
    r.ticks(100)  # FwParams every 100 ms
    from hal.param_table import TABLE_CRC

    changes, refused, dropped, crc = CODECS["FwParams"].decode(r.bus.fw_params[-1])
    assert (changes, refused, dropped, crc) == (ps.changes, ps.refused, 46, TABLE_CRC)
    assert refused == 1
    assert len(r.bus.fw_params) >= 2


@pytest.mark.parametrize("transfer", ["bumpless", "plain", "reset"])
def test_a_gain_set_while_balancing_is_bumpless(transfer):
    """kp_vel +20 % while the velocity loop has an error: against the same ticks without the change,
    the torque sum steps by (kp_new - kp_old) * e_v with the plain change, by ~0 with the bumpless
    transfer (the integrator absorbs it), and by the whole integral when the integrators restart."""
    runs = {}
    for change in (False, True):
        r = Rig(transfer=transfer, mode=0)  # PID: the wheels' steady roll is no disturbance to compensate
        r.ticks(400)
        assert r.balancing()
        r.ask(r.tx.get(0))
        if change:
            e_v = r.loop.ctrl.pid_vel.error
            integral = r.loop.ctrl.pid_vel.integral
            assert r.ask(r.tx.set(KP.id, 1.2 * KP.default)).result == R.APPLIED
        else:
            r.ask(r.tx.get(KP.id))
        r.ticks(3)
        runs[change] = r.torque_sum
    k = len(runs[True]) - 3  # the first tick on the new gain
    step = runs[True][k] - runs[False][k]
    normal = max(abs(runs[False][i] - runs[False][i - 1]) for i in range(k - 50, k))
    dkp = 0.2 * KP.default
    assert abs(e_v) > 0.05 and normal > 0.0
    if transfer == "plain":
        assert step == pytest.approx(dkp * e_v, rel=0.1)
    elif transfer == "bumpless":
        assert abs(step) < 0.02 * abs(dkp * e_v)
    else:
        assert step == pytest.approx(dkp * e_v - integral, rel=0.1, abs=0.02)
