"""A send the kernel refuses (ENOBUFS: a full CAN transmit queue, as a real ``can0`` gives when
the bus is slower than its senders): counted per ID, reported in the status, never a crash; a run
of refused torque commands is a fault the firmware names (TX_REFUSED).

The refusal is faked at the socket, the way python-can's socketcan interface reports it
(``CanOperationError("Failed to transmit: ...", errno.ENOBUFS)``); ``tests/test_socketcan.py``
provokes the real one on vcan with a rate-limiting qdisc.
"""

from __future__ import annotations

import errno
import threading
import uuid
from dataclasses import replace

import can
import pytest

from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams, SafetyParams
from hal.bus import NodeBus
from hal.codec import CodecSet
from sim_bus.scenarios import build
from sim_bus.server import SimServer

ENOBUFS = can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)


class RefusingBus:
    """A python-can bus whose ``send`` of ``frame_id`` is refused while ``refuse(tick)`` holds
    (tick: the number of Sync frames sent so far)."""

    def __init__(self, bus, frame_id, refuse, error=ENOBUFS):
        self.inner, self.frame_id, self.refuse, self.error = bus, frame_id, refuse, error
        self.syncs = 0
        self.channel_info = bus.channel_info

    def send(self, msg, timeout=None):
        if msg.arbitration_id == 0x10:
            self.syncs += 1
        if msg.arbitration_id == self.frame_id and self.refuse(self.syncs):
            raise self.error
        self.inner.send(msg, timeout)

    def recv(self, timeout=None):
        return self.inner.recv(timeout)

    def shutdown(self):
        self.inner.shutdown()


def test_nodebus_counts_a_refused_frame_and_raises_on_any_other_error():
    ch = f"twip-{uuid.uuid4().hex}"
    inner = can.Bus(interface="virtual", channel=ch)
    fake = RefusingBus(inner, 0x20, lambda _k: True)
    nb = NodeBus(fake)
    msg = can.Message(arbitration_id=0x20, data=bytes(8), is_extended_id=False)
    assert nb.send(msg) is False and nb.send(msg) is False
    assert nb.tx_refused == {0x20: 2} and nb.tx_counts == {}
    assert nb.refused_report() == {"0x20": 2}
    assert nb.send(can.Message(arbitration_id=0x21, data=bytes(8), is_extended_id=False)) is True
    assert nb.tx_counts == {0x21: 1}
    # python-can's own "Transmit buffer full" (select found the socket not writable) is a refusal too
    fake.error = can.CanOperationError("Transmit buffer full")
    assert nb.send(msg) is False and nb.tx_refused[0x20] == 3
    # anything else is an error the caller must see
    fake.error = can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
    with pytest.raises(can.CanOperationError, match="Network is down"):
        nb.send(msg)
    assert nb.tx_refused[0x20] == 3
    nb.shutdown()


def _run(refuse, ticks=1500):
    sc = replace(build("ramp-standstill"), duration_s=ticks / 500.0 + 1.0)
    ch = f"twip-{uuid.uuid4().hex}"
    sim_bus = NodeBus(can.Bus(interface="virtual", channel=ch))
    cmd_r = CodecSet.from_dbc()["MotorCmd_R"].frame_id
    fw_bus = NodeBus(RefusingBus(can.Bus(interface="virtual", channel=ch), cmd_r, refuse))
    # the simulator's thread shares this process: on a loaded machine it can be starved past the
    # 0.35 s heartbeat timeout (its heartbeats are on the wall clock, in lockstep too), so the
    # wall-clock waits get 10 s, as in test_virtual_loop (the refusals are the claim here)
    server = SimServer(sc, sim_bus, idle_timeout_s=10.0)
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
        status = loop.run(ticks)  # a crash here fails the test
        th.join(10)
    finally:
        sim_bus.shutdown()
        fw_bus.shutdown()
    return status, server


@pytest.mark.slow
def test_a_few_refused_torque_commands_are_counted_and_ridden_through():
    # three ticks in a row (ticks 600..602) and one more later: within max_refused_ticks (5)
    status, _ = _run(lambda k: 600 < k <= 603 or k == 900)
    assert status["state"] == "BALANCING", status["fault"]
    assert status["cmd_refused_ticks"] == 4
    assert status["tx_refused"] == {"0x20": 4}
    # every command that did go out is in tx_frames: the refused ones are not
    assert status["tx_frames"]["0x20"] == status["tx_frames"]["0x21"] - 4


@pytest.mark.slow
def test_a_run_of_refused_torque_commands_is_a_named_fault_not_a_crash():
    status, _ = _run(lambda k: 600 < k <= 640)
    assert status["state"] == "FAULT" and status["fault"] == "tx refused", status["fault"]
    # it faulted on the sixth refusal in a row (max_refused_ticks = 5) and kept counting after
    assert status["cmd_refused_ticks"] == 40
    assert status["tx_refused"] == {"0x20": 40}
