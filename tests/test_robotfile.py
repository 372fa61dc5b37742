"""Robot files (hal.robotfile, firmware_py.config, sim_bus.config): one file, read the same by
twip-fw and twip-sim; every mistake is one line naming the file, the key and the allowed range."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

from firmware_py.params import ControllerParams, RobotParams
from hal.robotfile import ROBOT_KEYS, RobotFileError, load
from sim_bus.plant import PlantParams
from tools.robotfile import check

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))

GOOD = """
[robot]
m_body_kg = 17.6

[controller]
mode = "ndob-pitchref"

[drives]
profile = "odrive-0.6"

[drives.right]
node_id = 3

[drives.left]
node_id = 5
direction = -1

[imu]
profile = "twip"
"""


CUBEMARS = """
[drives]
profile = "cubemars-mit"
model = "AK80-9"

[drives.right]
node_id = 6

[drives.left]
node_id = 7
direction = -1
"""


def write(tmp_path, text: str, name: str = "robot.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_the_physical_keys_are_both_sides_names():
    assert set(ROBOT_KEYS) == {f.name for f in fields(RobotParams)}
    assert set(ROBOT_KEYS) <= {f.name for f in fields(PlantParams)}
    for k in ROBOT_KEYS:  # and the same defaults: the file's robot is the seed's unless it says otherwise
        assert getattr(RobotParams(), k) == getattr(PlantParams(), k), k


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_is_read_by_both_sides(path):
    c = check(path)
    assert c.fw.controller.mode == "ndob-pitchref"
    assert c.rf.enable_edge
    # the controller's model and the simulated robot are the same robot (no [sim] in the examples)
    for k in ROBOT_KEYS:
        assert getattr(c.fw.robot, k) == pytest.approx(getattr(c.plant, k)), k
    assert c.fw.controller.torque_limit_nm == min(d.torque_limit_nm for d in c.rf.drives)


def test_table2_examples_are_the_defaults():
    c = check(ROOT / "examples" / "table2-odrive-0.6.toml")
    assert c.fw.robot == RobotParams()
    assert c.fw.controller == ControllerParams()  # the gains written in the file are the default design
    assert c.rf.drives[1].direction == -1 and c.rf.drives[0].node_id == 3


def test_values_reach_their_classes(tmp_path):
    p = write(
        tmp_path,
        GOOD
        + """
[safety]
max_missed_ticks = 7
[host]
timeout_s = 0.8
enable = "edge"
[loop]
status_every = 10
[sim]
m_body_kg = 20.0
""",
    )
    c = check(p)
    assert c.fw.safety.max_missed_ticks == 7
    assert c.fw.safety.host_timeout_s == 0.8 and c.fw.safety.enable_edge
    assert c.rf.status_every == 10
    assert c.fw.robot.m_body_kg == 17.6 and c.plant.m_body_kg == 20.0  # [sim]: what the model does not know


#: (what is wrong, the file's text, the start of the one-line error after "FILE: ")
MISTAKES = [
    ("wrong type", GOOD.replace("m_body_kg = 17.6", 'm_body_kg = "heavy"'), "robot.m_body_kg: must be a number"),
    ("out of range (physical)", GOOD.replace("m_body_kg = 17.6", "m_body_kg = -3"), "robot.m_body_kg: must be in"),
    (
        "unknown key",
        GOOD.replace("m_body_kg = 17.6", "m_bdy_kg = 17.6"),
        "robot.m_bdy_kg: unknown key (did you mean 'm_body_kg'?)",
    ),
    ("unknown table", GOOD + "\n[motors]\nx = 1\n", "motors: unknown table"),
    ("missing drive", GOOD.replace("[drives.left]\nnode_id = 5\ndirection = -1\n", ""), "drives.left: missing"),
    (
        "node ID out of range",
        GOOD.replace("node_id = 5", "node_id = 99"),
        "drives.left.node_id: must be 0..63 for odrive-0.6, got 99",
    ),
    ("node ID clash", GOOD.replace("node_id = 5", "node_id = 3"), "drives.left.node_id: 3 is drives.right's too"),
    (
        "node ID on a twip frame",
        GOOD.replace("node_id = 3", "node_id = 0"),
        "drives.right.node_id: odrive-0.6 ID 0 uses 0x010 Sync",
    ),
    ("profile typo", GOOD.replace('profile = "odrive-0.6"', 'profile = "odrive-06"'), "drives.profile: must be one of"),
    ("direction not +-1", GOOD.replace("direction = -1", "direction = 2"), "drives.left.direction: must be 1 or -1"),
    ("IMU profile typo", GOOD.replace('profile = "twip"', 'profile = "witmoton"'), "imu.profile: must be one of"),
    (
        "controller mode typo",
        GOOD.replace('mode = "ndob-pitchref"', 'mode = "ndob-pitch"'),
        "controller.mode: must be one of",
    ),
    ("safety limit out of range", GOOD + "\n[safety]\nimu_jump_rad = 5.0\n", "safety.imu_jump_rad: must be in"),
    (
        "negative gain",
        GOOD.replace('mode = "ndob-pitchref"', "kp_pitch_nm_per_rad = -5.0"),
        "controller.kp_pitch_nm_per_rad: must be in [0.0, 10000.0] N m/rad, got -5.0",
    ),
    (
        "unknown controller key",
        GOOD.replace('mode = "ndob-pitchref"', "kp_pitch = 40"),
        "controller.kp_pitch: unknown key (did you mean",
    ),
    ("host enable typo", GOOD + '\n[host]\nenable = "rising"\n', "host.enable: must be one of 'edge', 'level'"),
    (
        "torque above the drives'",
        GOOD.replace('mode = "ndob-pitchref"', "torque_limit_nm = 20.0").replace(
            "node_id = 3", "node_id = 3\ntorque_limit_nm = 10.0"
        ),
        "controller.torque_limit_nm: 20 N m exceeds the drives' torque_limit_nm 10 N m",
    ),
    ("TOML syntax", GOOD.replace("[imu]", "[imu"), "not valid TOML"),
    ("a serial key on the CAN IMU", GOOD + 'port = "/dev/ttyUSB0"\n', "imu.port: only for a serial IMU"),
    ("cubemars without a model", CUBEMARS.replace('model = "AK80-9"\n', ""), "drives.model: missing: cubemars-mit"),
    (
        "unknown model",
        CUBEMARS.replace('model = "AK80-9"', 'model = "AK60-5"'),
        "drives.model: must be one of 'AK10-9', 'AK60-6', ",
    ),
    (
        "a model on an ODrive",
        GOOD.replace('profile = "odrive-0.6"', 'profile = "odrive-0.6"\nmodel = "AK80-9"'),
        "drives.model: only for cubemars-mit drives (these are odrive-0.6): remove it",
    ),
    (
        "a model per wheel",
        CUBEMARS.replace("node_id = 7", 'node_id = 7\nmodel = "AK60-6"'),
        "drives.left.model: the model is set once, in [drives]",
    ),
    (
        "an unknown emulated model",
        CUBEMARS + '\n[sim]\ndrive_model = "AK80_9"\n',
        "sim.drive_model: must be one of",
    ),
    ("an emulated model on an ODrive", GOOD + '\n[sim]\ndrive_model = "AK80-9"\n', "sim.drive_model: only for"),
]


@pytest.mark.parametrize("what,text,error", MISTAKES, ids=[m[0] for m in MISTAKES])
def test_a_mistake_is_one_line_naming_the_key(tmp_path, what, text, error):
    p = write(tmp_path, text)
    with pytest.raises(RobotFileError) as exc:
        check(p)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: {error}"), msg


@pytest.mark.slow
@pytest.mark.parametrize("prog", ["firmware_py.main", "sim_bus.main"])
def test_both_programs_exit_2_naming_the_key(tmp_path, prog):
    p = write(tmp_path, GOOD.replace("node_id = 5", "node_id = 99"))
    argv = [sys.executable, "-m", prog, *(["ramp-climb"] if prog == "sim_bus.main" else []), "--config", str(p)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().endswith(f"{p}: drives.left.node_id: must be 0..63 for odrive-0.6, got 99"), r.stderr


def test_the_model_reaches_the_drive_configs(tmp_path):
    c = check(write(tmp_path, CUBEMARS.replace("AK80-9", "AK60-6")))
    assert [d.model for d in c.rf.drives] == ["AK60-6", "AK60-6"]
    assert [d.model for d in check(write(tmp_path, GOOD)).rf.drives] == [None, None]
    assert "(did you mean 'AK60-6'?)" in str(
        pytest.raises(RobotFileError, check, write(tmp_path, CUBEMARS.replace("AK80-9", "AK60-5"))).value
    )


#: the bad files of the drive model (what each of twip-fw, twip-sim and twip check must refuse)
MODEL_MISTAKES = [m for m in MISTAKES if m[0] in ("cubemars without a model", "unknown model", "a model on an ODrive")]


@pytest.mark.slow
@pytest.mark.parametrize("what,text,error", MODEL_MISTAKES, ids=[m[0] for m in MODEL_MISTAKES])
def test_a_bad_drive_model_is_one_line_and_exit_2_from_every_program(tmp_path, what, text, error):
    p = write(tmp_path, text)
    for name, argv in (
        ("twip-fw", ["-m", "firmware_py.main", "--config", str(p)]),
        ("twip-sim", ["-m", "sim_bus.main", "ramp-climb", "--config", str(p)]),
        ("twip check", ["-m", "tools.cli", "check", str(p)]),
    ):
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=120)
        print(f"\n{name}: exit {r.returncode}: {r.stderr.strip()}")
        assert r.returncode == 2, (name, r.stderr)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"{name}: error: {p}: {error}"), (name, r.stderr)


def test_flags_beat_the_file(tmp_path):
    from firmware_py.main import load_params, parse_args

    p = write(
        tmp_path,
        GOOD + '\n[loop]\nrealtime = true\nstatus_every = 9\n[bus]\ninterface = "socketcan"\nchannel = "can0"\n',
    )
    args, rf = parse_args(["--config", str(p), "--no-realtime", "--controller", "pid", "--interface", "udp_multicast"])
    assert args.realtime is False and args.status_every == 9
    assert args.interface == "udp_multicast"
    assert args.channel is None  # can0 is the file's socketcan channel, not a multicast group
    params, robot, safety = load_params(args, rf)
    assert params.mode == "pid" and params.rate_hz == 500.0
    args, rf = parse_args(["--config", str(p)])
    assert args.realtime is True and args.interface == "socketcan" and args.channel == "can0"


def test_a_missing_file(tmp_path):
    with pytest.raises(RobotFileError, match="no such file"):
        load(tmp_path / "nope.toml")


def test_safety_params_from_host_keep_the_key(tmp_path):
    p = write(tmp_path, GOOD + "\n[host]\ntimeout_s = 0.001\n")
    with pytest.raises(RobotFileError, match=r"host\.timeout_s: must be 0.01..60 s, got 0.001"):
        check(p)


def test_enable_edge_waits_for_the_host_to_go_low_first():
    from firmware_py import safety as S

    for edge, armed_by_level in ((False, True), (True, False)):
        sm = S.SafetyStateMachine(enable_edge=edge)
        sm.boot_done()
        sm.devices_seen()
        for _ in range(3):  # a host that kept sending Enable 1 across the firmware's restart
            sm.host(True, False, False)
        assert (sm.state == S.BALANCING) == armed_by_level
        sm.host(False, False, False)
        sm.host(True, False, False)  # the rising edge arms in both modes
        assert sm.state == S.BALANCING


def test_the_simulated_host_gives_the_edge_only_when_the_file_asks():
    from hal.dbc import load_database
    from sim_bus.devices import ScenarioNode, make_codecs
    from sim_bus.scenarios import build

    db = load_database()
    for edge, expect in ((False, [(0, 1)]), (True, [(0, 0), (1, 1)])):
        node = ScenarioNode(build("ramp-climb"), make_codecs(), enable_edge=edge)
        sent = []
        for k in range(5):  # five ticks of 2 ms: the DriveCmd cycle (20 ms) is not due again
            node.send_drive(
                lambda m, k=k, sent=sent: sent.append((k, db.decode_message("DriveCmd", m.data)["DriveCmd_Enable"])),
                k * 0.002,
            )
        assert sent == expect, (edge, sent)


@pytest.mark.slow
def test_another_robot_gets_its_own_gains_and_climbs(tmp_path):
    """The 30 kg robot of examples/heavy-30kg.toml (0.2 m wheels, 0.6 m track), with the twip drives
    so that it runs in one process: the LQR design of its file is not Table 2's, and the proposed
    controller climbs 10 deg better than PID, simulated as that robot."""
    from sim_bus.scenarios import build
    from tools import inprocess, metrics

    text = (ROOT / "examples" / "heavy-30kg.toml").read_text()
    head, _, rest = text.partition("[drives]")
    twip = (
        '[drives]\nprofile = "twip"\n[drives.right]\ntorque_limit_nm = 30.0\n[drives.left]\ntorque_limit_nm = 30.0\n\n'
    )
    c = check(write(tmp_path, head + twip + "[imu]" + rest.split("[imu]", 1)[1]))
    assert c.plant.m_body_kg == 30.0 and c.fw.robot.r_wheel_m == 0.2
    assert c.fw.controller.torque_limit_nm == 30.0 and c.plant.motor_torque_limit_nm == 30.0
    table2 = ControllerParams()
    assert c.fw.controller.kp_pitch_nm_per_rad > 1.5 * table2.kp_pitch_nm_per_rad  # designed for the heavier body
    sc = build("ramp-climb")
    out = {}
    for mode in ("pid", "ndob-pitchref"):
        rec = inprocess.run(sc, mode, params=c.fw.controller, robot=c.fw.robot, plant_params=c.plant)
        out[mode] = metrics.compute(rec, sc, c.fw.robot)
        assert not out[mode]["fell"], mode
    assert out["ndob-pitchref"]["velocity_rmse_mps"] < out["pid"]["velocity_rmse_mps"], out
    # the static pitch on the 10 deg ramp is this robot's Eq. 3 (9.60 deg), not Table 2's (10.59)
    assert out["ndob-pitchref"]["theta_eq_deg"] == pytest.approx(9.60, abs=0.01)
