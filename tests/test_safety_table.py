"""The safety state machine (firmware_py/safety.py) as a table: every state times every event, the
expected next state and whether torque is allowed there; e-stop from every state; a FAULT resets
only with Enable off; READY -> BALANCING only with fresh devices (firmware_py/supervision.py)."""

import itertools

import pytest

from firmware_py import safety as S
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams
from hal.codec import CodecSet
from hal.protocol import Feedback

B, W, R, BAL, F, E = S.BOOT, S.WAIT_DEVICES, S.READY, S.BALANCING, S.FAULT, S.ESTOP
STATES = (B, W, R, BAL, F, E)


def host(enable, estop, reset):
    return (f"host(enable={enable:d},estop={estop:d},reset={reset:d})", lambda sm: sm.host(enable, estop, reset))


HOST = [host(*flags) for flags in itertools.product((False, True), repeat=3)]  # (enable, estop, reset)
EVENTS = [
    ("boot_done", lambda sm: sm.boot_done()),
    ("devices_seen", lambda sm: sm.devices_seen()),
    ("trip", lambda sm: sm.trip(S.F_TIP_OVER)),
    *HOST,
]

# The specification, written out: next state for (state, event). Columns: boot_done, devices_seen,
# trip, then host(enable, estop, reset) for (0,0,0) (0,0,1) (0,1,0) (0,1,1) (1,0,0) (1,0,1) (1,1,0) (1,1,1).
TABLE = {
    #      boot devs trip  000  001  010  011  100  101  110  111
    B: (W, B, F, B, B, B, B, B, B, B, B),
    W: (W, R, F, W, W, W, W, W, W, W, W),
    R: (R, R, F, R, R, E, E, BAL, BAL, E, E),
    BAL: (BAL, BAL, F, R, R, E, E, BAL, BAL, E, E),
    F: (F, F, F, F, R, F, F, F, F, F, F),  # only FaultReset with Enable off leaves FAULT
    E: (E, E, F, R, R, E, E, E, E, E, E),  # released (no e-stop) with Enable off: READY
}


def machine_in(state):
    """A state machine brought to ``state`` through its own events (never by assignment)."""
    sm = S.SafetyStateMachine()
    path = {
        B: [],
        W: ["boot"],
        R: ["boot", "devs"],
        BAL: ["boot", "devs", "enable"],
        F: ["boot", "devs", "enable", "trip"],
        E: ["boot", "devs", "estop"],
    }[state]
    for step in path:
        {
            "boot": sm.boot_done,
            "devs": sm.devices_seen,
            "enable": lambda: sm.host(True, False, False),
            "trip": lambda: sm.trip(S.F_IMU_TIMEOUT),
            "estop": lambda: sm.host(False, True, False),
        }[step]()
    assert sm.state == state
    return sm


PAIRS = [(s, i) for s in STATES for i in range(len(EVENTS))]


def test_the_table_covers_every_state_and_event():
    assert len(TABLE) == len(STATES) == 6
    assert all(len(row) == len(EVENTS) == 11 for row in TABLE.values())
    assert len(PAIRS) == 66


@pytest.mark.parametrize(("state", "event"), PAIRS, ids=[f"{S.STATE_NAMES[s]}-{EVENTS[i][0]}" for s, i in PAIRS])
def test_transition(state, event):
    sm = machine_in(state)
    fault_before = sm.fault
    name, apply = EVENTS[event]
    apply(sm)
    want = TABLE[state][event]
    assert sm.state == want, f"{S.STATE_NAMES[state]} --{name}--> {sm.name}, expected {S.STATE_NAMES[want]}"
    assert sm.torque_allowed is (want == BAL)
    if want == F:
        # a trip latches its fault code; a later trip does not overwrite the first
        assert sm.fault == (fault_before if state == F else S.F_TIP_OVER)
    elif state == F:
        assert sm.fault == S.F_NONE  # reset: the fault is cleared
    if state != want:
        assert sm.transitions >= 1


@pytest.mark.parametrize("state", STATES, ids=[S.STATE_NAMES[s] for s in STATES])
@pytest.mark.parametrize(("enable", "reset"), [(False, False), (True, False), (False, True), (True, True)])
def test_estop_from_every_state_allows_no_torque(state, enable, reset):
    sm = machine_in(state)
    sm.host(enable, True, reset)
    assert not sm.torque_allowed
    assert sm.state == (E if state in (R, BAL, E) else state)
    # and as long as the e-stop is held, nothing arms
    for _ in range(3):
        sm.host(True, True, False)
        assert not sm.torque_allowed


def test_fault_resets_only_with_enable_off():
    sm = machine_in(F)
    sm.host(True, False, True)
    assert sm.state == F and sm.fault == S.F_IMU_TIMEOUT
    sm.host(False, False, True)
    assert sm.state == R and sm.fault == S.F_NONE


def test_enable_edge_needs_enable_low_first():
    sm = S.SafetyStateMachine(enable_edge=True)
    sm.boot_done()
    sm.devices_seen()
    sm.host(True, False, False)
    assert sm.state == R  # Enable 1 held since start-up: no arming by itself
    sm.host(False, False, False)
    sm.host(True, False, False)
    assert sm.state == BAL


# -- READY -> BALANCING only with fresh devices (the supervisor's gate) ----------------------------------
class NullBus:
    def send(self, msg, timeout=None):
        return True

    def recv(self, timeout=None):
        return None


def ready_loop():
    loop = FirmwareLoop(NullBus(), Controller(ControllerParams(mode="pid")), CodecSet.from_dbc())
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})
    loop.host.enable = True
    return loop


@pytest.mark.parametrize("got", [0, Feedback.MOTOR_R | Feedback.MOTOR_L, Feedback.IMU | Feedback.MOTOR_R])
def test_ready_does_not_arm_on_a_tick_with_missing_feedback(got):
    loop = ready_loop()
    loop.decide(int(got))
    assert loop.safety.state == R
    loop.decide(int(Feedback.ALL))
    assert loop.safety.state == BAL


def test_ready_does_not_arm_with_a_stale_heartbeat():
    loop = ready_loop()
    loop.hb_seen["IMU"] = 0.0  # the IMU's heartbeat is long gone
    loop.sup.wall_check = 10**6  # before the periodic heartbeat check would trip the firmware
    loop.decide(int(Feedback.ALL))
    assert loop.safety.state == R


def test_ready_does_not_arm_with_an_unarmed_drive():
    loop = ready_loop()
    loop.drv_l.armed = False
    loop.decide(int(Feedback.ALL))
    assert loop.safety.state == R
    loop.drv_l.armed = True
    loop.decide(int(Feedback.ALL))
    assert loop.safety.state == BAL


def _odrive_ready_loop():
    from hal.drives import drive_configs, make_drives

    codecs = CodecSet.from_dbc()
    drives = make_drives(drive_configs("odrive-0.6"), codecs)
    loop = FirmwareLoop(NullBus(), Controller(ControllerParams(mode="pid")), codecs, drives=drives)
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})
    loop.host.enable = True
    return loop


@pytest.mark.parametrize(
    "gaps, refused",
    [
        ((1,) * 8, False),  # the loop's rate
        ((1, 1, 40, 1, 1, 1), False),  # one stall of 80 ms among them: the median is still a tick
        ((2, 1, 2, 1, 1, 1), False),  # frames bunched by jitter now and then
        ((5,) * 6, True),  # encoder_rate_ms 10 at 500 Hz
        ((50,) * 6, True),  # 100 ms
    ],
)
def test_ready_measures_a_cyclic_feedbacks_rate_before_it_arms(gaps, refused):
    """An ODrive's estimates are cyclic on its own clock: READY takes the median of the gaps between
    them; a rate that does not give one per tick is refused (FAULT BAD_CONFIG) before arming, the
    median named; one that does may arm (the drives' arming request goes out)."""
    loop = _odrive_ready_loop()
    sup = loop.sup
    tick = 0
    for gap in (1,) + gaps:
        for _ in range(gap - 1):
            sup.supervise(int(Feedback.IMU), tick)
            tick += 1
        sup.supervise(int(Feedback.ALL), tick)
        tick += 1
    if refused:
        assert loop.safety.state == F and sup.refusal and sup.refusal_ticks == gaps[0], sup.refusal_ticks
        assert f"every {gaps[0] * 2:g} ms ({gaps[0]} ticks)" in loop.refusal_text()
        assert not sup.arm_request
    else:
        assert loop.safety.state == R and not sup.refusal and sup.rate_ok_r and sup.rate_ok_l
        assert sup.arm_request  # the host's enable is accepted: the drives arm (not armed yet: READY)
