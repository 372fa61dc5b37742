"""Faults over the bus (real twip-sim and twip-fw on udp_multicast, and on socketcan where vcan0 is
up; lockstep unless said), judged from the recorded log: loss tolerated, silence and a dead
simulator detected within their timeouts, the log complete and readable after a FAULT or a kill,
a subset of ``twip faults`` over vcan."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can
import pytest
from conftest import SOCKETCAN_LONG, bus_config, scenario_of, wait_balancing

from firmware_py.params import SafetyParams
from hal.dbc import load_database
from sim_bus.scenarios import build
from tools import metrics
from tools.buslog import BusLogger
from tools.busrun import bus_args, check_record, run_over_bus, scenario_args
from tools.fault_matrix import MATRIX, Case, run_case
from tools.procs import ProcessGroup

pytestmark = [pytest.mark.bus, pytest.mark.slow]
DB = load_database()
ID = {m.name: m.frame_id for m in DB.messages}


def frames(path):
    with can.LogReader(str(path)) as r:
        return list(r)


def decode(m):
    return DB.decode_message(m.arbitration_id, m.data, decode_choices=False)


# make test: the first 12 s of the climb (the run-up and 5 s of the ramp); make test-all: the whole one
@pytest.mark.parametrize("scenario", ["ramp-climb:12", pytest.param("ramp-climb", marks=pytest.mark.full)])
def test_climb_with_5_percent_feedback_loss_does_not_fault(tmp_path, scenario):
    sc = scenario_of(scenario)
    rec, info = run_over_bus(
        sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "run", sim_args=("--fault", "drop:msg=feedback,rate=0.05")
    )
    st = info["status"]
    assert st["state"] == "BALANCING", st["fault"]
    assert st["missed_feedback"] > 0.05 * st["ticks"]  # the loss happened (3 frames a tick at 5 %)
    m = metrics.compute(rec, sc)
    assert not m["fell"] and m["velocity_rmse_mps"] < 0.1 and m["recovered"]


# make test: the silence at 3 s of a 6 s run (on flat ground: the firmware's reaction does not depend on
# the ramp, as in test_a_subset_of_twip_faults_over_socketcan); make test-all: the matrix's 10 s of 14
@pytest.mark.parametrize("onset_s, duration_s", [(3.0, 6.0), pytest.param(10.0, 14.0, marks=pytest.mark.full)])
def test_imu_silence_of_100_ms_faults_with_zero_torque_within_the_timeout(tmp_path, onset_s, duration_s):
    row = run_case(
        Case("silence", "IMU 100 ms", "silence:node=IMU,duration=0.1"),
        "climb",
        out_root=str(tmp_path),
        onset_s=onset_s,
        duration_s=duration_s,
    )
    assert row["detected"] and row["final_state"] == "FAULT" and row["fault_code"] == "imu timeout"
    assert not row["torque_out_of_limits"] and row["bad_frames_used"] == 0
    # from the log: the first zero-torque command comes at most the ride-through budget + 1 ticks
    # (12 + 1 at 500 Hz: 25 ms bridged by the prediction) after the last IMU frame, and every
    # command after it is zero
    log = tmp_path / "climb-silence-imu-100-ms" / "bus.log"
    fr = frames(log)
    onset = round(onset_s * 500)
    imu_ticks = [decode(m)["ImuMotion_Tick"] for m in fr if m.arbitration_id == ID["ImuMotion"]]
    cmds = [decode(m) for m in fr if m.arbitration_id == ID["MotorCmd_R"]]
    first_off = next(c["MotorCmd_R_Tick"] for c in cmds if c["MotorCmd_R_Tick"] >= onset and c["MotorCmd_R_Mode"] == 0)
    sp = SafetyParams()
    assert first_off - onset <= 1 + max(sp.max_missed_ticks, int(sp.ride_through_s * 500 + 1e-9))
    assert all(c["MotorCmd_R_TorqueCmd"] == 0.0 for c in cmds if c["MotorCmd_R_Tick"] >= first_off)
    assert len(imu_ticks) < round(duration_s * 500)  # the IMU was silent from the onset on for 100 ms


def _run_and_kill(tmp_path, victim: str, realtime: bool, transport: str):
    sc = build("ramp-climb")
    cfg = bus_config(transport)
    py = sys.executable
    # an emulated machine (make test-vcan) cannot hold 500 Hz in real time: lockstep over socketcan
    realtime = realtime and transport == "udp"
    rt = ["--realtime"] if realtime else []
    with BusLogger(cfg, tmp_path) as logger:
        with ProcessGroup(grace_s=2.0) as pg:
            procs = {
                "sim": pg.start(
                    "sim",
                    [
                        py,
                        "-m",
                        "sim_bus.main",
                        *scenario_args(sc),
                        *rt,
                        *bus_args(cfg),
                        "--idle-timeout",
                        "30",
                        "--max-wall",
                        "900",
                    ],
                ),
            }
            # the firmware's device wait starts when the simulator is up (as twip run does): in the
            # emulated machine of make test-vcan its start takes longer than the 10 s wait
            assert pg.wait_line("sim", '{"ready"', 600.0), "twip-sim never said it was ready"
            procs["fw"] = pg.start(
                "fw", [py, "-m", "firmware_py.main", "--json", *rt, "--max-missed", "100", *bus_args(cfg)]
            )
            # killed once the firmware has balanced 4 s of ticks: never after a fixed wait (in the
            # emulated machine of make test-vcan the two programs take half a minute to start)
            wait_balancing(cfg, min_ticks=2000, procs=list(procs.values()))
            os.kill(procs[victim].pid, signal.SIGKILL)
            time.sleep(1.5 if realtime else 2.5)  # lockstep: the drives trip 1 s (no Sync) + 0.1 s later
        time.sleep(0.1)
    # the record is checked too: every frame the surviving node says it sent is in the log (the
    # killed one printed no counters, so its frames cannot be checked)
    comp = check_record(logger, procs)
    assert comp.complete is None and not comp.lost and comp.kernel_drops == 0, comp.message()
    survivor = "twip-fw" if victim == "sim" else "twip-sim"
    assert comp.sent[survivor] > 1000, comp.sent
    return logger.paths


def test_killing_twip_sim_makes_the_firmware_fault_within_its_timeout(tmp_path, transport):
    """Lockstep: after the simulator dies no answer and no heartbeat comes; the firmware's
    heartbeat consumer timeout (0.35 s of wall time, checked while it waits) trips: FAULT with
    zero torque, after the last frame of the simulator and while the test still watches (2.5 s).
    How long after is the wall clock's (the timeout + one 50 ms wait slice + the machine's stalls:
    about 0.4 s on an idle machine): printed, not asserted."""
    paths = _run_and_kill(tmp_path, "sim", realtime=False, transport=transport)
    fr = frames(paths["candump"])
    sim_ids = {ID[n] for n in ("MotorFb_R", "MotorFb_L", "ImuMotion", "TruthDist")}
    t_last_sim = max(m.timestamp for m in fr if m.arbitration_id in sim_ids)
    status = [(m.timestamp, decode(m)) for m in fr if m.arbitration_id == ID["FwStatus"]]
    fault = [t for t, d in status if d["FwStatus_State"] == 4]
    assert fault, "the firmware never reported FAULT"
    assert 0.0 < fault[0] - t_last_sim, fault[0] - t_last_sim
    print(f"\nFAULT {fault[0] - t_last_sim:.3f} s after the simulator's last frame ({transport})")
    codes = {d["FwStatus_Fault"] for t, d in status if d["FwStatus_State"] == 4}
    assert codes & {2, 3, 11}  # feedback / imu / heartbeat timeout
    cmds = [decode(m) for m in fr if m.arbitration_id == ID["MotorCmd_R"] and m.timestamp > fault[0]]
    assert cmds and all(c["MotorCmd_R_TorqueCmd"] == 0.0 for c in cmds)


@pytest.mark.parametrize(
    "transport, realtime",
    [
        # lockstep (the drives trip once no Sync came for a while): make test
        pytest.param("udp", False, id="udp-lockstep"),
        # real time, which a loaded machine may fault before the kill: make test-all
        pytest.param("udp", True, id="udp", marks=pytest.mark.full),
        # socketcan: lockstep, long in the VM
        pytest.param(SOCKETCAN_LONG.values[0], True, id="socketcan", marks=SOCKETCAN_LONG.marks),
    ],
)
def test_log_of_a_killed_run_is_complete_and_readable(tmp_path, transport, realtime):
    paths = _run_and_kill(tmp_path, "fw", realtime=realtime, transport=transport)
    fr = frames(paths["candump"])
    blf = frames(paths["blf"])
    assert len(fr) > 10_000 and abs(len(blf) - len(fr)) <= 1
    # every candump line is whole: cantools decodes the whole file
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "dbc/twip.dbc"],
        stdin=open(paths["candump"]),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert r.returncode == 0, r.stderr[-500:]
    assert "MotorStatus_R(" in r.stdout and "Sync(" in r.stdout
    # and the kill is in it: the watchdog trip after the last command
    last_cmd = max(m.timestamp for m in fr if m.arbitration_id == ID["MotorCmd_R"])
    trips = [
        m
        for m in fr
        if m.arbitration_id == ID["MotorStatus_R"]
        and m.timestamp > last_cmd
        and decode(m)["MotorStatus_R_Faults"] & (1 << 5)
    ]
    assert trips


#: the subset of ``twip faults`` run over vcan (one severity each): what the kernel's bus changes
#: is the frame path, so the frame-level faults and a silence
SUBSET = (
    "silence:IMU 100 ms",
    "flood:40 frames/tick",
    "corrupt:5 %, 1 bit",
    "replay:5 %, 5 ticks old",
    "drop:bursts of 10",
)


@pytest.mark.parametrize("transport", [SOCKETCAN_LONG])
@pytest.mark.parametrize("case", SUBSET)
def test_a_subset_of_twip_faults_over_socketcan(tmp_path, transport, case):
    kind, severity = case.split(":", 1)
    (c,) = [c for c in MATRIX if c.fault == kind and c.severity == severity]
    # the fault at 3 s on flat ground, 3 s after it (the matrix's 10 s onset and 14 s run would
    # triple the time in an emulated machine; the firmware's reaction does not depend on the ramp)
    row = run_case(c, "climb", out_root=str(tmp_path), bus=transport, onset_s=3.0, duration_s=6.0)
    print(f"\n{kind} {severity} over {transport}: {row}")
    # the same verdict as `twip faults` gives a row: record complete, nothing bad used, torque in
    # limits, detected where the fault is one the firmware must detect
    assert row["record"] == "complete", row.get("error")
    assert row["bad_frames_used"] in (0, None) and not row["torque_out_of_limits"], row
    assert row["detected"] is not False, row
    if kind == "silence":
        assert row["final_state"] == "FAULT" and row["fault_code"] == "imu timeout"
    elif kind == "drop":
        # bursts of 10 lost frames (20 ms) are within the ride-through budget (25 ms): predicted,
        # still balancing
        assert row["final_state"] == "BALANCING" and not row["fell"], row
    else:
        assert row["final_state"] == "BALANCING" and not row["fell"], row
