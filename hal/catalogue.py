"""What a device says it puts on the bus, for ``twip doctor``: its messages, how often each should
come, which signals carry its state and errors, and how to judge them.

The doctor (tools/doctor.py) builds the catalogue of a robot file from these types: the twip
nodes from the twip DBC itself, every other drive from its profile
(:meth:`hal.drives.DriveProfile.doctor_device`). A profile describes its device here, and hooks
its own judgement into the :class:`DeviceSpec` (``judge_signal``, ``judge_device``, ``hint``), so
that the doctor never asks which profile a device has.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

__all__ = [
    "TOLERANCE",
    "MIN_EXPECTED_FRAMES",
    "CLOCK_SYNC",
    "CLOCK_WALL",
    "CLOCK_DEVICE",
    "CLOCK_DEVICE_HB",
    "CLOCK_REPLY",
    "Expect",
    "MsgSpec",
    "DeviceSpec",
    "Judgement",
    "bit_names",
    "value_names",
    "bits_text",
]

#: a measured rate may be off the expected one by this fraction (plus one frame's worth of counting
#: over the window). Wrong configurations are factors (encoder_rate_ms 10 instead of 2, heartbeat
#: 1000 ms instead of 100, status every 10 ticks instead of 5), far outside; a loaded Linux host's
#: scheduling delays (tens of ms now and then) and the phase of the window stay well inside.
TOLERANCE = 0.20
#: fewer expected frames than this in the window: the rate is shown, not judged
MIN_EXPECTED_FRAMES = 5

CLOCK_SYNC = "sync"  # answers the firmware's Sync: counted per tick
CLOCK_WALL = "wall"  # the sender's wall clock
CLOCK_DEVICE = "device"  # the device's own clock (wall on a robot; the simulator's clock in the emulation)
CLOCK_DEVICE_HB = "device-heartbeat"  # as CLOCK_DEVICE, and repeated on the wall clock by the emulation
CLOCK_REPLY = "reply"  # one per command received (CubeMars)


@dataclass
class Expect:
    """How often a message should come. ``clock`` one of the CLOCK_* names; ``period_ticks`` (Sync
    ticks, CLOCK_SYNC and CLOCK_REPLY) or ``period_s`` (the others); ``why`` says where from."""

    clock: str
    period_ticks: float | None = None
    period_s: float | None = None
    why: str = ""


@dataclass
class MsgSpec:
    frame_id: int
    name: str
    device: str
    expect: Expect | None = None
    role: str = "other"  # feedback, heartbeat, status, command, other
    codec: Any = None  # hal.codec.MessageCodec (None: the frame is not decoded)
    watch: tuple = ()  # signal names whose raw values are counted (states, errors)
    #: (name, byte index) of raw payload bytes counted like watched signals (a CubeMars reply's
    #: motor ID in byte 0)
    watch_bytes: tuple = ()


class Judgement(Protocol):
    """Where a device's verdicts go: a problem (the doctor's exit 1, for a device the robot file
    expects) or a note."""

    def problem(self, text: str) -> None: ...
    def note(self, text: str) -> None: ...


#: judge_signal(dev, signal, {raw: count}, last raw, frames heard, judgement, state) -> handled
SignalJudge = Callable[["DeviceSpec", str, dict, Any, int, Judgement, dict], bool]
#: judge_device(dev, count_of(frame ID), Sync frames heard, frames heard of it, judgement, rows) ->
#: its status instead of "present"/"missing", or None
DeviceJudge = Callable[["DeviceSpec", Callable[[int], int], int, int, Judgement, list], "str | None"]
#: hint(dev, unknown ID, lengths heard, first bytes heard) -> a note on what it may be, or None
UnknownHint = Callable[["DeviceSpec", int, dict, Any], "str | None"]


@dataclass
class DeviceSpec:
    key: str  # what the report calls it: DRV_R, "ODrive node 3", "CubeMars motor 6", IMU, FW, ...
    what: str  # the profile and role: "twip drive R", "odrive-0.5 drive L", ...
    profile: str
    expected: bool
    messages: list = field(default_factory=list)
    kind: str = "twip"  # twip (a node of the twip DBC), serial-imu, or the profile's own word
    side: str | None = None
    info: dict = field(default_factory=dict)
    #: the profile's judgement of its watched signals, of the device as a whole, and its hint for
    #: an unknown ID that may be this device misconfigured (None: the doctor's own rules only)
    judge_signal: SignalJudge | None = None
    judge_device: DeviceJudge | None = None
    hint: UnknownHint | None = None


#: "bit4 encoder error" in a bit field's DBC comment (MotorStatus_*_Faults has no value table)
BIT_RE = re.compile(r"\bbit\s?(\d+)\s+([A-Za-z][A-Za-z ]*?)\s*(?=[,.;]|$)")


def bit_names(signal: Any) -> dict[int, str]:
    """``{bit mask: name}`` of a bit-field signal whose DBC comment lists its bits as ``bitN name``
    (MotorStatus_*_Faults: "bit4 encoder error, ..."); empty when the comment has none."""
    text = getattr(signal, "comment", None) or ""
    return {1 << int(m.group(1)): m.group(2).strip() for m in BIT_RE.finditer(text)}


def value_names(message: Any, signal: str) -> dict[int, str]:
    """``{raw value: name}`` of a signal's ``VAL_`` table."""
    sig = message.get_signal_by_name(signal)
    return {int(k): str(v) for k, v in (sig.choices or {}).items()}


def bits_text(value: int, names: dict[int, str]) -> str:
    """A bit field by the names of its bits (value tables and comments); bits without a name in hex."""
    parts = []
    rest = int(value)
    for bit, name in sorted(names.items()):
        if bit and bit & (bit - 1) == 0 and rest & bit:
            parts.append(name)
            rest &= ~bit
    if rest:
        parts.append(f"0x{rest:X} (no name in the DBC)")
    return ", ".join(parts) if parts else "none"
