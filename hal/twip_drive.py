"""The ``twip`` drive profile: a motor driver that speaks the twip DBC (``MotorCmd_*`` in,
``MotorFb_*``, ``MotorStatus_*`` and ``Heartbeat_DRV_*`` out, E2E protected, answering each Sync).

Its drive object is :class:`hal.devices.MotorDriver`; its IDs are the twip DBC's own (fixed, no node
ID), and it reports the wheel itself (direction +1, gear ratio 1). The doctor finds it among the
twip nodes of the DBC (DRV_R, DRV_L); the simulator's twin is ``sim_bus.devices.MotorDriverNode``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .drives import BaseProfile

if TYPE_CHECKING:
    from .devices import MotorDriver
    from .drives import DriveConfig, DriveEnv

__all__ = ["PROFILE", "TwipProfile"]


class TwipProfile(BaseProfile):
    name = "twip"
    default_nodes = (None, None)
    node_range = None
    node_what = "twip drive ID"
    default_bitrate = 1_000_000
    #: the robot file's settings this drive cannot have, and why
    no_node_why = "the twip drives have fixed IDs (dbc/twip.dbc)"
    fixed = {"direction": 1, "gear": 1.0}
    fixed_why = "the twip drive reports the wheel itself"
    refused_options = (
        ("encoder_rate_ms", "heartbeat_rate_ms"),
        "encoder_rate_ms / heartbeat_rate_ms are ODrive settings (profile twip)",
    )

    def check(self, config: DriveConfig) -> None:
        if config.direction != 1 or config.gear_ratio != 1.0:
            raise ValueError("the twip drive reports the wheel itself: direction +1 and gear ratio 1 only")

    def make_drive(self, side: str, config: DriveConfig, env: DriveEnv) -> MotorDriver:
        from .devices import MotorDriver

        return MotorDriver(env.codecs, side, env.counts_per_rev, env.max_wheel_rate_rps)

    def bus_ids(self, config: DriveConfig) -> tuple[int, ...]:
        return ()  # every ID it uses is the twip DBC's own

    def twip_frames(self, side: str) -> tuple[str, ...]:
        return (f"MotorCmd_{side}", f"MotorFb_{side}", f"MotorStatus_{side}", f"Heartbeat_DRV_{side}")

    def bus_messages(self, config: DriveConfig) -> list:
        return []  # its frames are the twip DBC's (twip_frames)

    def record_commands(self, config: DriveConfig, side: str) -> dict:
        return {}  # MotorCmd is in the twip DBC: the record decodes it there

    def dbc_name(self) -> str:
        return "twip.dbc"


PROFILE = TwipProfile()
