"""``twip bringup`` and the simulator's wheels-up world (``twip-sim --wheels-up``, sim_bus/stand.py).

The stand world in process: a torque on a free wheel accelerates it at T/J less the axle friction,
the body's pitch follows the operator's script, the hand turns move the wheels; ``make_world``
keeps the analytic plant the default. The bring-up's analysis (spin, tilt, turn) on made-up
samples: each check passes on the right numbers and fails on the wrong ones with the robot-file key.
Over udp_multicast (marked ``bus`` and ``slow``): the simulator in wheels-up lockstep with the TRUE
configuration (ODrive 0.6 drives at nodes 3 and 5, directions 1 and -1; a WitMotion serial IMU
mounted x+,y+) against ``twip bringup`` with the correct robot file (exit 0), with the left drive's
direction flipped (exit 1, ``drives.left.direction``), with the IMU's pitch negated (``imu.mount =
"x-,y-"``, a sensor turned 180 deg about z: exit 1, ``imu.mount``) and with a wrong gear ratio
(exit 1, ``drives.right.gear``); a firmware heard on the bus is refused (exit 2)."""

from __future__ import annotations

import json
import math
import sys
import threading
import time

import pytest

from sim_bus.plant import Plant, PlantParams
from sim_bus.scenarios import build
from sim_bus.sensors import SensorParams, Sensors
from sim_bus.stand import StandScript, StandWorld
from sim_bus.world import make_world
from tools import bringup as B

DT = 0.002


# --------------------------------------------------------------------------------------------------
# the stand world


def _run(world, seconds):
    for _ in range(int(round(seconds / DT))):
        world.advance(DT)


def test_a_torque_on_a_free_wheel_accelerates_it_at_t_over_j():
    """Friction off: T/J exactly once the 2 ms motor lag has settled (phi = a t^2 / 2 less the lag's
    a T_m t); the other wheel stays at rest; J is the plant's j_wheel_kgm2 and nothing else."""
    p = PlantParams(friction_enabled=False)
    w = StandWorld(p)
    T = 0.5
    w.command_torque(T, 0.0)
    _run(w, 0.4)
    a = T / p.j_wheel_kgm2
    assert w.wheel_acc_r_rps2 == pytest.approx(a, rel=1e-9)
    assert w.wheel_rate_rel_r_rps == pytest.approx(a * (0.4 - p.motor_lag_s), rel=1e-4)
    assert w.phi_rel_r_rad == pytest.approx(0.5 * a * 0.4**2 - a * p.motor_lag_s * 0.4, rel=1e-3)
    assert w.phi_rel_l_rad == 0.0 and w.wheel_rate_rel_l_rps == 0.0
    assert w.theta_rad == 0.0 and w.x_m == 0.0 and w.v_mps == 0.0  # the body is held
    # saturation as the plant's
    w.command_torque(100.0, 0.0)
    w.advance(1.0)
    assert w.tau_r_applied_nm == pytest.approx(p.motor_torque_limit_nm)


def test_axle_friction_as_the_plants_slows_the_wheel():
    """Friction on: the acceleration is (T - b w - Tc tanh(w / eps)) / J at every instant, lower
    than T/J; with the torque off the wheel coasts down and stops."""
    p = PlantParams()
    w = StandWorld(p)
    T = 0.5
    w.command_torque(T, 0.0)
    _run(w, 0.4)
    om = w.wheel_rate_rel_r_rps
    f = p.axle_viscous_nms_per_rad * om + p.axle_coulomb_nm * math.tanh(om / p.coulomb_smoothing_radps)
    assert w.wheel_acc_r_rps2 == pytest.approx((w.tau_r_applied_nm - f) / p.j_wheel_kgm2, rel=1e-9)
    mean = 2.0 * w.phi_rel_r_rad / 0.4**2
    assert 0.7 * T / p.j_wheel_kgm2 < mean < 0.9 * T / p.j_wheel_kgm2, mean  # friction takes 10 to 30 %
    w.command_torque(0.0, 0.0)
    _run(w, 3.0)
    assert abs(w.wheel_rate_rel_r_rps) < 0.01


def test_the_body_pitch_follows_the_operator_script():
    """Level until tilt_at, +0.25 rad after 1 s, held 2 s, level again 1 s later; the rate is the
    pitch's derivative; the IMU reads it; each wheel turned forward a quarter turn by hand."""
    sc = StandScript(tilt_at_s=1.0)
    w = StandWorld(PlantParams(), sc)
    sens = Sensors(SensorParams(enabled=False))
    seen = {}
    for k in range(1, int(round(9.0 / DT)) + 1):
        w.advance(DT)
        t = round(k * DT, 6)
        if t in (0.9, 1.5, 2.0, 3.0, 4.0, 4.5, 5.0, 5.5):
            seen[t] = (w.theta_rad, sens.sample(w).imu_pitch_rad)
    assert seen[0.9] == (0.0, 0.0)
    assert seen[1.5][0] == pytest.approx(0.125) and seen[2.0][0] == pytest.approx(0.25)
    assert seen[3.0][0] == pytest.approx(0.25) and seen[4.0][0] == pytest.approx(0.25)
    assert seen[4.5][0] == pytest.approx(0.125)
    assert seen[5.0][0] == pytest.approx(0.0, abs=1e-12) and seen[5.5] == (0.0, 0.0)
    assert all(v[0] == v[1] for v in seen.values())  # ideal sensors: the IMU pitch is the body's
    h = 1e-6
    for t in (1.2, 1.7, 4.3, 4.9):
        num = (sc.pitch(t + h)[0] - sc.pitch(t - h)[0]) / (2 * h)
        assert sc.pitch(t)[1] == pytest.approx(num, rel=1e-6, abs=1e-9)
    # the hand turns (right at the tilt's end + 1 s = 6 s, left 2 s later) moved each wheel +pi/2
    assert sc.turn_start_s == (6.0, 8.0)
    assert w.hand_turns == 2
    assert w.phi_rel_r_rad == pytest.approx(math.pi / 2, abs=0.02)
    assert w.phi_rel_l_rad == pytest.approx(math.pi / 2, abs=0.02)


def test_make_world_keeps_the_plant_the_default():
    sc = build("ramp-climb")
    plant, _ = make_world(sc, jit=False)
    assert isinstance(plant, Plant)
    stand, _ = make_world(sc, wheels_up=True, stand_script=StandScript(tilt_at_s=2.0))
    assert isinstance(stand, StandWorld) and stand.script.tilt_at_s == 2.0
    assert stand.params.friction_enabled == sc.friction


# --------------------------------------------------------------------------------------------------
# the analysis of the bring-up's samples


class _Cfg:
    def __init__(self, profile="odrive-0.6", node_id=3, direction=1, gear_ratio=1.0):
        self.profile, self.node_id, self.direction, self.gear_ratio = profile, node_id, direction, gear_ratio


def _samples(a, t0, t1, v0=0.0, p0=0.0):
    ts = [t0 + i * DT for i in range(int(round((t1 - t0) / DT)) + 1)]
    return ts, [p0 + v0 * (t - t0) + 0.5 * a * (t - t0) ** 2 for t in ts]


def _spin(k=1.0, direction_ok=True, friction=0.05, j=0.018, torque=0.5, gear=1.0):
    """Samples of a wheel spun with torque T: measured acceleration k^2 T/J - k f/J (module doc)."""
    s = 1.0 if direction_ok else -1.0
    a = s * (k * k * torque - k * friction) / j
    spin = _samples(a, 0.0, 0.4)
    v = a * 0.4
    coast = _samples(-s * k * friction / j, 0.4, 0.6, v0=v, p0=spin[1][-1])
    return B.spin_check("right", _Cfg(gear_ratio=gear), torque, j, spin, coast)


def test_spin_check_passes_the_right_wheel():
    c = _spin()
    assert c.ok, c.line()
    assert c.data["ratio"] == pytest.approx(1.0) and c.data["ratio_raw"] == pytest.approx(1 - 0.05 / 0.5)


def test_spin_check_fails_a_backward_turn():
    """Torque and encoder disagree in sign: the drive's own setting (no robot-file key)."""
    c = _spin(direction_ok=False)
    assert not c.ok and c.key is None and "turned backward" in c.message, c.line()


def test_spin_check_fails_a_wrong_gear_ratio_with_the_right_value():
    """The file says 2, the drive has 1: measured (1/2)^2 = 0.25 of T/J; the key and g_true."""
    c = _spin(k=0.5, gear=2.0)
    assert not c.ok and c.key == "drives.right.gear", c.line()
    assert c.value == pytest.approx(1.0, abs=0.02) and c.now == 2.0
    c = _spin(k=2.0, gear=1.0)
    assert not c.ok and c.value == pytest.approx(2.0, abs=0.02), c.line()


def test_spin_check_fails_a_wheel_that_does_not_turn():
    spin = _samples(0.0, 0.0, 0.4)
    c = B.spin_check("left", _Cfg(), 0.5, 0.018, spin, _samples(0.0, 0.4, 0.6))
    assert not c.ok and "did not turn" in c.message and c.key is None, c.line()


def test_spin_check_without_a_coast_uses_the_raw_ratio():
    """The wheel stopped while coasting (much friction): the raw ratio and its wider band."""
    spin = _samples(0.4 * 0.5 / 0.018, 0.0, 0.4)  # friction took 60 % of the torque
    still = ([0.4 + i * DT for i in range(100)], [spin[1][-1]] * 100)
    c = B.spin_check("right", _Cfg(), 0.5, 0.018, spin, still)
    assert c.ok and "raw" in c.message and c.data["ratio"] == pytest.approx(0.4), c.line()


def test_suggest_mount_reads_the_axis_that_moved():
    assert B.suggest_mount(0.0, 0.25) == "x+,y+"
    assert B.suggest_mount(0.01, -0.25) == "x-,y-"
    assert B.suggest_mount(-0.25, 0.0) == "y+,x-"  # turned 90 deg about z (docs/devices/serial-imu.md)
    assert B.suggest_mount(0.25, 0.0) == "y-,x+"


def test_tilt_check_names_imu_mount():
    ok = B.tilt_check("witmotion", "x+,y+", 0.25, 0.0, (0.0, 0.25), 3.0)
    assert ok.ok, ok.line()
    sign = B.tilt_check("witmotion", "x-,y-", -0.25, 0.0, (0.0, 0.25), 3.0)
    assert not sign.ok and sign.key == "imu.mount" and sign.value == "x+,y+" and sign.now == "x-,y-"
    axis = B.tilt_check("witmotion", "y+,x-", 0.0, 0.25, (0.0, 0.25), 3.0)
    assert not axis.ok and "axis is wrong" in axis.message and axis.value == "x+,y+", axis.line()
    none = B.tilt_check("witmotion", None, 0.01, 0.0, (0.0, 0.01), 8.0)
    assert not none.ok and none.key is None and "no forward tilt" in none.message
    can = B.tilt_check("twip", None, -0.25, None, None, 3.0)
    assert not can.ok and can.key is None and "sign is wrong" in can.message


def test_turn_check_names_the_direction_and_the_node_ids():
    cfgs = (_Cfg(node_id=3, direction=1), _Cfg(node_id=5, direction=1))
    assert B.turn_check("left", cfgs, 1.5, 0.0, 2.0).ok
    c = B.turn_check("left", cfgs, -1.5, 0.0, 2.0)
    assert c.line() == (
        "FAIL  turn left: drives.left.direction: a forward turn by hand read as backward (-1.50 rad): "
        "set drives.left.direction = -1 (now 1)"
    )
    c = B.turn_check("right", cfgs, 0.0, 1.5, 2.0)
    assert not c.ok and c.key == "drives.right.node_id" and c.value == 5 and c.now == 3, c.line()
    assert not B.turn_check("right", cfgs, 0.1, 0.0, 8.0).ok


def test_a_bad_robot_file_is_exit_2(tmp_path, capsys):
    from tools import cli

    f = tmp_path / "robot.toml"
    for text, key in (
        ('[imu]\nprofile = "witmotion"\nmount = "x+,z+"\n', "imu.mount"),
        ("[drives.right]\ndirection = -1\n", "drives.right.direction"),  # a twip drive cannot be mirrored
    ):
        f.write_text(text)
        assert cli.main(["bringup", "--config", str(f), "--yes"]) == 2
        assert key in capsys.readouterr().err


def test_every_way_out_zeroes_and_disarms(tmp_path):
    """Ctrl-C in the middle of a check: both ODrives get Set_Axis_State IDLE and the bring-up's
    heartbeat says STOPPED (FirmwareLoop.shutdown_commands) before the interrupt goes on."""
    import can

    from hal.bus import open_node_bus
    from hal.codec import CodecSet
    from hal.odrive import IDLE, odrive_database
    from hal.protocol import NmtState
    from hal.robotfile import load

    f = tmp_path / "robot.toml"
    chan = f"bringup-{time.monotonic_ns()}"
    f.write_text(
        f'[bus]\ninterface = "virtual"\nchannel = "{chan}"\n[drives]\nprofile = "odrive-0.6"\n'
        "[drives.right]\nnode_id = 3\n[drives.left]\nnode_id = 5\ndirection = -1\n"
    )
    rf = load(f)
    watch = can.Bus(interface="virtual", channel=chan)
    bus = open_node_bus(None, (), **rf.bus.kwargs())
    try:
        bu = B.Bringup(rf, bus)
        bu.loop.wait_devices = lambda timeout_s: True

        def interrupted(i):
            raise KeyboardInterrupt

        bu.spin = interrupted
        with pytest.raises(KeyboardInterrupt):
            bu.run()
        frames = []
        while (m := watch.recv(0.1)) is not None:
            frames.append(m)
    finally:
        bus.shutdown()
        watch.shutdown()
    idle = set()
    for node in (3, 5):
        msg = odrive_database(node, "0.6").get_message_by_name("Set_Axis_State")
        for m in frames:
            if (
                m.arbitration_id == msg.frame_id
                and msg.decode(m.data, decode_choices=False)["Axis_Requested_State"] == IDLE
            ):
                idle.add(node)
    assert idle == {3, 5}
    hb = CodecSet.from_dbc()["Heartbeat_FW"]
    states = [m.data[0] for m in frames if m.arbitration_id == hb.frame_id]
    assert states and states[-1] == int(NmtState.STOPPED)


# --------------------------------------------------------------------------------------------------
# over the bus: twip-sim --wheels-up in lockstep against twip bringup

TRUE_SIM = ["--drives", "odrive-0.6", "--drive-nodes", "3,5", "--drive-dirs", "1,-1"]
TRUE_SIM += ["--imu", "witmotion", "--imu-mount", "x+,y+"]


def _robot_file(path, cfg, left_direction=-1, mount="x+,y+", right_gear=1.0) -> None:
    path.write_text(
        "# twip bringup test: the simulated robot on its stand\n"
        f'[bus]\ninterface = "udp_multicast"\nchannel = "{cfg.channel}"\nport = {cfg.kwargs["port"]}\n\n'
        '[drives]\nprofile = "odrive-0.6"\n\n'
        f"[drives.right]\nnode_id = 3\ndirection = 1\ngear = {right_gear}\n\n"
        f"[drives.left]\nnode_id = 5\ndirection = {left_direction}\n\n"
        f'[imu]\nprofile = "witmotion"\nmount = "{mount}"\n'
    )


def _bringup_against_the_stand(tmp_path, **file) -> tuple[int, dict, str]:
    from conftest import bus_config

    from tools.busrun import bus_args
    from tools.procs import ProcessGroup

    cfg = bus_config("udp")
    robot = tmp_path / "robot.toml"
    _robot_file(robot, cfg, **file)
    py = sys.executable
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start(
            "sim",
            [py, "-m", "sim_bus.main", "ramp-climb", "--wheels-up", *bus_args(cfg), *TRUE_SIM]
            + ["--idle-timeout", "5", "--max-wall", "240"],
        )
        ready = pg.wait_line("sim", '{"ready"', 300.0)
        assert ready, sim.stderr
        port = json.loads(ready)["ready"]["imu_port"]
        bu = pg.start("bringup", [py, "-m", "tools.cli", "bringup", "--config", str(robot), "--imu-port", port])
        pg.wait("bringup", 200.0)
        pg.wait("sim", 20.0)
    print(f"\n$ twip bringup --config robot.toml  ({file or 'the true configuration'})\n{bu.stdout}")
    assert sim.returncode == 0, sim.stderr
    assert "fw-stopped" in sim.stderr  # the bring-up's last heartbeat said STOPPED
    return bu.returncode, bu.stdout, bu.stderr


@pytest.mark.bus
@pytest.mark.slow
def test_bringup_passes_the_true_configuration(tmp_path):
    rc, out, err = _bringup_against_the_stand(tmp_path)
    assert rc == 0, out + err
    for step in ("devices", "spin right", "spin left", "imu", "turn right", "turn left"):
        assert f"ok    {step}:" in out, out
    assert "6 of 6 checks passed" in out


@pytest.mark.bus
@pytest.mark.slow
# make test-all; make test: the true configuration and a wrong gear ratio over the bus, every check in process above
@pytest.mark.full
def test_bringup_names_a_flipped_left_direction(tmp_path):
    rc, out, err = _bringup_against_the_stand(tmp_path, left_direction=1)
    assert rc == 1, out + err
    assert "FAIL  turn left: drives.left.direction:" in out and "set drives.left.direction = -1 (now 1)" in out
    assert "5 of 6 checks passed" in out  # the spin cannot see it: torque and position flip together


@pytest.mark.bus
@pytest.mark.slow
# make test-all; make test: the true configuration and a wrong gear ratio over the bus, every check in process above
@pytest.mark.full
def test_bringup_names_a_negated_imu_pitch(tmp_path):
    rc, out, err = _bringup_against_the_stand(tmp_path, mount="x-,y-")
    assert rc == 1, out + err
    assert "FAIL  imu: imu.mount: the pitch fell" in out and 'set imu.mount = "x+,y+" (now "x-,y-")' in out
    assert "5 of 6 checks passed" in out


@pytest.mark.bus
@pytest.mark.slow
def test_bringup_names_a_wrong_gear_ratio(tmp_path):
    rc, out, err = _bringup_against_the_stand(tmp_path, right_gear=2.0)
    assert rc == 1, out + err
    assert "FAIL  spin right: drives.right.gear:" in out and "set drives.right.gear = 1" in out, out


@pytest.mark.bus
@pytest.mark.slow
def test_bringup_refuses_while_a_firmware_runs(tmp_path):
    """A Heartbeat_FW on the bus: exit 2 before anything is sent."""
    from conftest import bus_config

    from hal.bus import open_bus
    from hal.codec import CodecSet
    from hal.protocol import NmtState
    from tools.procs import ProcessGroup

    cfg = bus_config("udp")
    robot = tmp_path / "robot.toml"
    _robot_file(robot, cfg)
    hb = CodecSet.from_dbc()["Heartbeat_FW"]
    stop = threading.Event()

    def firmware():
        with open_bus(cfg) as bus:
            n = 0
            while not stop.is_set():
                n += 1
                bus.send(hb.encode(int(NmtState.OPERATIONAL), n & 0xFFFF))
                time.sleep(0.1)

    th = threading.Thread(target=firmware, daemon=True)
    th.start()
    try:
        with ProcessGroup(grace_s=2.0) as pg:
            bu = pg.start("bringup", [sys.executable, "-m", "tools.cli", "bringup", "--config", str(robot)])
            pg.wait("bringup", 60.0)
    finally:
        stop.set()
        th.join(2.0)
    assert bu.returncode == 2, bu.stdout + bu.stderr
    assert "Heartbeat_FW heard" in bu.stderr, bu.stderr


# --------------------------------------------------------------------------------------------------
# the AK model (cubemars-mit): the reply's velocity against its position's rate


def _cubemars_file(path, cfg, model: str) -> None:
    path.write_text(
        "# twip bringup test: the simulated robot on its stand, CubeMars AK motors and the twip IMU\n"
        f'[bus]\ninterface = "udp_multicast"\nchannel = "{cfg.channel}"\nport = {cfg.kwargs["port"]}\n\n'
        f'[drives]\nprofile = "cubemars-mit"\nmodel = "{model}"\n\n'
        "[drives.right]\nnode_id = 6\ndirection = 1\n\n[drives.left]\nnode_id = 7\ndirection = -1\n"
    )


def _cubemars_bringup(tmp_path, file_model: str, motor_model: str) -> tuple[int, str, str]:
    """twip bringup with a file naming ``file_model`` against twip-sim --wheels-up emulating
    ``motor_model`` (the robot's true motors)."""
    from conftest import bus_config

    from tools.busrun import bus_args
    from tools.procs import ProcessGroup

    cfg = bus_config("udp")
    robot = tmp_path / "robot.toml"
    _cubemars_file(robot, cfg, file_model)
    py = sys.executable
    true_sim = ["--drives", "cubemars-mit", "--drive-nodes", "6,7", "--drive-dirs", "1,-1"]
    true_sim += ["--drive-model", motor_model]
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start(
            "sim",
            [py, "-m", "sim_bus.main", "ramp-climb", "--wheels-up", *bus_args(cfg), *true_sim]
            + ["--idle-timeout", "5", "--max-wall", "240"],
        )
        assert pg.wait_line("sim", '{"ready"', 300.0), sim.stderr
        bu = pg.start("bringup", [py, "-m", "tools.cli", "bringup", "--config", str(robot), "--yes"])
        pg.wait("bringup", 200.0)
        pg.wait("sim", 20.0)
    print(f"\n$ twip bringup --config robot.toml  (file {file_model}, motors {motor_model})\n{bu.stdout}")
    assert sim.returncode == 0, sim.stderr
    return bu.returncode, bu.stdout, bu.stderr


def test_model_check_names_the_model_from_the_velocity_and_the_torque_scale():
    """A file naming AK60-6 (V +-45, T +-15) on AK80-9 motors (V +-50, T +-18): the reply's velocity
    reads 45/50 = 0.90 of its position's rate (P +-12.5 both) and the motor applies 18/15 = 1.2 of
    each torque; AK10-9 and AK70-10 have V +-50 too, the torque scale tells AK80-9 from them."""
    from hal.drives import drive_configs

    six = drive_configs("cubemars-mit", model="AK60-6")[0]
    ts = [i * DT for i in range(200)]
    a = 0.5 / 0.018
    ps = [0.5 * a * t * t for t in ts]
    assert B.velocity_ratio(ts, ps, [0.9 * a * t for t in ts]) == pytest.approx(0.9)
    assert B.velocity_ratio(ts, ps, [a * (t - 0.005) for t in ts]) == pytest.approx(1.0)  # a lag reads 1
    c = B.model_check("spin right", "right", six, 0.9, 1.2, {})
    assert c.key == "drives.model" and c.value == "AK80-9" and c.now == "AK60-6", c.line()
    assert c.message.startswith(
        "drive R: the reply's velocity is 0.90 of the position's rate: the motor's V range is not AK60-6's "
        "+-45 rad/s (AK80-9's +-50 would give 1.00"
    ), c.message
    assert B.model_check("spin right", "right", six, 1.0, 1.0, {}) is None
    # the spin check runs it for a cubemars-mit drive: under 1.2x the torque, velocities at 0.9
    spin = _samples(1.2 * a, 0.0, 0.4)
    coast = _samples(0.0, 0.4, 0.6, v0=1.2 * a * 0.4, p0=spin[1][-1])
    vel = (spin[0], spin[1], [0.9 * 1.2 * a * t for t in spin[0]])
    c = B.spin_check("right", six, 0.5, 0.018, spin, coast, vel)
    assert not c.ok and c.value == "AK80-9" and c.data["velocity_ratio"] == pytest.approx(0.9), c.line()
    assert B.spin_check("right", six, 0.5, 0.018, spin, coast, (spin[0], spin[1], [1.2 * a * t for t in spin[0]])).ok


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.parametrize("file_model", ["AK80-9", "AK60-6"])
def test_bringup_names_a_wrong_ak_model(tmp_path, file_model):
    """The simulator's motors are AK80-9s. A file that says so passes; one that says AK60-6 fails the
    right wheel's spin on drives.model (the reply's velocity 0.90 of its position's rate) and
    names AK80-9. The torque scale alone (1.2) is within the spin's band: it cannot tell."""
    rc, out, err = _cubemars_bringup(tmp_path, file_model, "AK80-9")
    if file_model == "AK80-9":
        assert "ok    spin right:" in out and "ok    spin left:" in out, out + err
        return
    assert rc == 1, out + err
    assert (
        "FAIL  spin right: drives.model: drive R: the reply's velocity is 0.90 of the position's rate: the "
        "motor's V range is not AK60-6's +-45 rad/s (AK80-9's +-50 would give 1.00" in out
    ), out
    assert 'set drives.model = "AK80-9" (now "AK60-6")' in out and "FAIL  spin left: drives.model:" in out, out
