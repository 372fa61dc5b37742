"""The slip hold (the contact world's remedy for wheel slip, docs/worlds.md): firmware_py/slip.py's
detector, the observer held and rolled back, the velocity loop paused, the encoder check skipping
slip, and what it does in the MuJoCo world."""

import math
import threading
import uuid

import pytest

from firmware_py.controller import Controller
from firmware_py.model import NominalModel
from firmware_py.observer import AuxNdob, FilteredNdob
from firmware_py.params import ControllerParams, ParamError, RobotParams, SafetyParams
from firmware_py.slip import SlipDetector

DT = 0.002
G = 9.81


def detector(threshold=0.1, hold_s=0.1, leak_s=0.3, h=0.1):
    return SlipDetector(threshold, hold_s, leak_s, h, G, DT)


def rolling(sd, n, a_mps2=0.0, v0=0.0, theta=0.0, bias=0.0, every=5, k0=0):
    """n ticks of a robot rolling without slip at a constant acceleration: the encoders' velocity and
    the accelerometer (sampled every ``every`` ticks, as ImuAccel) agree; returns the largest |s| and v."""
    v = v0
    worst = 0.0
    for k in range(k0, k0 + n):
        if k % every == 0:
            # f_x = x'' cos(theta) - g sin(theta) at a constant pitch (theta'' = 0), plus a bias
            sd.accel(a_mps2 * math.cos(theta) - G * math.sin(theta) + bias)
        v += a_mps2 * DT
        assert not sd.update(v, theta, 0.0), f"slip declared at tick {k} (s {sd.s_mps:.3f} m/s)"
        worst = max(worst, abs(sd.s_mps))
    return worst, v


def test_rolling_without_slip_is_never_slip_even_leaning_and_accelerating():
    sd = detector()
    worst, _ = rolling(sd, 5000, a_mps2=1.5, theta=0.2)
    # the accelerometer's 10 ms sample hold against a steady acceleration: a bounded lag, no drift
    assert worst < 0.02


def test_a_constant_accelerometer_bias_is_forgotten_by_the_leak():
    sd = detector()
    worst, _ = rolling(sd, 20_000, bias=0.2)  # 0.2 m/s^2: a badly calibrated IMU
    # the leak bounds it: s -> bias * leak_s = 0.06 m/s, below the 0.1 m/s threshold
    assert 0.05 < worst < 0.065


def test_a_wheel_spinning_up_is_slip_within_a_few_ticks_and_clears_after_the_hold():
    sd = detector()
    _, v = rolling(sd, 500, v0=1.0)
    sd.accel(0.0)  # the body keeps its speed ...
    onset = None
    for k in range(25):  # ... while the wheels gain 20 m/s^2 for 50 ms (a wheel spinning on ice)
        v += 20.0 * DT
        if sd.update(v, 0.0, 0.0) and onset is None:
            onset = k
    assert onset is not None and onset <= 3  # 0.1 m/s at 0.04 m/s a tick: the third tick
    assert sd.events == 1
    v = 1.0  # the wheels grip again: the encoders read the body's speed
    cleared = None
    for k in range(400):
        if not sd.update(v, 0.0, 0.0):
            cleared = k
            break
    # s falls back by the step at once (less what the leak forgot over the spin: 1 m/s gained, about
    # 0.08 m/s forgotten, below the threshold); then the hold (0.1 s = 50 ticks) runs out
    assert cleared is not None and 49 <= cleared <= 52
    assert sd.events == 1


def test_without_an_accelerometer_it_never_declares_slip():
    sd = detector()
    v = 0.0
    for _ in range(1000):
        v += 50.0 * DT
        assert not sd.update(v, 0.0, 0.0)


def test_the_pitch_rate_lever_arm_is_not_slip():
    """A body rocking about the axle (theta'' != 0) moves an IMU 0.1 m up the body axis: the
    accelerometer's h theta'' is the gyro's rate change times h, not slip."""
    sd = detector(h=0.1)
    worst = 0.0
    for k in range(5000):
        t = k * DT
        w = 2.0 * math.cos(8.0 * t)  # pitch rate, rad/s: +-0.25 rad of rocking at 1.3 Hz
        if k % 5 == 0:
            sd.accel(0.1 * (-16.0 * math.sin(8.0 * t)))  # h theta'', the axle standing still
        sd.update(0.0, 0.0, w)
        worst = max(worst, abs(sd.s_mps))
    assert worst < 0.05
    assert sd.events == 0


def test_slip_parameters_are_range_checked():
    with pytest.raises(ParamError, match="slip_threshold_mps"):
        ControllerParams(slip_threshold_mps=-0.1)
    with pytest.raises(ParamError, match="slip_leak_s"):
        ControllerParams(slip_leak_s=0.0)
    with pytest.raises(ParamError, match="encoder_slip_pause_s"):
        SafetyParams(encoder_slip_pause_s=-1.0)
    assert ControllerParams().slip_threshold_mps == 0.0  # off by default
    assert Controller().slip is None


@pytest.mark.parametrize("cls", [AuxNdob, FilteredNdob])
def test_a_held_observer_resumes_from_its_estimate_without_a_jump(cls):
    """Through a hold the velocity changes (the wheels spin up and grip again at another speed); the
    next update must go on from the held D^. AuxNdob's D^ = z + Y q' would jump by y M11 dv
    (10 rad/s x 24 kg x 1 m/s = 240 N) if z were not re-based."""
    m = NominalModel(RobotParams())
    obs = cls(m, 10.0, DT) if cls is AuxNdob else cls(m, 10.0, 20.0, DT)
    for _ in range(3000):  # a constant push: d1 converges to 20 N
        obs.update(0.0, 1.0, 0.0, 0.0, -20.0 * 0.127 / 2, -20.0 * 0.127 / 2)
    d_held = obs.d1
    assert abs(d_held - 20.0) < 1.0
    for k in range(100):  # the hold, the wheels' velocity running to 3 m/s and back to 2
        obs.hold(0.0, 1.0 + 2.0 * math.sin(math.pi * k / 100) + k / 100, 0.0, 0.0)
    assert obs.d1 == d_held
    obs.update(0.0, 2.0, 0.0, 0.0, -20.0 * 0.127 / 2, -20.0 * 0.127 / 2)
    assert abs(obs.d1 - d_held) < 2.0


def test_slip_rolls_the_estimate_back_and_holds_it():
    """At the onset the estimate goes back to its value of slip_rollback_s before (the observer had
    begun to read the slip), and stays there while slip lasts; the velocity loop's integral is held."""
    p = ControllerParams(mode="ndob-pitchref", slip_threshold_mps=0.1, slip_rollback_s=0.05)
    c = Controller(p)
    d1s = []
    wheel = 0.0
    v = 0.0
    for k in range(3000):  # standing, a steady push from behind builds d1
        if k % 5 == 0:
            c.accel_sample(0.0)
        c.step(0.0, 0.0, 0.0, wheel, wheel, 0.0, 0.0)
        d1s.append(c.d1)
    assert not c.slipping
    # the wheels spin up (encoders only; the accelerometer says the body does not move)
    for k in range(3000, 3100):
        if k % 5 == 0:
            c.accel_sample(0.0)
        v += 30.0 * DT
        wheel += v / 0.127 * DT
        c.step(0.0, 0.0, 0.0, wheel, wheel, 0.0, 0.0)
        d1s.append(c.d1)
        if c.slipping:
            break
    onset = len(d1s) - 1
    assert c.slipping and onset < 3010
    assert c.d1 == d1s[onset - 25]  # 0.05 s = 25 ticks back
    iv = c.pid_vel.integral
    held = c.d1
    for _ in range(20):
        v += 30.0 * DT
        wheel += v / 0.127 * DT
        c.step(0.0, 0.0, 0.0, wheel, wheel, 0.0, 0.0)
        assert c.slipping and c.d1 == held
    assert c.pid_vel.integral == iv


def test_the_encoder_check_skips_slip_for_at_most_its_pause():
    """A stuck encoder reads as slip to the detector; the encoder check skips windows while slip is
    declared, but only encoder_slip_pause_s in a row: then a mismatch trips as before."""
    from firmware_py.monitor import EncoderMonitor

    sp = SafetyParams(encoder_slip_pause_s=0.2)
    mon = EncoderMonitor(sp, 0.127, 0.47, DT)
    # the supervisor's logic, in isolation: a wheel turning, the other stuck, the gyro still
    pause_ticks = int(sp.encoder_slip_pause_s * 500 + 1e-9)
    left = pause_ticks
    tripped_at = None
    for k in range(1000):
        wr, wl = 0.05 * k, 0.0
        slipping = True  # declared all along
        if slipping and left > 0:
            left -= 1
            mon.restart(wr, wl)
        elif mon.update(wr, wl, 0.0, 1):
            tripped_at = k
            break
    assert tripped_at is not None and pause_ticks <= tripped_at <= pause_ticks + sp.encoder_window_ticks


@pytest.mark.parametrize("name", ["ramp-climb", "uphill-downhill", "climb-stop"])
def test_the_paper_scenarios_never_declare_slip_and_run_the_same(name):
    """In the analytic world nothing slips: with the hold on (0.1 m/s) no slip is declared and every
    torque is the same as with it off. This also checks the simulated accelerometer through the slope
    blends, where the axle's speed is v (1 - r alpha'(s)): the IMU model that left that out read
    0.16 to 0.18 m/s of 'slip' at ramp-climb's ramp entry."""
    import numpy as np

    from sim_bus.scenarios import build
    from tools import inprocess

    sc = build(name)
    for mode in ("ndob", "ndob-pitchref"):
        off = inprocess.run(sc, mode)
        on = inprocess.run(sc, mode, params=ControllerParams(slip_threshold_mps=0.1))
        assert on.slip_events == 0, (mode, on.slip_declared_s)
        assert np.array_equal(off["tau_r_nm"], on["tau_r_nm"]) and np.array_equal(off["tau_l_nm"], on["tau_l_nm"])


def _mujoco():
    from sim_bus.mujoco_world import mujoco_available

    ok, why = mujoco_available()
    if not ok:
        pytest.skip(why)


def test_in_the_mujoco_world_the_slip_hold_keeps_ndob_up_on_the_ice_patch():
    """The case of docs/worlds.md: ndob reaches the 10 deg ramp's mu 0.2 patch slow and accelerating,
    its wheels spin and it falls; with the slip hold (0.1 m/s) it crosses. In-process, seed 0."""
    _mujoco()
    from tools.worlds import SLIP_HOLD_THRESHOLD_MPS, format_slip_hold, slip_hold

    (row,) = slip_hold(modes=("ndob",), cases=(("ice-patch", None, (None,)),))
    assert row["off"]["fell"] and not row["on"]["fell"]
    assert row["off"]["slip_events"] == 0 and row["on"]["slip_events"] >= 1 and row["on"]["slip_declared_s"] > 0.5
    assert SLIP_HOLD_THRESHOLD_MPS == 0.1
    assert "falls: 1 of 1 off, 0 on (1 saved, 0 caused)" in format_slip_hold([row])


@pytest.mark.slow
def test_without_slip_the_hold_changes_nothing_in_the_mujoco_world():
    """ramp-climb in MuJoCo: the detector's |s| stays at 0.02 m/s, nothing is declared, the run is the
    same tick for tick."""
    _mujoco()
    import numpy as np

    from sim_bus.scenarios import build
    from tools import inprocess

    sc = build("ramp-climb")
    off = inprocess.run(sc, "ndob-pitchref", world="mujoco")
    on = inprocess.run(sc, "ndob-pitchref", params=ControllerParams(slip_threshold_mps=0.1), world="mujoco")
    assert on.slip_events == 0
    assert np.array_equal(off["tau_r_nm"], on["tau_r_nm"]) and np.array_equal(off["v_mps"], on["v_mps"])


@pytest.mark.slow
def test_over_a_bus_the_firmware_reads_imu_accel_and_crosses_the_ice_patch():
    """The real firmware loop and simulator server (python-can's virtual bus, the MuJoCo world): the
    firmware reads ImuAccel, declares slip, skips the encoder check through it and stays BALANCING.
    Without the encoder check's pause the slip trips "encoder implausible" and the robot falls."""
    _mujoco()
    import can

    from firmware_py.loop import FirmwareLoop
    from hal.bus import NodeBus
    from sim_bus.scenarios import build
    from sim_bus.server import SimServer

    sc = build("ice-patch")
    ch = f"twip-{uuid.uuid4().hex}"
    sim_bus_ = NodeBus(can.Bus(interface="virtual", channel=ch))
    fw_bus = NodeBus(can.Bus(interface="virtual", channel=ch))
    # the simulator's thread shares this process: the wall-clock waits get 10 s, as in
    # test_virtual_loop (a starved thread is no heartbeat timeout here; the slip hold is the claim)
    server = SimServer(sc, sim_bus_, idle_timeout_s=10.0, world="mujoco")
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        ctrl = Controller(ControllerParams(mode="ndob", slip_threshold_mps=0.1))
        loop = FirmwareLoop(fw_bus, ctrl, lockstep_timeout_s=10.0, safety=SafetyParams(heartbeat_timeout_s=10.0))
        assert loop.wait_devices(5.0)
        status = loop.run(int(round(sc.duration_s * 500)))
        th.join(10)
    finally:
        sim_bus_.shutdown()
        fw_bus.shutdown()
    assert status["state"] == "BALANCING", status.get("fault")
    assert loop.imu.accel_updates >= int(sc.duration_s * 100) - 2 and loop.imu.accel_rejected == 0
    assert ctrl.slip.events >= 1 and loop.sup.slip_skipped_ticks > 0
    assert abs(server.plant.theta_rad) < 0.5
    sh = status["slip_hold"]  # what twip run prints of it
    assert sh["episodes"] == ctrl.slip.events and sh["imu_accel_frames"] == loop.imu.accel_updates
    from tools.cli.run import status_lines

    lines = status_lines(status, False)
    assert any(line.startswith(f"slip hold: slip declared {sh['episodes']} times") for line in lines)
