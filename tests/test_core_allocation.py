"""The controller step is allocation-free: nothing it creates outlives it."""

import gc
import math
import sys
import tracemalloc

import pytest

from firmware_py.controller import Controller
from firmware_py.params import ControllerParams

#: these count the whole process's allocated blocks: run outside pytest-xdist's workers, whose
#: channel thread allocates while a test runs (make test runs them in a second, single process)
pytestmark = pytest.mark.one_process


def drive(c, k0, n):
    for k in range(k0, k0 + n):
        t = k * 0.002
        c.step(0.05 * math.sin(t), 0.05 * math.cos(t), 0.01, 3.0 * t, 3.0 * t + 0.001, 0.5, 0.1)


def heap_growth(drive):
    """Blocks and firmware_py's traced bytes that ``drive(k0, n)`` (n ticks from tick k0) leaves behind,
    after 2000 ticks of warm-up: (blocks, bytes). A leak of one object per tick reads >= 10,000 blocks;
    a handful of floats parked in CPython's float free list can show as traced bytes (24 B each)."""
    drive(0, 2000)  # warm-up
    gc.collect()
    gc.disable()
    try:
        drive(2000, 10_000)  # refill the interpreter's free lists that gc.collect() emptied
        # (the int that holds a block count is itself a block: measure that overhead)
        b0 = sys.getallocatedblocks()
        b1 = sys.getallocatedblocks()
        before = sys.getallocatedblocks()
        drive(12_000, 10_000)
        after = sys.getallocatedblocks()
        overhead = b1 - b0
        tracemalloc.start()
        drive(22_000, 1000)
        snap0 = tracemalloc.take_snapshot()
        drive(23_000, 10_000)
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
    finally:
        gc.enable()
    filt = [tracemalloc.Filter(True, "*firmware_py*")]
    diff = snap1.filter_traces(filt).compare_to(snap0.filter_traces(filt), "filename")
    return after - before - overhead, sum(d.size_diff for d in diff)


@pytest.mark.parametrize("mode", ["pid", "ndob", "ndob-pitchref"])
@pytest.mark.parametrize("observer", ["aux", "filtered"])
def test_step_allocation_free(mode, observer):
    c = Controller(ControllerParams(mode=mode, observer=observer))
    blocks, traced = heap_growth(lambda k0, n: drive(c, k0, n))
    assert blocks <= 0, f"allocated blocks grew by {blocks}"
    assert traced <= 10 * 24, f"traced growth in firmware_py: {traced} B"


def _live_blocks() -> int:
    gc.collect()  # empties the interpreter's free lists: what remains is alive
    return sys.getallocatedblocks()


def test_rate_limiter_holds_as_many_objects_limiting_or_tracking():
    """A run's heap count must not depend on the state it ends in: a rate limiter whose output
    were the caller's own float while tracking, and a new one while limiting, would hold one
    object more when it ends limiting (the allocation bench read 1 block of 'growth' so)."""
    from firmware_py.filters import RateLimiter

    lim = RateLimiter(1.0, 0.01)  # at most 0.01 per step

    class Caller:  # keeps its target alive between steps, as the controller's attributes do
        target = 0.0

    c = Caller()
    scale = float(len("abc"))  # targets computed at run time, not shared code constants

    def step(u):
        c.target = u
        lim.update(c.target)

    step(0.001 * scale)
    step(0.002 * scale)  # within one step of the output: tracks
    assert lim.y == c.target
    tracking = _live_blocks()
    same = _live_blocks() - tracking  # a held count is itself an object: measure that
    step(0.5 * scale)  # far away: limits
    assert lim.y < c.target
    limiting = _live_blocks()
    assert limiting - tracking == same
    lim.reset(0.0)
    assert math.copysign(1.0, lim.update(-0.0)) == -1.0  # u * 1.0 keeps the sign of zero


def predict_drive(c, pr, k0, n):
    """Ticks on the ride-through path: every other tick predicted (observer frozen), as the loop does."""
    for k in range(k0, k0 + n):
        if k % 2:
            pr.predict(c.torque_r_nm, c.torque_l_nm, c.d1, c.d2, c.d3)
            c.observer_frozen = True
            c.step(pr.pitch_rad, pr.pitch_rate_rps, pr.yaw_rate_rps, pr.wheel_r_rad, pr.wheel_l_rad, 0.5, 0.1)
            c.observer_frozen = False
        else:
            t = k * 0.002
            c.step(0.05 * math.sin(t), 0.05 * math.cos(t), 0.01, 3.0 * t, 3.0 * t + 0.001, 0.5, 0.1)
            pr.anchor(0.05 * math.sin(t), 0.05 * math.cos(t), 0.01, 3.0 * t, 3.0 * t + 0.001, c.v_est_mps)


@pytest.mark.parametrize("observer", ["aux", "filtered"])
def test_prediction_path_allocation_free(observer):
    """The ride-through prediction (firmware_py/predictor.py) and the frozen-observer step leave
    nothing behind: the same measurement as above."""
    from firmware_py.predictor import Predictor

    c = Controller(ControllerParams(observer=observer))
    pr = Predictor(c.robot, c.params.dt_s)
    blocks, traced = heap_growth(lambda k0, n: predict_drive(c, pr, k0, n))
    assert pr.ticks > 10_000 and math.isfinite(c.torque_r_nm)
    assert blocks <= 0, f"allocated blocks grew by {blocks}"
    assert traced <= 10 * 24, f"traced growth in firmware_py: {traced} B"


def full_tick_growth(controller, extra_frames, imu_every=None, serve=False):
    """Whole firmware ticks (FirmwareLoop.step: collect, supervise, control, send) on prepared frames:
    DriveCmd, both MotorFb and ImuMotion (missing on the ticks where ``imu_every(k)`` is false), plus
    ``extra_frames(frame, k)``'s (``serve``: a waiting parameter request is served after each tick, as
    FirmwareLoop.run does between ticks). 6000 ticks of warm-up, then 3000 measured: returns (loop, ticks measured,
    (blocks left behind, gc collections per generation, unreachable objects))."""
    import can

    from firmware_py.loop import FirmwareLoop
    from hal.codec import CodecSet
    from hal.e2e import E2EProtector
    from tools.bench.alloc import _blocks_across

    codecs = CodecSet.from_dbc()

    class NullBus:
        def send(self, msg, timeout=None):
            return True

        def recv(self, timeout=None):
            return None

    prot = {n: E2EProtector(codecs[n]) for n in ("MotorFb_R", "MotorFb_L", "ImuMotion", "ImuAccel", "DriveCmd")}

    def frame(name, *values):
        m = codecs[name].encode(*values)
        prot[name].protect(m.data)
        return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)

    k0, warm, n = 20_000, 3000, 3000
    ticks = []
    for k in range(k0, k0 + 2 * warm + n):
        t = k * 0.002
        fr = [
            frame("DriveCmd", 0, 0, 2, 1, 0, 0.3, 0.0, 0),
            frame("MotorFb_R", 0, 0, 1, int(2000 * t) % 100_000, 1.0, k & 0xFF),
            frame("MotorFb_L", 0, 0, 1, int(2000 * t) % 100_000, 1.0, k & 0xFF),
        ]
        if imu_every is None or imu_every(k):
            fr.append(
                frame("ImuMotion", 0, 0, 0, 0.01 * math.sin(t) + 1e-4 * (k % 3), 0.01 * math.cos(t), 0.0, k & 0xFF)
            )
        fr.extend(extra_frames(frame, k))
        ticks.append(tuple(fr))
    loop = FirmwareLoop(NullBus(), controller, codecs)
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({nm: 1e18 for nm in loop.hb_seen})

    def run(a, b):
        ps = loop.params
        for i in range(a, b):
            loop.step(k0 + i, frames=ticks[i])
            if serve and ps.n_in != ps.n_out:
                ps.serve(k0 + i)

    run(0, 2 * warm)
    return loop, 2 * warm + n, _blocks_across(lambda: run(2 * warm, 2 * warm + n))


def test_full_tick_with_ride_through_leaves_no_heap_growth():
    """Whole firmware ticks with every third tick's IMU frame missing, so that a third of the ticks run
    on the prediction: no heap block left behind, no gc collection (gc on). One kept object per tick
    would read 3000 here."""
    from firmware_py import safety as S

    loop, ticks, (growth, counts, unreachable) = full_tick_growth(
        Controller(ControllerParams()), lambda frame, k: (), imu_every=lambda k: k % 3
    )
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]
    assert loop.predictor.ticks >= ticks // 3 - 1
    assert growth <= 0 and sum(counts) == 0 and unreachable == 0, (growth, counts, unreachable)


def slip_drive(c, k0, n):
    """Ticks with the slip hold on: the accelerometer every 5th tick (as ImuAccel), and every 400 ticks
    the wheels spin up for 40 ticks against it, so slip is declared (onset, roll-back, hold, end)."""
    for k in range(k0, k0 + n):
        t = k * 0.002
        if k % 5 == 0:
            c.accel_sample(0.05 * math.sin(t))
        spin = 0.5 * min(k % 400, 40) * 0.002 * 40  # rad of extra wheel turn, growing over 40 ticks
        c.step(0.05 * math.sin(t), 0.05 * math.cos(t), 0.01, 3.0 * t + spin, 3.0 * t + 0.001 + spin, 0.5, 0.1)


@pytest.mark.parametrize("observer", ["aux", "filtered"])
def test_slip_hold_path_allocation_free(observer):
    """The slip detector, the roll-back ring and the held observer (firmware_py/slip.py) leave nothing
    behind: the measurement of test_step_allocation_free."""
    c = Controller(ControllerParams(mode="ndob-pitchref", observer=observer, slip_threshold_mps=0.1))
    blocks, traced = heap_growth(lambda k0, n: slip_drive(c, k0, n))
    assert c.slip.events >= 50 and c.slip.ticks > 2000  # the slip path did run
    assert blocks <= 0, f"allocated blocks grew by {blocks}"
    assert traced <= 10 * 24, f"traced growth in firmware_py: {traced} B"


def test_full_tick_with_imu_accel_and_the_slip_hold_leaves_no_heap_growth():
    """Whole firmware ticks with ImuAccel read (the slip hold on): the E2E check and decode of ImuAccel,
    the detector, the supervisor's encoder check skipping slip. Now and then the accelerometer says the
    body brakes hard while the wheels keep their speed: slip."""
    from firmware_py import safety as S

    def accel(frame, k):
        if k % 5:
            return ()
        return (frame("ImuAccel", 0, 0, -8.0 if k % 1000 < 50 else 0.0, 0.0, 9.81, 0.0),)

    c = Controller(ControllerParams(slip_threshold_mps=0.1))
    loop, ticks, (growth, counts, unreachable) = full_tick_growth(c, accel)
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]
    assert loop.imu.accel_updates >= ticks // 5 - 1 and c.slip.events >= 5
    assert loop.sup.slip_skipped_ticks > 0
    assert growth <= 0 and sum(counts) == 0 and unreachable == 0, (growth, counts, unreachable)


def test_full_tick_with_parameter_requests_leaves_no_heap_growth():
    """Live tuning's path: a ParamReq every tick (copied into the ring in the tick), served between
    ticks (E2E check, decode, rules, ParamAns), a set of kp_vel every 10 ticks (the bumpless transfer,
    the history of changes, full after the warm-up), and 8 requests in one tick every 100 (the ring
    full: dropped and counted). No heap block left behind, no gc collection."""
    from firmware_py import safety as S
    from hal.codec import CodecSet
    from hal.param_table import by_name
    from hal.paramreq import ParamReqTx

    tx = ParamReqTx(CodecSet.from_dbc())
    kp = by_name("kp_vel_nms_per_m")

    def copy(m):
        import can

        return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)

    def requests(frame, k):
        if k % 100 == 0:
            return tuple(copy(tx.get(kp.id)) for _ in range(8))
        if k % 10 == 0:  # nine sets per 100 ticks: 540 in the warm-up, the history (64) full
            return (copy(tx.set(kp.id, kp.default * (1.1 if k % 20 else 1.0))),)
        return (copy(tx.get(kp.id)),)

    loop, ticks, (growth, counts, unreachable) = full_tick_growth(Controller(ControllerParams()), requests, serve=True)
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]
    ps = loop.params
    assert ps.handled >= ticks - 100 and ps.changes >= 9 * ticks // 100 - 2 and ps.dropped > 0
    assert len(ps.history) == 64  # the bounded history was full before the measured ticks
    # the tick's side (take: a copy into the ring) creates nothing; between ticks a set replaces the
    # frozen ControllerParams (dataclasses.replace) and the history's oldest entry: as many objects
    # held after as before. (With one set per 100 ticks the history was still filling in the measured
    # window: 13 blocks, its last four entries; with three per 100, 2 blocks that did not grow with
    # the number of sets: which entries the window's two ends hold. A history kept unbounded grows.)
    assert growth <= 0 and sum(counts) == 0 and unreachable == 0, (growth, counts, unreachable)
