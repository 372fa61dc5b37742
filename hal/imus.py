"""IMU profiles: which sensor the robot has, registered by name as the drive profiles are
(hal/drives.py).

A profile is one object (:class:`ImuProfile`): the twip IMU (ImuMotion and ImuAccel on CAN,
``hal.devices.Imu``; :data:`TWIP_IMU`) or a serial sensor (``hal.serial_imu.Profile``:
its parser, baud rate, mounting and rates). The tools ask the profile what kind of link it needs
(``serial``), never its name.
"""

from __future__ import annotations

from typing import Protocol

__all__ = ["REGISTRY", "IMU_PROFILES", "DEFAULT_IMU", "ImuProfile", "imu_profile"]

#: IMU profile name -> (module, attribute) of its profile object, imported when first asked for
REGISTRY: dict[str, tuple[str, str]] = {
    "twip": ("hal.imus", "TWIP_IMU"),
    "witmotion": ("hal.serial_imu", "WITMOTION"),
    "bno08x-rvc": ("hal.serial_imu", "BNO08X_RVC"),
}
IMU_PROFILES = tuple(REGISTRY)
DEFAULT_IMU = IMU_PROFILES[0]


class ImuProfile(Protocol):
    name: str
    #: read from a serial port (pyserial; the simulator writes its bytes to a pty) instead of CAN
    serial: bool
    #: the output rate it is configured for when the robot file does not say, Hz (None: it
    #: answers the firmware's Sync)
    default_rate_hz: float | None


class CanImuProfile:
    """The twip IMU (ImuMotion and ImuAccel on CAN, answering Sync; its device hal.devices.Imu)."""

    name = "twip"
    serial = False
    default_rate_hz: float | None = None


TWIP_IMU = CanImuProfile()


def imu_profile(name: str) -> ImuProfile:
    """The IMU profile registered as ``name``."""
    import importlib

    try:
        module, attr = REGISTRY[name]
    except KeyError:
        raise ValueError(f"IMU profile: one of {', '.join(IMU_PROFILES)}, got {name!r}") from None
    return getattr(importlib.import_module(module), attr)


def is_serial(name: str) -> bool:
    """Whether IMU profile ``name`` is read from a serial port (the simulator emulates it on a pty)."""
    return imu_profile(name).serial
