"""The drives as a crash or another tool leaves them, at the firmware's start-up: the emulated
drives start in a state (``twip-sim --drive-start``) and the bus record shows what twip-fw does to
them, frame by frame, over udp_multicast.

* A firmware killed while balancing left both ODrives in CLOSED_LOOP_CONTROL (their watchdog off,
  ODrive's default), holding a torque; twip-fw starts and waits for an IMU that does not come for
  its 5 s device timeout: each axis gets Set_Axis_State IDLE within two heartbeat periods of the
  firmware's first frame (so of the first heartbeat it can see), and from its first IDLE heartbeat
  on, no heartbeat shows closed loop and no Get_Torques a torque (the emulated drive's own status
  frames), to the end of the wait.
* odrivetool (or a velocity-mode program) left both axes in VELOCITY_CONTROL + CLOSED_LOOP: the
  firmware goes through IDLE (a heartbeat shows it) and sets TORQUE_CONTROL before its first
  Set_Input_Torque, and balances.
* CubeMars motors left in motor mode with a torque latched: zero torque, then the exit frame,
  during the device wait.
"""

from __future__ import annotations

import sys
from pathlib import Path

import can
import pytest
from conftest import bus_config

from hal.cubemars import EXIT_FRAME, is_special, master_id_for
from hal.dbc import load_database
from hal.drives import drive_configs, profile_args
from hal.odrive import CLOSED_LOOP, IDLE, TORQUE_CONTROL, odrive_database
from sim_bus.scenarios import build
from tools.buslog import BusLogger
from tools.busrun import bus_args, scenario_args
from tools.procs import ProcessGroup

pytestmark = [pytest.mark.bus]

DRIVES_06 = drive_configs("odrive-0.6", directions="1,-1", gears="2,2")
HB_PERIOD_S = 0.1  # the emulated ODrive's heartbeat_rate_ms (ODrive's default 100 ms)
MODE_ENDPOINT = 382  # an endpoint ID for the test (a real one comes from the firmware's flat_endpoints.json)
PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


def _record(tmp_path, drives, sim_extra, fw_extra, wait_s):
    """Run twip-sim and twip-fw (lockstep, udp_multicast) with a recorder; the frames recorded."""
    sc = build("ramp-climb")
    cfg = bus_config("udp")
    prof = profile_args(drives)
    with BusLogger(cfg, tmp_path) as logger:
        with ProcessGroup(grace_s=2.0) as pg:
            pg.start(
                "sim",
                [PY, "-m", "sim_bus.main", *scenario_args(sc), *bus_args(cfg), *prof, *sim_extra]
                + ["--idle-timeout", "20", "--max-wall", "60"],
            )
            # the device wait's timeout counts from twip-fw's start: a simulator still importing
            # on a loaded machine would be a missing device, so twip-fw starts once it is on the bus
            assert pg.wait_line("sim", '{"ready"', 120.0), "twip-sim did not start"
            fw = pg.start(
                "fw", [PY, "-m", "firmware_py.main", *bus_args(cfg), *prof, "--bitrate", "1000000", *fw_extra]
            )
            pg.wait("fw", timeout=wait_s)
            rc = fw.returncode
            err = fw.stderr
    with can.LogReader(str(logger.paths["candump"])) as reader:
        frames = list(reader)
    return rc, frames, err


def _odrive_frames(drives):
    """Per node: its heartbeat, Set_Axis_State, Set_Controller_Mode, Set_Input_Torque and
    Get_Torques messages (cantools), for decoding the record."""
    out = {}
    for c in drives:
        db = odrive_database(c.node_id, "0.6")
        out[c.node_id] = {
            m: db.get_message_by_name(m)
            for m in ("Heartbeat", "Set_Axis_State", "Set_Controller_Mode", "Set_Input_Torque", "Get_Torques", "TxSdo")
        }
    return out


def _events(frames, msgs):
    """[(t, name, decoded)] of one node's frames, in record order."""
    by_id = {m.frame_id: (n, m) for n, m in msgs.items()}
    out = []
    for f in frames:
        hit = by_id.get(f.arbitration_id)
        if hit is not None:
            name, m = hit
            out.append((f.timestamp, name, m.decode(bytes(f.data), decode_choices=False)))
    return out


def test_drives_left_armed_by_a_killed_firmware_are_idled_during_the_device_wait(tmp_path):
    rc, frames, err = _record(
        tmp_path,
        DRIVES_06,
        [
            "--drive-start",
            "armed",
            "--drive-start-torque",
            "3.0",
            "--odrive-no-watchdog",
            "--fault",
            "silence:node=IMU",
        ],
        ["--device-timeout", "5"],
        wait_s=60,
    )
    assert rc == 1 and "no heartbeat from IMU within" in err, err  # no IMU within the device timeout
    hb_fw = load_database().get_message_by_name("Heartbeat_FW")
    t_fw = [f.timestamp for f in frames if f.arbitration_id == hb_fw.frame_id]
    t_start, t_stop = min(t_fw), max(t_fw)  # the firmware on the bus: its first and last heartbeat
    for node, msgs in _odrive_frames(DRIVES_06).items():
        ev = _events(frames, msgs)
        hbs = [(t, d["Axis_State"]) for t, n, d in ev if n == "Heartbeat"]
        assert hbs and hbs[0][1] == CLOSED_LOOP, hbs[:3]  # as the crash left it
        assert all(st == CLOSED_LOOP for t, st in hbs if t < t_start), hbs[:5]  # armed until the firmware came
        idles = [t for t, n, d in ev if n == "Set_Axis_State" and d["Axis_Requested_State"] == IDLE]
        assert idles, f"node {node}: no Set_Axis_State IDLE in the record"
        # the heartbeat that made the firmware send it: the last one before (the firmware reads the
        # bus from its start, so one sent just before its own first frame may be the one it saw)
        t_hb = max(t for t, _s in hbs if t <= idles[0])
        print(
            f"\nnode {node}: first IDLE {idles[0] - t_start:.4f} s after the firmware's first frame, "
            f"{idles[0] - t_hb:.4f} s after the heartbeat before it"
        )
        # within two heartbeat periods of the first heartbeat the firmware can see (one comes every
        # period from its start on), and as soon as it has seen one
        assert -0.01 <= idles[0] - t_start <= 2 * HB_PERIOD_S, (idles[0] - t_start, hbs[:3])
        assert idles[0] - t_hb <= HB_PERIOD_S, (idles[0], t_hb)
        # nothing but IDLE requests to the axis (no arming: the devices never all appeared)
        assert not [n for t, n, d in ev if n in ("Set_Controller_Mode", "Set_Input_Torque")]
        assert not [d for t, n, d in ev if n == "Set_Axis_State" and d["Axis_Requested_State"] != IDLE]
        t_idle = next(t for t, s in hbs if s == IDLE)
        after = [s for t, s in hbs if t >= t_idle]
        assert all(s == IDLE for s in after), after
        # the whole wait is covered: heartbeats up to the firmware's last (STOPPED) one
        assert hbs[-1][0] >= t_stop - 2 * HB_PERIOD_S and t_stop - t_idle > 2.0, (hbs[-1][0], t_stop, t_idle)
        # the emulated drive's own torque report: the held 3 N m (1.5 N m motor side), then none
        tq = [(t, d["Torque_Estimate"]) for t, n, d in ev if n == "Get_Torques"]
        assert tq and abs(tq[0][1]) > 1.0, tq[:3]
        assert all(v == 0.0 for t, v in tq if t > t_idle), [x for x in tq if x[0] > t_idle][:3]


def test_drives_left_in_velocity_control_go_through_idle_to_torque_control(tmp_path):
    """With the control mode read back (0.6's RxSdo/TxSdo, the endpoint given to both programs)."""
    drives = drive_configs("odrive-0.6", directions="1,-1", gears="2,2", mode_endpoint=MODE_ENDPOINT)
    rc, frames, err = _record(tmp_path, drives, ["--drive-start", "velocity"], ["--ticks", "600"], wait_s=120)
    assert rc == 0, err
    for node, msgs in _odrive_frames(drives).items():
        ev = _events(frames, msgs)
        first_torque = next(i for i, (t, n, d) in enumerate(ev) if n == "Set_Input_Torque")
        before = ev[:first_torque]
        idle_sent = [
            i for i, (t, n, d) in enumerate(before) if n == "Set_Axis_State" and d["Axis_Requested_State"] == IDLE
        ]
        idle_seen = [i for i, (t, n, d) in enumerate(before) if n == "Heartbeat" and d["Axis_State"] == IDLE]
        modes = [i for i, (t, n, d) in enumerate(before) if n == "Set_Controller_Mode"]
        closed = [
            i
            for i, (t, n, d) in enumerate(before)
            if n == "Set_Axis_State" and d["Axis_Requested_State"] == CLOSED_LOOP
        ]
        print(f"\nnode {node}: IDLE sent at {idle_sent[:1]}, seen {idle_seen[:1]}, mode {modes}, closed {closed}")
        assert idle_sent and idle_seen and modes and closed, [(n, d) for t, n, d in before[:12]]
        assert idle_sent[0] < idle_seen[0] < modes[0] < closed[0] < first_torque
        assert before[modes[0]][2]["Control_Mode"] == TORQUE_CONTROL
        # the mode read back between Set_Controller_Mode and the closed loop: TORQUE_CONTROL
        answers = [i for i, (t, n, d) in enumerate(before) if n == "TxSdo" and d["Endpoint_ID"] == MODE_ENDPOINT]
        assert answers and modes[0] < answers[0] < closed[0], answers
        assert before[answers[0]][2]["Value"] & 0xFF == TORQUE_CONTROL
    # and then it balances: the firmware's status says so
    fw = load_database().get_message_by_name("FwStatus")
    states = [fw.decode(bytes(f.data))["FwStatus_State"] for f in frames if f.arbitration_id == fw.frame_id]
    assert "BALANCING" in [str(s) for s in states], states[-3:]


def test_a_feedback_slower_than_the_loop_is_refused_before_arming(tmp_path):
    """The encoder estimates every 100 ms (the drives' setting), the loop at 500 Hz: twip-fw refuses
    to arm, naming both numbers and the key, and the axes never leave IDLE."""
    rc, frames, err = _record(tmp_path, DRIVES_06, ["--odrive-encoder-ms", "100"], ["--ticks", "400"], wait_s=120)
    assert rc == 1, err
    line = next((x for x in err.splitlines() if "refused to arm" in x), "")
    print(f"\n{line}")
    assert "sends its feedback every 100 ms (50 ticks)" in line and "500 Hz loop needs it every tick (2 ms)" in line
    assert "drives.encoder_rate_ms = 2" in line and "encoder_msg_rate_ms = 2" in line, line
    for msgs in _odrive_frames(DRIVES_06).values():
        ev = _events(frames, msgs)
        asked = {d["Axis_Requested_State"] for t, n, d in ev if n == "Set_Axis_State"}
        assert asked == {IDLE} and not [n for t, n, d in ev if n in ("Set_Controller_Mode", "Set_Input_Torque")]
    fw = load_database().get_message_by_name("FwStatus")
    last = [fw.decode(bytes(f.data)) for f in frames if f.arbitration_id == fw.frame_id][-1]
    assert str(last["FwStatus_State"]) == "FAULT" and str(last["FwStatus_Fault"]) == "BAD_CONFIG", last


def test_cubemars_motors_left_on_get_zero_torque_then_the_exit_frame(tmp_path):
    drives = drive_configs("cubemars-mit", model="AK80-9")
    rc, frames, err = _record(
        tmp_path,
        drives,
        ["--drive-start", "armed", "--drive-start-torque", "2.0", "--fault", "silence:node=IMU"],
        ["--device-timeout", "2"],
        wait_s=60,
    )
    assert rc == 1 and "no heartbeat from IMU within" in err, err
    for c in drives:
        sent = [bytes(f.data) for f in frames if f.arbitration_id == c.node_id]
        assert sent, f"motor {c.node_id}: nothing sent to it"
        assert not is_special(sent[0]) and sent[1] == EXIT_FRAME, sent[:3]  # zero torque, then exit
        # the exit frame as the probe for the rest of the wait (the motor kept off), then the run's
        # last frames (zero torque, exit: loop.shutdown_commands)
        assert all(s == EXIT_FRAME for s in sent[1:-2]), {s.hex() for s in sent[1:-2]}
        assert not is_special(sent[-2]) and sent[-1] == EXIT_FRAME and len(sent) >= 6, len(sent)
        # it answered (its sign of life: the firmware missed only the IMU, the assert above)
        assert [f for f in frames if f.arbitration_id == master_id_for(c.node_id)]


def test_the_robot_files_sim_table_sets_the_drives_start(tmp_path):
    """[sim] drive_start (and drive_start_torque_nm) give the emulated drives' start state, checked
    as every key is: a wrong value names the choices, a twip drive (no state of its own) refuses it."""
    from hal.robotfile import RobotFileError, load
    from sim_bus.config import drive_start

    base = (ROOT / "examples" / "table2-odrive-0.6.toml").read_text()
    path = tmp_path / "robot.toml"
    path.write_text(base + '\n[sim]\ndrive_start = "armed"\ndrive_start_torque_nm = 2.5\n')
    assert drive_start(load(path)) == {"start": "armed", "start_torque_nm": 2.5}
    path.write_text(base + '\n[sim]\ndrive_start = "armd"\n')
    with pytest.raises(RobotFileError, match=r"sim.drive_start: must be one of .*\(did you mean 'armed'\?\)"):
        drive_start(load(path))
    path.write_text(base + '\n[sim]\ndrive_start = "velocity"\ndrive_start_torque_nm = 1\n')
    with pytest.raises(RobotFileError, match='sim.drive_start_torque_nm: only with drive_start = "armed"'):
        drive_start(load(path))
    path.write_text((ROOT / "examples" / "table2-twip.toml").read_text() + '\n[sim]\ndrive_start = "armed"\n')
    with pytest.raises(RobotFileError, match="sim.drive_start: only for drives with a state of their own"):
        drive_start(load(path))
