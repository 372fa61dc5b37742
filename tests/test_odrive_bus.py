"""The firmware with ODrive drives (``--drives odrive-0.5``) against the simulator's emulated ODrives,
over udp_multicast: the closed loop in lockstep, and SIGKILL of twip-fw in real time with the ODrive
watchdog on and off. The left drive is mirrored (direction -1) and both have a 2:1 gear, so the one
place that applies direction and gear is exercised both ways."""

from __future__ import annotations

import os
import signal
import sys
import time

import can
import pytest
from conftest import bus_config, scenario_of, wait_balancing

from hal.drives import drive_configs, profile_args
from hal.odrive import IDLE, odrive_database, watchdog_error
from sim_bus.scenarios import build
from tools import metrics
from tools.buslog import BusLogger
from tools.busrun import bus_args, run_over_bus, scenario_args
from tools.inprocess import run as run_inprocess
from tools.procs import ProcessGroup

pytestmark = [pytest.mark.bus, pytest.mark.slow]

DRIVES = drive_configs("odrive-0.5", directions="1,-1", gears="2,2")
DRIVES_06 = drive_configs("odrive-0.6", directions="1,-1", gears="2,2")

#: tolerances against the twip drives in process (same seed), defended in docs/devices/odrive.md:
#: the estimates are float32 (exact for these magnitudes: 16384-count encoder steps are 2^-14 turn);
#: the feedback is the same tick's (encoder_rate_ms = the 2 ms period); what differs is arming,
#: which starts BALANCING at the first heartbeat after Set_Axis_State (<= 100 ms later)
TOL = {"velocity_rmse_mps": 0.10, "max_velocity_drop_mps": 0.10, "standstill_drift_m": 0.25}


@pytest.mark.parametrize(
    "scenario, drives",
    # make test: each profile on the first 12 s of the climb (the run-up and 5 s of the ramp); make
    # test-all: the whole scenarios
    [
        pytest.param("ramp-climb", DRIVES, id="climb-0.5", marks=pytest.mark.full),
        pytest.param("ramp-standstill", DRIVES, id="standstill-0.5", marks=pytest.mark.full),
        pytest.param("ramp-climb", DRIVES_06, id="climb-0.6", marks=pytest.mark.full),
        pytest.param("ramp-climb:12", DRIVES, id="climb-12s-0.5"),
        pytest.param("ramp-climb:12", DRIVES_06, id="climb-12s-0.6"),
    ],
)
def test_odrive_closed_loop_agrees_with_the_twip_drives(tmp_path, scenario, drives):
    sc = scenario_of(scenario)
    rec, info = run_over_bus(sc, "ndob-pitchref", bus="udp", drives=drives, out_dir=tmp_path)
    assert not info["errors"], info["errors"]
    st = info["status"]
    assert st["state"] == "BALANCING" and st["missed_feedback"] == 0 and st["unknown_frames"] == 0, st
    ref = metrics.compute(run_inprocess(sc, "ndob-pitchref"), sc)
    got = metrics.compute(rec, sc)
    print(f"\n{scenario}: {drives[0].profile} over udp vs twip in process")
    for k in ("velocity_rmse_mps", "max_velocity_drop_mps", "standstill_drift_m", "fell", "recovered"):
        print(f"  {k:24s} {got.get(k)!s:>10} {ref.get(k)!s:>10}")
    assert not got["fell"]
    for k, tol in TOL.items():
        if ref.get(k) is not None:
            assert abs(got[k] - ref[k]) <= tol * max(abs(ref[k]), 0.01) + 1e-3, (k, got[k], ref[k])


def _kill_run(tmp_path, sim_extra=(), drives=DRIVES):
    sc = build("ramp-climb")
    cfg = bus_config("udp")
    py = sys.executable
    prof = profile_args(drives)
    with BusLogger(cfg, tmp_path) as logger:
        with ProcessGroup(grace_s=2.0) as pg:
            pg.start(
                "sim",
                [py, "-m", "sim_bus.main", *scenario_args(sc), "--realtime", *bus_args(cfg), *prof, *sim_extra]
                + ["--idle-timeout", "30", "--max-wall", "60"],
            )
            # the emulated ODrives run at 1 Mbit/s: without --bitrate the firmware's bus budget
            # assumes ODrive's default 250 kbit/s and refuses 500 Hz
            fw = pg.start(
                "fw",
                [py, "-m", "firmware_py.main", "--realtime", "--max-missed", "100", *bus_args(cfg), *prof]
                + ["--bitrate", "1000000"],
            )
            wait_balancing(cfg, min_ticks=1500, procs=[fw])
            os.kill(fw.pid, signal.SIGKILL)
            time.sleep(1.5)
        time.sleep(0.1)
    hbs, cmds = {}, set()
    for c in drives:
        db = odrive_database(c.node_id, c.profile.split("-")[1])
        hbs[db.get_message_by_name("Heartbeat").frame_id] = (c.node_id, db.get_message_by_name("Heartbeat"))
        cmds.add(db.get_message_by_name("Set_Input_Torque").frame_id)
    with can.LogReader(str(logger.paths["candump"])) as reader:
        frames = list(reader)
    t_last = max(m.timestamp for m in frames if m.arbitration_id in cmds)
    after = {}
    for m in frames:
        if m.arbitration_id in hbs and m.timestamp > t_last:
            node, msg = hbs[m.arbitration_id]
            d = msg.decode(bytes(m.data), decode_choices=False)
            after.setdefault(node, []).append((m.timestamp - t_last, d["Axis_Error"], d["Axis_State"]))
    return after


@pytest.mark.full  # real time, the trip timed on the wall clock: make test-all
@pytest.mark.parametrize("drives", [DRIVES, DRIVES_06], ids=["0.5", "0.6"])
def test_killing_twip_fw_trips_the_odrive_watchdog(tmp_path, drives):
    """With the watchdog on (timeout 100 ms, --watchdog-ms): the axis reports
    WATCHDOG_TIMER_EXPIRED and IDLE (no torque) between 50 ms (stalls of these machines aside,
    not before the timeout) and 100 ms + one heartbeat period + 100 ms of slack after the last
    Set_Input_Torque."""
    after = _kill_run(tmp_path, drives=drives)
    bit = watchdog_error(drives[0].profile.split("-")[1])
    for c in drives:
        hb = after.get(c.node_id, [])
        tripped = [h for h in hb if h[1] & bit and h[2] == IDLE]
        print(f"\nnode {c.node_id}: first heartbeats after the last command: {hb[:3]}")
        assert tripped, hb[:5]
        assert 0.05 <= tripped[0][0] <= 0.3, tripped[0]


@pytest.mark.full  # real time: make test-all
def test_without_its_watchdog_an_odrive_keeps_its_torque_when_twip_fw_dies(tmp_path):
    """ODrive's own default (enable_watchdog False): nothing stops the motor. The heartbeats go
    on showing CLOSED_LOOP_CONTROL without an error for the 1.5 s observed (docs/devices/odrive.md
    says to enable the watchdog)."""
    after = _kill_run(tmp_path, ["--odrive-no-watchdog"])
    for c in DRIVES:
        hb = after.get(c.node_id, [])
        print(f"\nnode {c.node_id}, no watchdog: heartbeats after the last command: {len(hb)}, last {hb[-1:]}")
        assert hb and hb[-1][0] > 1.0
        assert all(h[1] == 0 and h[2] == 8 for h in hb), hb[:5]
