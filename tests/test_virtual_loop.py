"""The real firmware loop and the real simulator server in one process, on python-can's virtual
interface (two threads): the same code paths as twip-fw / twip-sim, no sockets."""

import threading
import uuid
from dataclasses import replace

import can
import numpy as np
import pytest

from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams, SafetyParams
from hal.bus import NodeBus
from sim_bus.scenarios import build
from sim_bus.server import SimServer
from tools import inprocess

pytestmark = pytest.mark.slow


def test_virtual_bus_run_matches_direct_calls():
    sc = replace(build("payload-longitudinal"), duration_s=4.0)
    ch = f"twip-{uuid.uuid4().hex}"
    sim_bus_ = NodeBus(can.Bus(interface="virtual", channel=ch))
    fw_bus = NodeBus(can.Bus(interface="virtual", channel=ch))
    tap = can.Bus(interface="virtual", channel=ch)
    # The claim is the bus path's equivalence with direct calls, not the watchdogs' timing: the
    # simulator and the firmware share this process, and on a loaded machine (two busy loops and
    # the other xdist worker on two cores) the simulator's thread was once silent for more than the
    # 0.35 s heartbeat timeout (its heartbeats are on the wall clock, in lockstep too), and the run
    # ended in FAULT "heartbeat timeout" (4 of 8 runs with three busy loops). The wall-clock
    # watchdogs get 10 s here; a silent device's heartbeat is tested where it is the point
    # (test_safety_table's stale heartbeat, test_bus_faults' silenced nodes).
    server = SimServer(sc, sim_bus_, idle_timeout_s=10.0)
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        loop = FirmwareLoop(
            fw_bus,
            Controller(ControllerParams(mode="ndob-pitchref")),
            lockstep_timeout_s=10.0,
            safety=SafetyParams(heartbeat_timeout_s=10.0),
        )
        assert loop.wait_devices(5.0)
        status = loop.run(2000)
        th.join(10)
    finally:
        sim_bus_.shutdown()
        fw_bus.shutdown()
    assert not th.is_alive()
    assert status["state"] == "BALANCING" and status["missed_feedback"] == 0, {
        k: status[k] for k in ("state", "fault", "missed_feedback", "heartbeat_timeouts", "wall_s")
    }
    # the truth the simulator sent, against the one-process run
    from hal.codec import CodecSet

    c = CodecSet.from_dbc()
    pose_id = c["TruthPose"].frame_id
    xs, pitches = [], []
    while True:
        m = tap.recv(0)
        if m is None:
            break
        if m.arbitration_id == pose_id:
            x, pitch, _ = c["TruthPose"].decode(m.data)
            xs.append(x)
            pitches.append(pitch)
    tap.shutdown()
    ref = inprocess.run(sc, "ndob-pitchref")
    assert len(xs) == 2000
    # quantised bus signals only: within a few mm and 0.2 deg over the 4 s (weight put on at 2 s)
    assert np.max(np.abs(np.array(xs) - ref["x_m"][:2000])) < 0.005
    assert np.max(np.abs(np.degrees(np.array(pitches) - ref["theta_rad"][:2000]))) < 0.2
