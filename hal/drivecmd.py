"""The host's side of ``DriveCmd``: one encoder with its E2E protection, and the HOST heartbeat.

Used by every program that commands the firmware: the simulator's scenario commander
(``sim_bus.devices.ScenarioNode``) and the operator's program (``twip host``, ``tools/host``), so
there is one encoding path. The cycle times are the DBC's (``GenMsgCycleTime``).
"""

from __future__ import annotations

from typing import Any

from hal.codec import CodecSet
from hal.dbc import default_database
from hal.e2e import E2EProtector

__all__ = ["DRIVE_PERIOD_S", "HOST_HEARTBEAT_PERIOD_S", "DriveCmdTx", "HostHeartbeatTx"]


def _cycle_s(name: str) -> float:
    ms = default_database().get_message_by_name(name).cycle_time
    if not ms:
        raise ValueError(f"dbc/twip.dbc: {name} has no GenMsgCycleTime")
    return ms * 1e-3


#: DriveCmd's cycle time (its GenMsgCycleTime), in s
DRIVE_PERIOD_S: float = _cycle_s("DriveCmd")
#: Heartbeat_HOST's cycle time, in s
HOST_HEARTBEAT_PERIOD_S: float = _cycle_s("Heartbeat_HOST")


class DriveCmdTx:
    """Encodes ``DriveCmd`` (Mode, Enable, EStop, VelRef, YawRateRef, FaultReset) and protects it
    (CRC, alive counter +1 per frame: :class:`hal.e2e.E2EProtector`)."""

    __slots__ = ("codec", "_tx")

    def __init__(self, codecs: CodecSet) -> None:
        self.codec = codecs["DriveCmd"]
        self._tx = E2EProtector(self.codec)

    def encode(
        self,
        mode: int,
        enable: bool,
        estop: bool,
        v_ref_mps: float,
        yaw_rate_ref_rps: float,
        fault_reset: bool = False,
    ) -> Any:
        """A protected DriveCmd message (the codec's message object, reused)."""
        msg = self.codec.encode(0, 0, mode, int(enable), int(estop), v_ref_mps, yaw_rate_ref_rps, int(fault_reset))
        self._tx.protect(msg.data)
        return msg


class HostHeartbeatTx:
    """``Heartbeat_HOST`` (State, Counter +1 per frame)."""

    __slots__ = ("codec", "counter")

    def __init__(self, codecs: CodecSet) -> None:
        self.codec = codecs["Heartbeat_HOST"]
        self.counter = 0

    def encode(self, state: int) -> Any:
        msg = self.codec.encode(state, self.counter)
        self.counter = (self.counter + 1) & 0xFFFF
        return msg
