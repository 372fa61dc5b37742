"""``twip doctor``'s catalogue: every ID the robot file's devices (and the twip nodes) use.

The twip nodes come from the twip DBC (``BU_``: FW, DRV_R, DRV_L, IMU, HOST, SIM; each message by
its sender); every drive of another profile from its profile (``DriveProfile.doctor_device``); a
serial IMU from the robot file's ``[imu]``. The types are ``hal.catalogue``'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from hal.catalogue import CLOCK_DEVICE, CLOCK_SYNC, CLOCK_WALL, DeviceSpec, Expect, MsgSpec

__all__ = ["Catalogue", "catalogue"]


@dataclass
class Catalogue:
    devices: list
    by_id: dict  # frame ID -> MsgSpec
    sync_id: int
    sync_codec: Any
    rate_hz: float
    status_every: int
    twip_db: Any

    def device(self, key: str) -> DeviceSpec:
        return next(d for d in self.devices if d.key == key)


def _ticks_of(message: Any, sync: Any) -> float | None:
    """A message's DBC cycle time in Sync ticks (GenMsgCycleTime over Sync's)."""
    if message.cycle_time and sync.cycle_time:
        return message.cycle_time / sync.cycle_time
    return None


def catalogue(rf: Any) -> Catalogue:
    """The devices the robot file ``rf`` (hal.robotfile.RobotFile) expects, the other twip nodes, and
    every frame ID they use (a twip DRV_* or IMU node that the file replaces by another profile stays
    known, not expected: heard, it is a mismatch between the bus and the file)."""
    from hal.codec import CodecSet
    from hal.dbc import load_database

    db = load_database()
    codecs = CodecSet(db)
    sync = db.get_message_by_name("Sync")
    status_every = int(rf.status_every)
    # a wheel whose drive speaks the twip DBC's drive frames (its profile says: twip_frames)
    twip_drive = {side: bool(c.kind.twip_frames(side)) for side, c in zip("RL", rf.drives)}
    serial_imu = rf.imu.serial
    devices: list[DeviceSpec] = []
    by_id: dict[int, MsgSpec] = {}

    def add(dev: DeviceSpec, spec: MsgSpec) -> None:
        dev.messages.append(spec)
        by_id[spec.frame_id] = spec

    # -- the twip nodes of the DBC ----------------------------------------------------------------
    for node in db.nodes:
        n = node.name
        side = n[-1] if n.startswith("DRV_") else None
        if side is not None:
            expected = twip_drive[side]
            what = f"twip drive {side}"
            if not expected:
                what += f" (not in the robot file: its drives are {rf.drives[0].profile})"
        elif n == "IMU":
            expected = not serial_imu
            what = "twip IMU" + (f" (not in the robot file: its IMU is {rf.imu.profile})" if serial_imu else "")
        elif n == "FW":
            expected, what = False, "twip firmware (twip-fw)"
        elif n == "HOST":
            expected, what = False, "twip host (drive commands)"
        elif n == "SIM":
            expected, what = False, "twip simulator (twip-sim): this bus is a simulation"
        else:  # pragma: no cover - the DBC's node list is FW DRV_R DRV_L IMU HOST SIM
            expected, what = False, f"twip node {n}"
        dev = DeviceSpec(n, what, "twip", expected, kind="twip", side=side)
        for m in db.messages:
            if not m.senders or m.senders[0] != n:  # a message belongs to its first sender (BO_)
                continue
            codec = codecs[m.name]
            exp, role, watch = None, "other", ()
            if m.name.startswith("Heartbeat_"):
                role, watch = "heartbeat", (f"{m.name}_State",)
                exp = Expect(CLOCK_WALL, period_s=m.cycle_time * 1e-3, why=f"DBC cycle {m.cycle_time} ms, wall clock")
            elif m.name.startswith("MotorFb_"):
                role, watch = "feedback", (f"{m.name}_State",)
                exp = Expect(CLOCK_SYNC, period_ticks=_ticks_of(m, sync) or 1.0, why="every Sync")
            elif m.name.startswith("MotorStatus_"):
                role, watch = "status", (f"{m.name}_Faults",)
                exp = Expect(CLOCK_SYNC, period_ticks=float(status_every), why=f"every {status_every} ticks")
            elif m.name == "ImuMotion":
                role, watch = "feedback", ("ImuMotion_Status",)
                exp = Expect(CLOCK_SYNC, period_ticks=_ticks_of(m, sync) or 1.0, why="every Sync")
            elif m.name == "ImuAccel":
                role = "feedback"
                t = _ticks_of(m, sync)
                exp = Expect(CLOCK_SYNC, period_ticks=t, why=f"every {t:g} ticks (DBC cycle)") if t else None
            elif n == "FW":
                if m.name == "Sync":
                    role, watch = "sync", ()
                elif m.name.startswith("MotorCmd_"):
                    role = "command"
                    if twip_drive[m.name[-1]]:
                        exp = Expect(CLOCK_SYNC, period_ticks=1.0, why="every Sync")
                elif m.cycle_time and m.name == "FwParams":
                    # sent with a status tick at its DBC cycle (firmware_py/loop.py params_every)
                    role = "status"
                    every = max(1, round(m.cycle_time * 1e-3 * float(rf.rate_hz) / status_every)) * status_every
                    exp = Expect(CLOCK_SYNC, period_ticks=float(every), why=f"every {every} ticks (DBC cycle)")
                else:  # FwStatus, FwTiming, FwCounters, TelemRef, TelemDist, TelemTorque
                    role = "status"
                    if m.name == "FwStatus":
                        watch = ("FwStatus_State", "FwStatus_Fault")
                    exp = Expect(CLOCK_SYNC, period_ticks=float(status_every), why=f"every {status_every} ticks")
            add(dev, MsgSpec(m.frame_id, m.name, n, exp, role, codec, watch))
        devices.append(dev)

    # -- drives of the other profiles -------------------------------------------------------------
    ctx = _DoctorContext(next(d for d in devices if d.key == "FW"), dict(rf.drive_options or {}), add)
    for side, cfg in zip("RL", rf.drives):
        own = cfg.kind.doctor_device(cfg, side, ctx)  # hal.drives.DriveProfile: its own catalogue entry
        if own is not None:
            devices.append(own)

    # -- a serial IMU -----------------------------------------------------------------------------
    if serial_imu:
        rate = rf.imu_rate_hz if hasattr(rf, "imu_rate_hz") else rf.imu.rate_hz
        dev = DeviceSpec(
            f"IMU ({rf.imu.profile})",
            f"{rf.imu.profile} serial IMU on {rf.imu.port}",
            rf.imu.profile,
            True,
            kind="serial-imu",
            info={"port": rf.imu.port, "baud": rf.imu.baud, "rate_hz": rate},
        )
        dev.messages.append(
            MsgSpec(-1, "samples", dev.key, Expect(CLOCK_DEVICE, period_s=1.0 / rate, why=f"rate_hz {rate:g}"))
        )
        devices.append(dev)
    return Catalogue(devices, by_id, sync.frame_id, codecs["Sync"], float(rf.rate_hz), status_every, db)


class _DoctorContext:
    """What a profile's ``doctor_device`` gets (hal.drives.DoctorContext)."""

    def __init__(self, fw: DeviceSpec, options: dict, add: Callable[[DeviceSpec, MsgSpec], None]) -> None:
        self.fw = fw
        self.options = options
        self.add = add
