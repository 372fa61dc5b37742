"""The core issue's claims over the bus: real twip-sim and twip-fw processes in lockstep, on
udp_multicast and (``socketcan`` marker, where vcan0 is up: ``make test-vcan``) on the kernel's
SocketCAN, metrics computed from the recorded log alone; determinism; the drivers' watchdog when
twip-fw is killed. The same tolerances on both transports.

Agreement with the one-process run (tools.inprocess), and why these tolerances: the bus carries
quantised signals into the controller (pitch 1e-4 rad, rates 2e-3 rad/s, torques 1e-3 N m) and the
metrics come from quantised truth frames (v 1e-3 m/s, x 1e-4 m), so the two closed loops differ by
noise of that size: RMSE and drop within 10 % + 0.005 m/s, pitch and theta_ref within 0.2 deg,
standstill drift within 10 % + 5 mm.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import replace

import can
import pytest
from conftest import SOCKETCAN_LONG, bus_config, wait_balancing

from firmware_py.params import MODES
from hal.dbc import load_database
from sim_bus.scenarios import build
from sim_bus.server import LOCKSTEP_STALL_S
from tools import inprocess, metrics
from tools.buslog import BusLogger
from tools.busrun import bus_args, check_record, run_over_bus, scenario_args
from tools.procs import ProcessGroup

pytestmark = [pytest.mark.bus, pytest.mark.slow]


def close(a, b, rel, abs_):
    return abs(a - b) <= rel * abs(b) + abs_


TABLE_KEYS = (
    ("velocity_rmse_mps", "RMSE (m/s)"),
    ("max_velocity_drop_mps", "drop (m/s)"),
    ("standstill_drift_m", "drift (m)"),
    ("steady_pitch_deg", "pitch (deg)"),
)


def both(name, modes, tmp_path, transport):
    sc = build(name)
    out = {}
    for m in modes:
        rec, info = run_over_bus(sc, m, bus=transport, out_dir=tmp_path / f"{name}-{m}")
        assert not info["errors"], info["errors"]
        assert info["bus"]["interface"] == ("udp_multicast" if transport == "udp" else "socketcan")
        out[m] = (metrics.compute(rec, sc), metrics.compute(inprocess.run(sc, m), sc), info)
    # the table (printed: pytest -rA shows it with the test's result)
    print(f"\n{name} over {transport} (bus) against in-process, lockstep")
    print(f"| controller | {' | '.join(h for _, h in TABLE_KEYS)} | rtf |")
    print(f"|---|{'---|' * len(TABLE_KEYS)}---|")
    for m, (bus, ref, info) in out.items():
        cells = [
            f"{bus[k]:.4f} / {ref[k]:.4f}" if bus.get(k) is not None and ref.get(k) is not None else "-"
            for k, _ in TABLE_KEYS
        ]
        print(f"| {m} | {' | '.join(cells)} | {info['rtf']:.2f} |")
    return out


#: the whole climb and standstill over udp: make test-all (make test runs the bus in lockstep in
#: test_two_lockstep_runs_with_the_same_seed_are_identical and tests/test_run_bus.py)
@pytest.mark.parametrize("transport", [pytest.param("udp", marks=pytest.mark.full), SOCKETCAN_LONG])
def test_climb_over_bus_agrees_and_keeps_the_ordering(tmp_path, transport):
    r = both("ramp-climb", MODES, tmp_path, transport)
    for m, (bus, ref, info) in r.items():
        assert info["status"]["missed_feedback"] == 0 and info["status"]["state"] == "BALANCING"
        assert bus["fell"] is False
        for k in ("velocity_rmse_mps", "max_velocity_drop_mps"):
            assert close(bus[k], ref[k], 0.10, 0.005), (m, k, bus[k], ref[k])
        for k in ("steady_pitch_deg", "steady_theta_ref_deg"):
            assert close(bus[k], ref[k], 0.0, 0.2), (m, k, bus[k], ref[k])
    pid, ndob, prop = (r[m][0] for m in MODES)
    assert prop["velocity_rmse_mps"] < min(pid["velocity_rmse_mps"], ndob["velocity_rmse_mps"])
    assert prop["max_velocity_drop_mps"] < min(pid["max_velocity_drop_mps"], ndob["max_velocity_drop_mps"])
    assert pid["recovery_time_s"] > 3 * prop["recovery_time_s"]
    assert ndob["velocity_rmse_mps"] >= pid["velocity_rmse_mps"]


@pytest.mark.parametrize("transport", [pytest.param("udp", marks=pytest.mark.full), SOCKETCAN_LONG])
def test_standstill_over_bus_agrees_and_holds(tmp_path, transport):
    r = both("ramp-standstill", MODES, tmp_path, transport)
    for m, (bus, ref, _) in r.items():
        assert close(bus["standstill_drift_m"], ref["standstill_drift_m"], 0.10, 0.005), (m, bus, ref)
    prop, pid = r["ndob-pitchref"][0]["standstill_drift_m"], r["pid"][0]["standstill_drift_m"]
    assert prop < 0.05
    assert pid >= 10 * prop


DETERMINISTIC = (
    "Sync",
    "MotorCmd_R",
    "MotorCmd_L",
    "MotorFb_R",
    "MotorFb_L",
    "ImuMotion",
    "ImuAccel",
    "DriveCmd",
    "MotorStatus_R",
    "MotorStatus_L",
    "FwStatus",
    "FwCounters",
    "TelemRef",
    "TelemDist",
    "TelemTorque",
    "TruthPose",
    "TruthVel",
    "TruthTerrain",
    "TruthTorque",
    "TruthDist",
)


def decoded_sequences(path):
    """Per deterministic message, the list of its decoded signal dicts in log order.
    (Heartbeats and FwTiming carry wall-clock values and are left out.)"""
    db = load_database()
    ids = {db.get_message_by_name(n).frame_id: n for n in DETERMINISTIC}
    seqs = {n: [] for n in DETERMINISTIC}
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            name = ids.get(msg.arbitration_id)
            if name:
                seqs[name].append(db.decode_message(msg.arbitration_id, msg.data, decode_choices=False))
    return seqs


def test_two_lockstep_runs_with_the_same_seed_are_identical(tmp_path, transport):
    sc = replace(build("payload-longitudinal", seed=7), duration_s=4.0)
    logs = []
    for i in range(2):
        _, info = run_over_bus(sc, "ndob-pitchref", bus=transport, out_dir=tmp_path / f"run{i}")
        assert not info["errors"] and not info.get("missing"), info
        logs.append(decoded_sequences(info["log"]["candump"]))
    a, b = logs
    for name in DETERMINISTIC:
        assert len(a[name]) > 0 or name in ("MotorStatus_R", "MotorStatus_L"), name
        assert a[name] == b[name], name
    assert len(a["Sync"]) == 2000
    # and another seed gives another sensor noise
    _, info = run_over_bus(replace(sc, seed=8), "ndob-pitchref", bus=transport, out_dir=tmp_path / "run-seed8")
    c = decoded_sequences(info["log"]["candump"])
    assert c["ImuMotion"] != a["ImuMotion"]


# udp: real time, its trip timed on the wall clock: make test-all; socketcan: lockstep, long in the VM
@pytest.mark.parametrize("transport", [pytest.param("udp", marks=pytest.mark.full), SOCKETCAN_LONG])
def test_killing_twip_fw_makes_the_drivers_drop_torque(tmp_path, transport):
    """SIGKILL twip-fw mid-run (real time): the simulated drivers' watchdog (100 ms) trips and the
    log shows it. Slack: these virtual machines stall a process for up to ~90 ms (measured), so
    the trip is accepted between 50 and 200 ms after the last command (measured: 101 ms)."""
    sc = build("ramp-climb")
    cfg = bus_config(transport)
    py = sys.executable
    # an emulated machine (make test-vcan) cannot hold 500 Hz in real time: over socketcan the
    # run is lockstep, where the simulator's drives run their watchdog on the wall clock once no
    # Sync came for LOCKSTEP_STALL_S (sim_bus/server.py): the trip comes that much later
    realtime = transport == "udp"
    rt = ["--realtime"] if realtime else []
    with BusLogger(cfg, tmp_path) as logger:
        with ProcessGroup(grace_s=2.0) as pg:
            sim = pg.start(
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
            )
            # the firmware's device wait starts when the simulator is up (as twip run does): in the
            # emulated machine of make test-vcan its start takes longer than the 10 s wait
            assert pg.wait_line("sim", '{"ready"', 600.0), "twip-sim never said it was ready"
            fw = pg.start("fw", [py, "-m", "firmware_py.main", *rt, "--max-missed", "100", *bus_args(cfg)])
            wait_balancing(cfg, min_ticks=1500, procs=[sim, fw])  # running, however long the start took
            os.kill(fw.pid, signal.SIGKILL)
            time.sleep(1.0 if realtime else 2.0)
        time.sleep(0.1)
    comp = check_record(logger, {"sim": sim, "fw": fw})  # the killed firmware printed no counters
    assert comp.complete is None and not comp.lost and comp.kernel_drops == 0, comp.message()
    db = load_database()
    cmd_ids = {db.get_message_by_name(n).frame_id for n in ("MotorCmd_R", "MotorCmd_L")}
    st_ids = {db.get_message_by_name(n).frame_id: n for n in ("MotorStatus_R", "MotorStatus_L")}
    t_last_cmd = None
    after = []  # (t, name, faults, torque)
    with can.LogReader(str(logger.paths["candump"])) as reader:
        frames = list(reader)
    for m in frames:
        if m.arbitration_id in cmd_ids:
            t_last_cmd = m.timestamp
    assert t_last_cmd is not None and t_last_cmd - frames[0].timestamp > 2.0, "the run did not get going"
    for m in frames:
        name = st_ids.get(m.arbitration_id)
        if name and m.timestamp > t_last_cmd:
            d = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            after.append((m.timestamp - t_last_cmd, name, d[f"{name}_Faults"], d[f"{name}_TorqueMeas"]))
    for side in ("MotorStatus_R", "MotorStatus_L"):
        tripped = [a for a in after if a[1] == side and a[2] & (1 << 5)]
        assert tripped, f"{side}: no watchdog trip in the log"
        # not early (the log stamps frames when the logger reads them: a few ms of jitter), not late
        stall = 0.0 if realtime else LOCKSTEP_STALL_S
        assert stall + 0.05 <= tripped[0][0] <= stall + 0.2 + (0.0 if realtime else 0.3), tripped[0]
        if realtime:
            zero = [a for a in tripped if a[3] == 0.0]
            assert zero and zero[0][0] <= stall + 0.25, tripped[:3]
        # lockstep: with the firmware dead no Sync comes and the plant does not advance, so the
        # applied torque (MotorStatus_TorqueMeas) cannot decay; the drive's command is zero (the
        # watchdog bit), as test_sim_nodes checks of the node
