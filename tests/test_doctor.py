"""``twip doctor`` (tools/doctor.py): listen to a robot file's bus and judge what is heard.

The bus cases run twip-sim (lockstep) and twip-fw over udp_multicast on loopback, a fresh group and
port per test, and the doctor in this process for 2 s while they run: all present, a drive silenced,
a drive in error (the simulator's ``drive-error`` fault), an ODrive's encoder estimates at the wrong
rate. The others feed the doctor fake buses (bus state, error frames), canned ``ip -json`` output,
a pseudo-terminal (a serial IMU) and bad robot files."""

from __future__ import annotations

import json
import re
import sys
import threading
import time
import uuid

import can
import pytest
from conftest import bus_config, run_twip

from hal.bus import open_bus
from hal.dbc import load_database
from hal.drives import profile_args
from hal.robotfile import load
from tools import doctor as D
from tools.busrun import bus_args
from tools.procs import ProcessGroup

PY = sys.executable
LISTEN_S = 2.0
SYNC = load_database().get_message_by_name("Sync")

ODRIVE = """
[drives]
profile = "odrive-0.5"
encoder_rate_ms = 2
heartbeat_rate_ms = 100
[drives.right]
node_id = 3
[drives.left]
node_id = 5
direction = -1
"""


def robot_file(tmp_path, cfg, extra: str = "", name: str = "robot.toml"):
    """A robot file on ``cfg``'s udp_multicast group and port (TOML written here), loaded."""
    text = f'[bus]\ninterface = "udp_multicast"\nchannel = "{cfg.channel}"\nport = {cfg.kwargs["port"]}\n' + extra
    path = tmp_path / name
    path.write_text(text)
    return path, load(path)


def wait_ticks(cfg, min_tick: int, timeout_s: float = 300.0, procs=()) -> None:
    """Until a Sync with Tick >= ``min_tick`` is on the bus (the firmware is ticking)."""
    with open_bus(cfg) as bus:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            for p in procs:
                if not p.running():
                    pytest.fail(f"{p.name} ended (exit code {p.returncode}): {p.stderr[-800:]}")
            m = bus.recv(1.0)
            if m is not None and m.arbitration_id == SYNC.frame_id:
                if SYNC.decode(m.data)["Sync_Tick"] >= min_tick:
                    return
    pytest.fail(f"no Sync tick {min_tick} within {timeout_s:g} s")


def doctor_over_bus(tmp_path, capsys, extra="", sim_extra=(), min_tick=500, scenario="ramp-standstill"):
    """twip-sim and twip-fw for the robot file, then ``twip doctor --json`` for LISTEN_S seconds:
    (exit code, report). ``min_tick`` None: no wait for the firmware's ticks (it may never tick)."""
    cfg = bus_config("udp")
    path, rf = robot_file(tmp_path, cfg, extra)
    prof = profile_args(rf.drives)
    opts = []
    for key, flag in (("encoder_rate_ms", "--odrive-encoder-ms"), ("heartbeat_rate_ms", "--odrive-heartbeat-ms")):
        if key in rf.drive_options:
            opts += [flag, f"{rf.drive_options[key]:g}"]
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start(
            "sim",
            [PY, "-m", "sim_bus.main", scenario, *bus_args(cfg), *prof, *opts, *sim_extra]
            + ["--idle-timeout", "30", "--max-wall", "200"],
        )
        assert pg.wait_line("sim", '{"ready"', 300), sim.stderr
        fw = pg.start(
            "fw",
            [PY, "-m", "firmware_py.main", "--ticks", "100000", *bus_args(cfg), *prof]
            + (["--bitrate", "1000000"] if prof else []),
        )
        if min_tick is None:
            time.sleep(1.0)
        else:
            wait_ticks(cfg, min_tick, procs=[sim, fw])
        capsys.readouterr()
        rc, out = run_twip(["doctor", "--config", str(path), "--listen", f"{LISTEN_S:g}", "--json"], capsys)
    rep = json.loads(out)
    print(f"\n--- twip doctor (exit {rc}) ---\n" + D.format_text(rep))
    return rc, rep


def dev(rep, name):
    return next(d for d in rep["devices"] if d["name"] == name)


def rows(d):
    return {r["name"]: r for r in d["messages"]}


def wall_rate(problem: str) -> bool:
    """A rate measured on the wall clock (heartbeats): a loaded test machine stretches it, so the
    tests do not count it (the doctor's rates per Sync tick are the ones asserted)."""
    return "wrong rate" in problem and "(wall time)" in problem


def significant(problems) -> list:
    return [p for p in problems if not wall_rate(p)]


def healthy(d) -> bool:
    """Healthy, or wrong only in a wall-clock rate."""
    return d["verdict"] == "healthy" or all(wall_rate(p) for p in d.get("problems", ["?"]))


# --------------------------------------------------------------------------------------------------
# over the bus, with twip-sim and twip-fw


@pytest.mark.bus
@pytest.mark.slow
def test_all_present_and_at_their_rates(tmp_path, capsys):
    rc, rep = doctor_over_bus(tmp_path, capsys)
    assert not significant(rep["problems"]), rep["problems"]
    assert rc == rep["exit"] == (1 if rep["problems"] else 0)
    assert rep["sync"]["period_us"] == 2000 and rep["simulator"]
    for name in ("DRV_R", "DRV_L", "IMU"):
        d = dev(rep, name)
        assert d["expected"] and healthy(d), d
        for r in d["messages"]:
            if r["clock"] == "wall":
                assert r["rate_hz"] > 3.0, r  # heard, periodically (its rate is the machine's)
                continue
            assert r["verdict"] == "ok", r
            assert abs(r["rate_hz"] / r["expected_hz"] - 1.0) <= D.TOLERANCE, r
    r = rows(dev(rep, "DRV_L"))
    assert r["MotorFb_L"]["clock"] == "bus" and abs(r["MotorFb_L"]["rate_hz"] - 500.0) < 25.0
    assert r["MotorStatus_L"]["expected_hz"] == pytest.approx(100.0)
    assert r["Heartbeat_DRV_L"]["clock"] == "wall"
    assert dev(rep, "FW")["state"]["firmware"] == "BALANCING"


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.full  # make test-all (make test: all present, an ODrive in error, a wrong rate over the bus)
def test_a_silent_drive_is_named(tmp_path, capsys):
    """DRV_L silenced from the start: the firmware waits for its heartbeat (no Sync ever), the doctor
    names DRV_L and says the answers to Sync are not expected without the firmware."""
    rc, rep = doctor_over_bus(tmp_path, capsys, sim_extra=["--fault", "silence:node=DRV_L"], min_tick=None)
    assert rc == 1 and rep["sync"] is None
    assert any(p.startswith("DRV_L: missing") for p in rep["problems"]), rep["problems"]
    assert all(p.startswith("DRV_L") for p in significant(rep["problems"])), rep["problems"]
    r = rows(dev(rep, "DRV_R"))
    assert healthy(dev(rep, "DRV_R"))
    assert r["MotorFb_R"]["verdict"].startswith("not expected without the firmware"), r["MotorFb_R"]


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.full  # make test-all (make test: all present, an ODrive in error, a wrong rate over the bus)
def test_a_twip_drive_in_error_is_named_by_its_dbc_fault_bit(tmp_path, capsys):
    rc, rep = doctor_over_bus(tmp_path, capsys, sim_extra=["--fault", "drive-error:side=L,at=0.5"], min_tick=600)
    assert rc == 1
    drv = [p for p in rep["problems"] if p.startswith("DRV_L: in error")]
    assert any("MotorStatus_L_Faults" in p and "encoder error" in p for p in drv), rep["problems"]
    assert any("MotorFb_L_State FAULT" in p for p in drv), rep["problems"]
    assert healthy(dev(rep, "DRV_R"))
    assert any(p.startswith("FW: in error: FwStatus_State FAULT") for p in rep["problems"])


@pytest.mark.bus
@pytest.mark.slow
def test_an_odrive_in_error_is_named_by_its_axis_error(tmp_path, capsys):
    rc, rep = doctor_over_bus(tmp_path, capsys, ODRIVE, ["--fault", "drive-error:side=L,at=0.5"], min_tick=600)
    assert rc == 1
    assert any(p.startswith("ODrive node 5: in error: Axis_Error") and "ENCODER_FAILED" in p for p in rep["problems"])
    assert not any(p.startswith("ODrive node 3") for p in rep["problems"]), rep["problems"]
    assert dev(rep, "ODrive node 5")["state"]["axis_state"] == "IDLE"


@pytest.mark.bus
@pytest.mark.slow
def test_an_odrive_encoder_rate_that_disagrees_with_the_file(tmp_path, capsys):
    """The file expects encoder_rate_ms 2 (500 Hz), the emulated axes send every 10 ms of sim time."""
    rc, rep = doctor_over_bus(tmp_path, capsys, ODRIVE, ["--odrive-encoder-ms", "10"])
    assert rc == 1
    # a listener that lost frames (its receive buffer overflowed: a loaded machine) widens the low
    # side of every rate by twice the lost fraction and says so; a fifth of the rate may then pass
    lost = [n for n in rep["bus"]["notes"] if n.startswith("this listener lost")]
    for node in (3, 5):
        p = [p for p in rep["problems"] if p.startswith(f"ODrive node {node}: wrong rate")]
        if not p and lost:
            print(f"ODrive node {node}: not judged, {lost[0]}")
            continue
        assert len(p) == 1 and f"ODrive{node}.Get_Encoder_Estimates" in p[0], (rep["problems"], rep["bus"]["notes"])
        measured = float(re.search(r"Get_Encoder_Estimates ([0-9.]+) Hz", p[0]).group(1))
        assert 90.0 <= measured <= 110.0 and "expected 500.0 Hz (encoder_rate_ms 2)" in p[0], p
    assert healthy(dev(rep, "IMU"))


# --------------------------------------------------------------------------------------------------
# the bus itself, with fake buses


class FakeBus:
    """recv() hands out ``frames`` once, then nothing; ``state`` as given."""

    def __init__(self, state=can.BusState.ACTIVE, frames=()):
        self.state = state
        self.frames = list(frames)
        self.channel_info = "fake"

    def recv(self, timeout=None):
        if self.frames:
            return self.frames.pop(0)
        if timeout:
            time.sleep(min(timeout, 0.01))
        return None

    def shutdown(self):
        pass


@pytest.fixture
def rf_virtual(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(f'[bus]\ninterface = "virtual"\nchannel = "doctor-{uuid.uuid4().hex}"\n')
    return load(path)


@pytest.mark.parametrize(
    "state, word",
    [
        (can.BusState.ERROR, "ERROR (bus-off)"),
        (can.BusState.PASSIVE, "PASSIVE (error passive)"),
        (can.BusState.ACTIVE, None),
    ],
)
def test_bus_state_is_checked(state, word, rf_virtual):
    if word is not None:
        rep = D.diagnose(rf_virtual, 0.1, bus=FakeBus(state))
        assert rep["exit"] == 1 and rep["problems"][0].startswith("bus: bus in error: python-can reports bus state")


def test_error_frames_are_a_bus_problem(rf_virtual):
    busoff = can.Message(arbitration_id=0x040, is_extended_id=False, is_error_frame=True, dlc=8, data=bytes(8))
    passive = can.Message(
        arbitration_id=0x004, is_extended_id=False, is_error_frame=True, dlc=8, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0])
    )
    rep = D.diagnose(rf_virtual, 0.2, bus=FakeBus(frames=[busoff, passive, passive]))
    bus = [p for p in rep["problems"] if p.startswith("bus:")]
    assert len(bus) == 1 and "3 error frames" in bus[0] and "BUSOFF x1" in bus[0] and "CRTL(TX_PASSIVE) x2" in bus[0]


def test_unknown_ids_are_listed(rf_virtual):
    frames = [can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)) for _ in range(5)]
    frames.append(can.Message(arbitration_id=0x18FF0001, is_extended_id=True, data=bytes(4)))
    rep = D.diagnose(rf_virtual, 0.2, bus=FakeBus(frames=frames))
    unk = {(u["id"], u["extended"]): u for u in rep["unknown"]}
    assert unk[(0x123, False)]["count"] == 5 and unk[(0x18FF0001, True)]["lengths"] == [4]
    assert "unknown 0x123: 5 frames" in D.format_text(rep)
    # nothing of the robot's devices was heard: each is missing, by name
    names = {p.split(":")[0] for p in rep["problems"] if ": missing" in p}
    assert names == {"DRV_R", "DRV_L", "IMU"}


# --------------------------------------------------------------------------------------------------
# a serial IMU on a pseudo-terminal


def _feed_pty(pty, rate_hz: float, stop: threading.Event):
    from sim_bus.serial_imu import BodyTruth, WitMotionEncoder

    enc = WitMotionEncoder()
    truth = BodyTruth()
    buf = bytearray(256)
    t = time.monotonic()
    while not stop.is_set():
        n = enc.encode(truth, buf)
        pty.write(buf, n)
        t += 1.0 / rate_hz
        time.sleep(max(0.0, t - time.monotonic()))


@pytest.mark.parametrize("sent_hz, ok", [(100.0, True), (25.0, False)])
def test_a_serial_imu_is_read_and_its_sample_rate_checked(tmp_path, sent_hz, ok):
    from sim_bus.serial_imu import PtyPort

    with PtyPort() as pty:
        path = tmp_path / "robot.toml"
        path.write_text(
            f'[bus]\ninterface = "virtual"\nchannel = "doctor-{uuid.uuid4().hex}"\n'
            f'[imu]\nprofile = "witmotion"\nport = "{pty.slave_path}"\nbaud = 115200\nrate_hz = 100\n'
        )
        rf = load(path)
        stop = threading.Event()
        th = threading.Thread(target=_feed_pty, args=(pty, sent_hz, stop), daemon=True)
        th.start()
        try:
            rep = D.diagnose(rf, 1.5)
        finally:
            stop.set()
            th.join(2.0)
    imu = dev(rep, "IMU (witmotion)")
    r = imu["messages"][0]
    print(D.format_text(rep))
    assert imu["status"] == "present" and r["clock"] == "wall"
    # the feeder catches up after a stall (its samples are due on its own schedule), so the count over
    # the window is the rate sent; the bound is the doctor's own tolerance, which its verdict uses
    assert abs(r["rate_hz"] / sent_hz - 1.0) <= D.TOLERANCE, r
    wrong = [p for p in imu["problems"] if p.startswith("wrong rate: samples")]
    assert (not wrong) if ok else (len(wrong) == 1 and "expected 100.0 Hz (rate_hz 100)" in wrong[0]), imu


def test_a_serial_port_held_by_another_reader_is_not_read(tmp_path):
    """A process with the port open reads it (a running twip-fw): the doctor leaves it alone. The
    owner of a pseudo-terminal (it holds the master and writes: the simulator) is no reader."""
    import subprocess

    owner = subprocess.Popen(
        [PY, "-c", "import os, time; m, s = os.openpty(); print(os.ttyname(s), flush=True); time.sleep(30)"],
        stdout=subprocess.PIPE,
        text=True,
    )
    reader = None
    try:
        path = owner.stdout.readline().strip()
        assert D.port_holders(path) == []
        reader = subprocess.Popen([PY, "-c", f"import time; f = open({path!r}, 'rb'); time.sleep(30)"])
        for _ in range(100):
            if D.port_holders(path):
                break
            time.sleep(0.05)
        assert [p for p, _ in D.port_holders(path)] == [reader.pid]
        rf_path = tmp_path / "robot.toml"
        rf_path.write_text(
            f'[bus]\ninterface = "virtual"\nchannel = "doctor-{uuid.uuid4().hex}"\n'
            f'[imu]\nprofile = "bno08x-rvc"\nport = "{path}"\n'
        )
        imu = dev(D.diagnose(load(rf_path), 0.1), "IMU (bno08x-rvc)")
        assert imu["status"] == "unverified" and f"pid {reader.pid}" in imu["notes"][0], imu
    finally:
        for p in (reader, owner):
            if p is not None:
                p.kill()
                p.wait()


# --------------------------------------------------------------------------------------------------
# the command line


def test_a_bad_robot_file_exits_2_with_the_loaders_line(tmp_path, capsys):
    from tools import cli

    path = tmp_path / "robot.toml"
    path.write_text('[drives]\nprofile = "odrive-0.5"\n[drives.right]\nnode_id = 3\n[drives.left]\nnode_id = 99\n')
    rc = cli.main(["doctor", "--config", str(path), "--listen", "0.1"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "drives.left.node_id" in lines[0] and "99" in lines[0], err
    assert cli.main(["doctor", "--config", str(tmp_path / "none.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# the simulator's drive-error fault (sim_bus/faults.py)


def test_drive_error_fault_sets_and_clears_the_drives_error():
    from hal.cubemars import ERROR_CODES
    from hal.drives import drive_configs
    from hal.odrive import AXIS_ERROR, CLOSED_LOOP, IDLE
    from hal.protocol import DriveState
    from sim_bus.devices import MotorDriverNode
    from sim_bus.faults import FaultInjector, parse_fault
    from sim_bus.server import make_drive_nodes

    assert str(parse_fault("drive-error:side=L,bits=0x41")) == "drive-error:side=L,bits=65"
    # twip: the bit the DBC's comment calls "encoder error" (bit 4), state FAULT, no torque; cleared after
    r, left = MotorDriverNode("R"), MotorDriverNode("L")
    inj = FaultInjector(["drive-error:side=L,at=0.1,duration=0.1"], drives=(r, left))
    inj.begin_answer(0, 0.0, None)
    assert left.faults == 0
    inj.begin_answer(50, 0.1, None)
    assert left.faults == 1 << 4 and left.state == DriveState.FAULT and r.faults == 0
    assert inj.torques(1.0, 1.0, 0.1) == (1.0, 0.0)
    inj.begin_answer(150, 0.3, None)
    assert left.faults == 0 and left.state == DriveState.OFF
    assert inj.counts["drive-error:side=L,at=0.1,duration=0.1"]["errored"] == 1
    # ODrive: the axis error bit (ENCODER_FAILED by default, the 0.5 DBC's name) and IDLE
    nodes = make_drive_nodes(drive_configs("odrive-0.5"), None, 0.1, {})
    nodes[0].axis_state = CLOSED_LOOP
    FaultInjector(["drive-error:side=R"], drives=nodes).begin_answer(0, 0.0, None)
    assert nodes[0].axis_error == AXIS_ERROR["ENCODER_FAILED"] and nodes[0].axis_state == IDLE
    # CubeMars: the reply's error code
    nodes = make_drive_nodes(drive_configs("cubemars-mit", model="AK80-9"), None, 0.1, {})
    FaultInjector(["drive-error:side=L,bits=2"], drives=nodes).begin_answer(0, 0.0, None)
    assert nodes[1].ak.error_code == 2 and ERROR_CODES[2] == "over current"
    with pytest.raises(ValueError, match="1..255"):
        FaultInjector(["drive-error:side=L,bits=256"], drives=(r, left))


# --------------------------------------------------------------------------------------------------
# verdicts from synthetic frames (a clock of our own)


def _frames(rf, until_s, rate_hz=500.0, stop=None, skip=()):
    """A listener fed ``until_s`` s of a healthy twip robot with the firmware ticking at
    ``rate_hz``: Sync and the answers every tick, status every 5th, heartbeats every 0.1 s.
    ``stop``: {message name: time after which it is not sent}; ``skip``: names never sent."""
    from hal.codec import CodecSet

    cat = D.catalogue(rf)
    lis = D.Listener(cat)
    c = CodecSet.from_dbc()
    stop = stop or {}

    def send(name, t, *values):
        if name in skip or t > stop.get(name, float("inf")):
            return
        m = c[name].encode(*values)
        lis.feed(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=bytes(m.data)), t)

    n = int(until_s * rate_hz)
    for k in range(n):
        t = k / rate_hz
        send("Sync", t, k, int(1e6 / rate_hz))
        for side in "RL":
            send(f"MotorFb_{side}", t, 0, 0, 1, 0, 0.0, k & 0xFF)
        send("ImuMotion", t, 0, 0, 0, 0.0, 0.0, 0.0, k & 0xFF)
        if k % 5 == 0:
            send("ImuAccel", t, 0, 0, 0.0, 0.0, 9.81, 0.0)
            for side in "RL":
                send(f"MotorStatus_{side}", t, 0.0, 0, 24.0, 25, k & 0xFFFF)
        if k % int(rate_hz / 10) == 0:
            for node in ("DRV_R", "DRV_L", "IMU"):
                send(f"Heartbeat_{node}", t, 5, k)
    w = D.Window(0.0, until_s, lis.n_sync, 1.0 / rate_hz, False, 1.0 / rate_hz)
    return D.evaluate(cat, lis, w)


def test_silence_in_the_last_part_of_the_window(rf_virtual):
    assert _frames(rf_virtual, 2.0)["problems"] == []
    rep = _frames(rf_virtual, 2.0, stop={"Heartbeat_DRV_L": 1.0, "MotorFb_R": 1.5})
    probs = rep["problems"]
    assert any(p.startswith("DRV_L: silent: no Heartbeat_DRV_L in the last 1.0 s") for p in probs), probs
    assert any(p.startswith("DRV_R: silent: no MotorFb_R in the last 249 Sync ticks") for p in probs), probs
    assert len(probs) == 2, probs


def test_only_a_heartbeat_while_the_firmware_ticks_is_silent(rf_virtual):
    rep = _frames(rf_virtual, 1.0, skip=("MotorFb_L", "MotorStatus_L"))
    assert rep["problems"] == [
        "DRV_L: silent: only its Heartbeat_DRV_L, no MotorFb_L, MotorStatus_L although the firmware's Sync is "
        "on the bus"
    ]


def test_a_real_odrives_heartbeat_is_judged_on_the_wall_clock(tmp_path):
    """No simulator on the bus: the ODrive's heartbeat is its own clock's, both bounds apply."""
    from hal.odrive import odrive_database

    path = tmp_path / "robot.toml"
    path.write_text(f'[bus]\ninterface = "virtual"\nchannel = "doctor-{uuid.uuid4().hex}"\n' + ODRIVE)
    rf = load(path)
    cat = D.catalogue(rf)
    lis = D.Listener(cat)
    hb = {n: odrive_database(n, "0.5").get_message_by_name("Heartbeat") for n in (3, 5)}
    for i in range(200):  # 2 s: node 3 every 10 ms (its file says 100 ms), node 5 every 100 ms
        t = i * 0.01
        for n in (3, 5):
            if n == 3 or i % 10 == 0:
                data = hb[n].encode({s.name: 0 for s in hb[n].signals} | {"Axis_State": 1})
                lis.feed(can.Message(arbitration_id=hb[n].frame_id, is_extended_id=False, data=data), t)
    rep = D.evaluate(cat, lis, D.Window(0.0, 2.0, 0, None, False, 0.002))
    probs = [p for p in rep["problems"] if p.startswith("ODrive")]
    assert probs == [
        "ODrive node 3: wrong rate: ODrive3.Heartbeat 100.0 Hz (wall time), expected 10.0 Hz (heartbeat_rate_ms 100)"
    ], rep["problems"]
    assert dev(rep, "ODrive node 5")["state"]["axis_state"] == "IDLE"
    # encoder estimates on a robot without firmware: expected all the same (the drive's own clock)
    enc = rows(dev(rep, "ODrive node 5"))["ODrive5.Get_Encoder_Estimates"]
    assert enc["clock"] == "wall" and enc["verdict"] == "none"
