"""Bus-level fault injection for ``twip-sim``: :class:`FaultSpec` (the ``--fault SPEC`` grammar) and
:class:`FaultInjector`, which sits between the simulated devices and the bus (every frame the
:class:`~sim_bus.server.SimServer` sends passes through :meth:`FaultInjector.send`) and between the
plant/sensors and the device encoders (sensor and driver faults).

Grammar: ``KIND[:key=value[,key=value...]]`` (see :data:`FAULT_HELP`). Times are SIM time in s
(t_k = k dt; a window is ``at <= t <= at + duration``, closed, with a 1e-9 s tolerance), so a
lockstep run with faults is reproducible. All randomness comes from one ``random.Random`` per fault,
seeded from the scenario seed, the fault's position in the list and its own ``seed=``; a fault draws
only for the frames it selects inside its window.

Every fault counts what it did (``FaultInjector.counts``, ``SimStats.faults``: {spec text: counts}):
the kind's action counter (``dropped``, ``delayed``, ...), ``frames`` (selected frames, or ticks for
the sensor/driver kinds, seen inside the window), and ``first_tick`` / ``first_t_s`` of its first
action (None: it never acted). These are the ground truth a fault report compares the firmware's
detection with; the exit summary line ends with them as flat JSON (:func:`format_counts`).

Never imports ``firmware_py``.
"""

from __future__ import annotations

import json
import math
import random
from collections import deque
from functools import lru_cache
from typing import Any, Callable, Iterable

import can

from hal.e2e import e2e_crc, protect

from .devices import SIM_TX_NAMES, make_codecs

__all__ = [
    "FaultSpec",
    "FaultInjector",
    "parse_fault",
    "KINDS",
    "GROUPS",
    "NODE_FRAMES",
    "FAULT_HELP",
]

_EPS_S = 1e-9

#: Message groups accepted by ``msg=`` (besides single DBC message names; combine with ``+``).
GROUPS: dict[str, tuple[str, ...]] = {
    "feedback": ("MotorFb_R", "MotorFb_L", "ImuMotion"),
    "motorfb": ("MotorFb_R", "MotorFb_L"),
    "imu": ("ImuMotion", "ImuAccel"),
    "drive": ("DriveCmd",),
}

#: Frames of each node that ``silence:node=`` suppresses (feedback, status, heartbeat).
NODE_FRAMES: dict[str, tuple[str, ...]] = {
    "IMU": ("ImuMotion", "ImuAccel", "Heartbeat_IMU"),
    "DRV_R": ("MotorFb_R", "MotorStatus_R", "Heartbeat_DRV_R"),
    "DRV_L": ("MotorFb_L", "MotorStatus_L", "Heartbeat_DRV_L"),
    "HOST": ("DriveCmd", "Heartbeat_HOST"),
}

_COMMON = ("at", "duration", "seed")

#: kind -> (required keys, {optional key: default}, action counter)
KINDS: dict[str, tuple[tuple[str, ...], dict[str, Any], str]] = {
    "drop": (("msg",), {"rate": 1.0, "burst": 1}, "dropped"),
    "delay": (("msg", "ticks"), {"rate": 1.0}, "delayed"),
    "duplicate": (("msg",), {"rate": 1.0}, "duplicated"),
    "replay": (("msg", "age"), {"rate": 1.0}, "replayed"),
    "corrupt": (("msg",), {"rate": 1.0, "bits": 1}, "corrupted"),
    "stuck": (("msg",), {}, "stuck"),
    "silence": (("node",), {}, "silenced"),
    "flood": ((), {"id": 0x001, "rate": 1}, "flooded"),
    "imu-bias": (("rad",), {}, "biased"),
    "encoder-stuck": (("side",), {}, "stuck"),
    "driver-dead": (("side",), {}, "zeroed"),
    "drive-error": (("side",), {"bits": None}, "errored"),
}

_BUS_KINDS = ("drop", "delay", "duplicate", "replay", "corrupt", "stuck", "silence")

FAULT_HELP = (
    "Faults (--fault SPEC, repeatable; SIM time in s, window at <= t <= at+duration): "
    "SPEC = KIND[:key=value[,key=value...]]; common keys at=S (default 0), duration=S (default: to "
    "the end), seed=N (default 0). msg= is a message name sent by the simulator or a group "
    "(feedback = MotorFb_R+MotorFb_L+ImuMotion, motorfb, imu = ImuMotion+ImuAccel, drive = DriveCmd), "
    "several joined with '+'. Kinds: "
    "drop:msg=M[,rate=P][,burst=N] (each frame dropped with probability P, default 1; a drop drops N "
    "in a row); "
    "delay:msg=M,ticks=N[,rate=P] (sent N ticks later, after that tick's frames); "
    "duplicate:msg=M[,rate=P] (same bytes twice); "
    "replay:msg=M,age=N[,rate=P] (also send the frame of N ticks ago: old alive counter, valid CRC); "
    "corrupt:msg=M[,rate=P][,bits=K] (flip K of the 64 bits after E2E: the CRC fails; E2E "
    "messages only); "
    "stuck:msg=ImuMotion|MotorFb_R|MotorFb_L (signal values frozen at their value at 'at', tick, "
    "alive counter and CRC advance); "
    "silence:node=IMU|DRV_R|DRV_L|HOST (no frames, no heartbeats in the window); "
    "flood[:id=0x001][,rate=N] (N junk frames per tick on an ID unknown to the DBC); "
    "imu-bias:rad=B (extra IMU pitch bias, gyro unaffected); "
    "encoder-stuck:side=R|L (wheel position and velocity freeze); "
    "driver-dead:side=R|L (no torque applied on that wheel; frames normal, TorqueMeas = true 0); "
    "drive-error:side=R|L[,bits=N] (the drive reports an error and applies no torque: twip drives "
    "MotorStatus_<side>_Faults |= N, default the DBC's bit 'encoder error', and MotorFb State FAULT, "
    "cleared after the window; ODrive Axis_Error |= N, default ENCODER_FAILED (0.5) / MISSING_ESTIMATE "
    "(0.6), and the axis IDLE, latched until Clear_Errors as the axis's errors are; CubeMars: the reply's "
    "error code N, default ENCODER_FAULT)."
)


@lru_cache(maxsize=1)
def _codecs():
    return make_codecs()


@lru_cache(maxsize=1)
def _sim_names() -> dict[str, str]:
    """lower-case name -> DBC name, for every frame the simulator sends."""
    return {n.lower(): n for n in SIM_TX_NAMES}


def _e2e_names() -> tuple[str, ...]:
    c = _codecs()
    return tuple(n for n in _sim_names().values() if c[n].has_e2e)


# --------------------------------------------------------------------------------------------------
# the spec


def _fmt_float(v: float) -> str:
    """Shortest exact text: 10.0 -> '10', 0.2 -> '0.2' (parses back to the same float)."""
    t = repr(float(v))
    return t[:-2] if t.endswith(".0") else t


class _Bad(ValueError):
    pass


class FaultSpec:
    """One parsed ``--fault`` spec: ``kind`` and its ``items`` (key, typed value) in the given order.

    ``str(spec)`` gives the canonical spec text (``parse_fault(str(spec)) == spec``); ``spec[key]``
    the value of a key, its default if not given.
    """

    __slots__ = ("kind", "items")

    def __init__(self, kind: str, items: Iterable[tuple[str, Any]] = ()) -> None:
        self.kind = kind
        self.items = tuple(items)

    # -- parsing ------------------------------------------------------------------------------
    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """Parse ``KIND[:key=value[,key=value...]]``; ``ValueError`` (one line) on a bad spec."""
        if not isinstance(text, str):
            raise ValueError(f"fault spec must be a string, got {type(text).__name__}")
        src = text.strip()
        head, sep, tail = src.partition(":")
        kind = head.strip().lower()
        if kind not in KINDS:
            raise ValueError(f"fault {src!r}: unknown fault kind {head.strip()!r}; allowed: {', '.join(KINDS)}")
        required, optional, _ = KINDS[kind]
        allowed = required + tuple(optional) + _COMMON
        items: list[tuple[str, Any]] = []
        seen: set[str] = set()
        if sep and not tail.strip():
            raise ValueError(f"fault {src!r}: empty key list after ':'; allowed keys for {kind}: {', '.join(allowed)}")
        for part in tail.split(",") if sep else ():
            key, eq, val = part.partition("=")
            key = key.strip().lower()
            val = val.strip()
            if not eq or not key:
                raise ValueError(
                    f"fault {src!r}: {part.strip()!r} is not key=value; allowed keys for {kind}: {', '.join(allowed)}"
                )
            if key not in allowed:
                raise ValueError(f"fault {src!r}: unknown key {key!r} for {kind}; allowed: {', '.join(allowed)}")
            if key in seen:
                raise ValueError(f"fault {src!r}: key {key!r} given twice")
            seen.add(key)
            try:
                items.append((key, _parse_value(kind, key, val)))
            except _Bad as exc:
                raise ValueError(f"fault {src!r}: {key}={val!r}: {exc}") from None
        missing = [k for k in required if k not in seen]
        if missing:
            raise ValueError(f"fault {src!r}: missing key {missing[0]!r} (required for {kind}: {', '.join(required)})")
        return cls(kind, items)

    # -- access -------------------------------------------------------------------------------
    def __getitem__(self, key: str) -> Any:
        for k, v in self.items:
            if k == key:
                return v
        _, optional, _ = KINDS[self.kind]
        if key in optional:
            return optional[key]
        if key == "at":
            return 0.0
        if key == "duration":
            return None
        if key == "seed":
            return 0
        raise KeyError(key)

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default

    @property
    def at_s(self) -> float:
        return float(self["at"])

    @property
    def end_s(self) -> float:
        d = self["duration"]
        return math.inf if d is None else self.at_s + float(d)

    @property
    def action(self) -> str:
        """The name of this kind's action counter (``dropped``, ``delayed``, ...)."""
        return KINDS[self.kind][2]

    def messages(self) -> tuple[str, ...]:
        """DBC names of the frames this fault acts on (msg= expanded, node= mapped)."""
        if self.kind == "silence":
            return NODE_FRAMES[self["node"]]
        if self.kind in _BUS_KINDS:
            out: list[str] = []
            for tok in self["msg"]:
                for n in GROUPS.get(tok, (tok,)):
                    if n not in out:
                        out.append(n)
            return tuple(out)
        return ()

    # -- text ---------------------------------------------------------------------------------
    def __str__(self) -> str:
        if not self.items:
            return self.kind
        return self.kind + ":" + ",".join(f"{k}={_fmt_value(k, v)}" for k, v in self.items)

    def __repr__(self) -> str:
        return f"FaultSpec({str(self)!r})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FaultSpec):
            return NotImplemented
        return self.kind == other.kind and self.items == other.items

    def __hash__(self) -> int:
        return hash((self.kind, self.items))


def parse_fault(text: str | FaultSpec) -> FaultSpec:
    """A FaultSpec from its text (a FaultSpec is returned as is)."""
    if isinstance(text, FaultSpec):
        return text
    return FaultSpec.parse(text)


def _fmt_value(key: str, v: Any) -> str:
    if key == "msg":
        return "+".join(v)
    if key == "id":
        return f"0x{v:03X}"
    if isinstance(v, float):
        return _fmt_float(v)
    return str(v)


def _float(val: str) -> float:
    try:
        v = float(val)
    except ValueError:
        raise _Bad("not a number") from None
    if not math.isfinite(v):
        raise _Bad("must be finite")
    return v


def _int(val: str, lo: int, hi: int) -> int:
    try:
        v = int(val, 16) if val.lower().startswith("0x") else int(val, 10)
    except ValueError:
        raise _Bad(f"not an integer; allowed: {lo}..{hi}") from None
    if not lo <= v <= hi:
        raise _Bad(f"out of range; allowed: {lo}..{hi}")
    return v


def _parse_value(kind: str, key: str, val: str) -> Any:
    if not val:
        raise _Bad("empty value")
    if key == "at":
        v = _float(val)
        if v < 0:
            raise _Bad("must be >= 0 s")
        return v
    if key == "duration":
        v = _float(val)
        if v <= 0:
            raise _Bad("must be > 0 s")
        return v
    if key == "seed":
        return _int(val, 0, 2**63 - 1)
    if key == "rate":
        if kind == "flood":
            return _int(val, 1, 1000)  # frames per tick
        v = _float(val)
        if not 0.0 <= v <= 1.0:
            raise _Bad("must be a probability in [0, 1]")
        return v
    if key == "burst":
        return _int(val, 1, 10000)
    if key in ("ticks", "age"):
        return _int(val, 1, 10000)
    if key == "bits":
        if kind == "drive-error":  # the error bits or code the drive reports (checked per profile)
            return _int(val, 1, 0xFFFFFFFF)
        return _int(val, 1, 64)
    if key == "msg":
        return _parse_msg(kind, val)
    if key == "node":
        v = val.upper()
        if v not in NODE_FRAMES:
            raise _Bad(f"unknown node; allowed: {', '.join(NODE_FRAMES)}")
        return v
    if key == "side":
        v = val.upper()
        if v not in ("R", "L"):
            raise _Bad("allowed: R, L")
        return v
    if key == "id":
        v = _int(val, 0, 0x7FF)
        if v in _codecs():
            raise _Bad(f"0x{v:03X} is {_codecs()[v].name} in the DBC; flood needs an ID unknown to the DBC")
        return v
    if key == "rad":
        v = _float(val)
        if abs(v) > 1.0:
            raise _Bad("must be within +-1 rad")
        return v
    raise _Bad("unhandled key")  # pragma: no cover - KINDS and this function agree


def _parse_msg(kind: str, val: str) -> tuple[str, ...]:
    names = _sim_names()
    e2e_only = kind in ("corrupt", "stuck")
    allowed_names = _e2e_names() if e2e_only else tuple(names.values())
    out: list[str] = []
    for tok in val.split("+"):
        t = tok.strip()
        low = t.lower()
        if low in GROUPS:
            tok_n, members = low, GROUPS[low]
        elif low in names:
            tok_n = names[low]
            members = (tok_n,)
        else:
            raise _Bad(f"unknown message {t!r}; allowed: groups {', '.join(GROUPS)} or {', '.join(allowed_names)}")
        if e2e_only:
            bad = [m for m in members if m not in allowed_names]
            if bad:
                raise _Bad(
                    f"{bad[0]} carries no E2E CRC/alive counter; allowed for {kind}: groups "
                    f"{', '.join(GROUPS)} or {', '.join(allowed_names)}"
                )
        if tok_n not in out:
            out.append(tok_n)
    return tuple(out)


# --------------------------------------------------------------------------------------------------
# the injector


def _frame(aid: int, data: Any) -> can.Message:
    return can.Message(arbitration_id=aid, is_extended_id=False, data=bytearray(data), dlc=8)


class _Aliased:
    """A CodecSet lookup where some names mean another profile's codecs (FaultInjector)."""

    def __init__(self, codecs: Any, aliases: dict) -> None:
        self._codecs, self._aliases = codecs, dict(aliases)

    def __getitem__(self, name):
        c = self._aliases.get(name)
        return self._codecs[name] if c is None else c

    def __iter__(self):
        return iter(self._codecs)

    def __contains__(self, name) -> bool:
        return name in self._aliases or name in self._codecs


class _Fault:
    """Runtime state of one fault: spec, window, RNG and counters."""

    __slots__ = (
        "spec",
        "kind",
        "at_s",
        "end_s",
        "rng",
        "counts",
        "inj",
        "ids",
        # kind-specific
        "rate",
        "burst",
        "left",
        "ticks",
        "age",
        "bits",
        "hist",
        "frozen",
        "keep",
        "codec_by_id",
        "n",
        "aid",
        "side",
        "rad",
        "enc",
        "applied",
    )

    def __init__(self, spec: FaultSpec, index: int, scenario_seed: int, inj: "FaultInjector") -> None:
        self.spec = spec
        self.kind = spec.kind
        self.at_s = spec.at_s - _EPS_S
        self.end_s = spec.end_s + _EPS_S
        self.rng = random.Random(f"twip-fault:{int(scenario_seed)}:{index}:{spec.kind}:{spec['seed']}")
        self.inj = inj
        self.counts: dict[str, Any] = {
            "kind": spec.kind,
            spec.action: 0,
            "frames": 0,
            "first_tick": None,
            "first_t_s": None,
        }
        codecs = inj.codecs
        self.codec_by_id = {codecs[n].frame_id: codecs[n] for n in spec.messages()}
        self.ids = tuple(self.codec_by_id)
        k = self.kind
        self.rate = spec.get("rate", 1.0)
        self.left = 0
        if k == "drop":
            self.burst = spec["burst"]
            self.counts["drop_events"] = 0
        elif k == "delay":
            self.ticks = spec["ticks"]
        elif k == "replay":
            self.age = spec["age"]
            self.hist = {aid: deque(maxlen=self.age + 2) for aid in self.ids}
        elif k == "corrupt":
            self.bits = spec["bits"]
        elif k == "stuck":
            self.frozen: dict[int, int] = {}
            self.keep = {}
            for aid, c in self.codec_by_id.items():
                mask = 0
                for s in c.signals:
                    if s.name in (f"{c.name}_Crc", f"{c.name}_Alive", f"{c.name}_Tick"):
                        mask |= ((1 << s.length) - 1) << s.start
                self.keep[aid] = mask
        elif k == "flood":
            self.n = spec["rate"]
            self.aid = spec["id"]
        elif k in ("encoder-stuck", "driver-dead", "drive-error"):
            self.side = spec["side"]
            self.enc = None
            self.bits = spec["bits"] if k == "drive-error" else None
            self.applied = False
        elif k == "imu-bias":
            self.rad = spec["rad"]

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s <= self.end_s

    def acted(self, n: int = 1) -> None:
        c = self.counts
        c[self.spec.action] += n
        if c["first_tick"] is None:
            c["first_tick"] = self.inj.tick
            c["first_t_s"] = self.inj.t_s

    # -- bus faults: one frame in, the frames to send out ------------------------------------------
    def apply(self, m: can.Message) -> list:
        k = self.kind
        inj = self.inj
        on = self.active(inj.t_s)
        if k == "replay":
            aid = m.arbitration_id
            h = self.hist[aid]
            out = [m]
            if on:
                self.counts["frames"] += 1
                if self.rng.random() < self.rate:
                    limit = inj.tick - self.age
                    old = None
                    for tk, data in reversed(h):
                        if tk <= limit:
                            old = data
                            break
                    if old is not None:
                        out.append(_frame(aid, old))
                        self.acted()
            h.append((inj.tick, bytes(m.data)))
            return out
        if not on:
            return [m]
        self.counts["frames"] += 1
        if k == "silence":
            self.acted()
            return []
        if k == "drop":
            if self.left > 0:
                self.left -= 1
                self.acted()
                return []
            if self.rng.random() < self.rate:
                self.left = self.burst - 1
                self.counts["drop_events"] += 1
                self.acted()
                return []
            return [m]
        if k == "delay":
            if self.rng.random() < self.rate:
                inj._hold(inj.tick + self.ticks, _frame(m.arbitration_id, m.data))
                self.acted()
                return []
            return [m]
        if k == "duplicate":
            if self.rng.random() < self.rate:
                self.acted()
                return [m, _frame(m.arbitration_id, m.data)]
            return [m]
        if k == "corrupt":
            if self.rng.random() < self.rate:
                aid = m.arbitration_id
                for _ in range(1000):
                    data = bytearray(m.data)
                    for b in self.rng.sample(range(64), self.bits):
                        data[b >> 3] ^= 1 << (b & 7)
                    if e2e_crc(data, aid) != data[0]:
                        break
                self.acted()
                return [_frame(aid, data)]
            return [m]
        if k == "stuck":
            aid = m.arbitration_id
            word = int.from_bytes(m.data, "little")
            fz = self.frozen.get(aid)
            if fz is None:  # the value at 'at': this first frame passes unchanged
                self.frozen[aid] = word
                self.acted()
                return [m]
            keep = self.keep[aid]
            data = bytearray(((word & keep) | (fz & ~keep & 0xFFFFFFFFFFFFFFFF)).to_bytes(8, "little"))
            if self.codec_by_id[aid].has_e2e:
                protect(data, aid, m.data[1] & 0x0F)
            self.acted()
            return [_frame(aid, data)]
        return [m]  # pragma: no cover


class FaultInjector:
    """Applies a list of faults to one :class:`~sim_bus.server.SimServer`.

    Hooks the server calls (``sim_bus/server.py``, marked "fault injection hook"):

    * :meth:`send` for every frame instead of the bus (``out`` sends a frame on the bus);
    * :meth:`before_sample` before the sensors sample the plant at sim time ``t_s``;
    * :meth:`begin_answer` / :meth:`end_answer` around each answer to Sync (flood frames first,
      encoder-stuck on the reading; delayed frames due at this tick after the answer);
    * :meth:`torques` on the driver torques before the plant gets them (driver-dead, drive-error).

    ``drives``: the server's two drive nodes (right, left), for drive-error.

    Bus faults act in this order: silence, stuck, then the others in the order given.
    """

    def __init__(
        self,
        specs: Iterable[str | FaultSpec],
        seed: int = 0,
        codecs: Any = None,
        out: Callable[[Any], None] | None = None,
        sensors: Any = None,
        aliases: dict | None = None,
        drives: tuple | None = None,
    ) -> None:
        self.specs = tuple(parse_fault(s) for s in specs)
        self.drives = drives
        self.codecs = _codecs() if codecs is None else codecs
        if aliases:
            # a drive of another profile: its frames stand in for the twip drive's of the same
            # role (MotorFb_R -> the ODrive's Get_Encoder_Estimates, Heartbeat_DRV_R and
            # MotorStatus_R -> its Heartbeat), so the same fault specs hit them
            self.codecs = _Aliased(self.codecs, aliases)
        self.out = out if out is not None else (lambda m: None)
        self.sensors = sensors
        self.tick = -1  # the Sync tick being (or last) answered
        self.t_s = 0.0  # its sim time
        self._pending: list[tuple[int, int, can.Message]] = []
        self._seq = 0
        self.faults = [_Fault(s, i, seed, self) for i, s in enumerate(self.specs)]
        self.counts: dict[str, dict] = {}
        for i, f in enumerate(self.faults):
            label = str(f.spec)
            if label in self.counts:
                label = f"{label}#{i}"
            self.counts[label] = f.counts
        order = {"silence": 0, "stuck": 1}
        bus = sorted((f for f in self.faults if f.kind in _BUS_KINDS), key=lambda f: order.get(f.kind, 2))
        by_id: dict[int, list] = {}
        for f in bus:
            for aid in f.ids:
                by_id.setdefault(aid, []).append(f)
        self._by_id = {aid: tuple(fl) for aid, fl in by_id.items()}
        self._flood = tuple(f for f in self.faults if f.kind == "flood")
        self._bias = tuple(f for f in self.faults if f.kind == "imu-bias")
        self._enc = tuple(f for f in self.faults if f.kind == "encoder-stuck")
        self._dead = tuple(f for f in self.faults if f.kind == "driver-dead")
        self._err = tuple(f for f in self.faults if f.kind == "drive-error")
        for f in self._err:
            f.bits = _drive_error_bits(f, self.drives)
        self._tick_faults = self._bias + self._enc + self._dead
        #: IDs the injector sends that are not the simulator's own frames (register them as TX IDs)
        self.extra_tx_ids = tuple(sorted({f.aid for f in self._flood}))

    # -- frames ---------------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        fl = self._by_id.get(msg.arbitration_id)
        if fl is None:
            self.out(msg)
            return
        frames = [msg]
        for f in fl:
            nxt = []
            for m in frames:
                nxt.extend(f.apply(m))
            frames = nxt
            if not frames:
                return
        for m in frames:
            self.out(m)

    def serial(self, aid: int, buf: bytearray, n: int) -> int:
        """A serial IMU's bytes of one sample (``buf[:n]``), in the role of the frame ``aid``
        (ImuMotion): the bus faults that make sense on a byte stream, in place; returns how many
        bytes to write. silence and drop: none; stuck: the bytes of the sample at the onset again
        (a sensor that repeats itself, checksums valid); corrupt: ``bits`` random bit flips in the
        sample (its checksum may or may not catch them: an 8-bit sum). delay, duplicate, replay
        act on CAN frames only and are counted in ``frames`` but do nothing here."""
        fl = self._by_id.get(aid)
        if not fl:
            return n
        for f in fl:
            if not f.active(self.t_s):
                continue
            f.counts["frames"] += 1
            k = f.kind
            if k == "silence":
                f.acted()
                return 0
            if k == "drop":
                if f.left > 0:
                    f.left -= 1
                    f.acted()
                    return 0
                if f.rng.random() < f.rate:
                    f.left = f.burst - 1
                    f.counts["drop_events"] += 1
                    f.acted()
                    return 0
            elif k == "stuck":
                fz = f.frozen.get(aid)
                if fz is None or len(fz) != n:
                    f.frozen[aid] = bytes(buf[:n])  # the sample at 'at' passes unchanged
                else:
                    buf[:n] = fz
                f.acted()
            elif k == "corrupt":
                if f.rng.random() < f.rate:
                    for _ in range(f.bits):
                        bit = f.rng.randrange(8 * n)
                        buf[bit >> 3] ^= 1 << (bit & 7)
                    f.acted()
        return n

    def _hold(self, due_tick: int, msg: can.Message) -> None:
        self._pending.append((due_tick, self._seq, msg))
        self._seq += 1

    @property
    def pending(self) -> int:
        """Delayed frames not sent yet."""
        return len(self._pending)

    # -- ticks ----------------------------------------------------------------------------------
    def before_sample(self, t_s: float) -> None:
        self.t_s = t_s
        if self._bias and self.sensors is not None:
            self.sensors.imu_bias_extra_rad = sum(f.rad for f in self._bias if f.active(t_s))

    def begin_answer(self, tick: int, t_s: float, reading: Any) -> None:
        self.tick = tick
        self.t_s = t_s
        for f in self._flood:
            if f.active(t_s):
                rnd = f.rng.getrandbits
                for _ in range(f.n):
                    self.out(_frame(f.aid, rnd(64).to_bytes(8, "little")))
                f.counts["frames"] += f.n
                f.acted(f.n)
        for f in self._tick_faults:
            if not f.active(t_s):
                continue
            f.counts["frames"] += 1
            if f.kind == "encoder-stuck":
                names = (f"enc_{f.side.lower()}_counts", f"enc_{f.side.lower()}_rad", f"wheel_vel_{f.side.lower()}_rps")
                if f.enc is None:
                    f.enc = tuple(getattr(reading, n) for n in names)
                else:
                    for n, v in zip(names, f.enc):
                        setattr(reading, n, v)
            f.acted()
        for f in self._err:  # before the drives answer: their feedback and status carry the error
            node = self.drives[0 if f.side == "R" else 1] if self.drives else None
            if f.active(t_s):
                f.counts["frames"] += 1
                if node is not None:
                    node.set_error(f.bits, True)  # as that drive does (sim_bus.drives)
                    f.applied = True
                f.acted()
            elif f.applied and node is not None:
                node.set_error(f.bits, False)
                f.applied = False

    def end_answer(self, tick: int) -> None:
        if not self._pending:
            return
        due = [p for p in self._pending if p[0] <= tick]
        if not due:
            return
        self._pending = [p for p in self._pending if p[0] > tick]
        for _, _, m in sorted(due, key=lambda p: (p[0], p[1])):
            self.out(m)

    def torques(self, tau_r: float, tau_l: float, t_s: float) -> tuple[float, float]:
        """The torques the plant gets (a dead driver, or one in error, applies none)."""
        for f in self._dead + self._err:
            if f.active(t_s):
                if f.side == "R":
                    tau_r = 0.0
                else:
                    tau_l = 0.0
        return tau_r, tau_l

    # -- report ---------------------------------------------------------------------------------
    def report(self) -> dict[str, dict]:
        """The counts per fault (label = the spec text), with ``pending`` for delays."""
        for f in self.faults:
            if f.kind == "delay":
                f.counts["pending"] = sum(1 for p in self._pending if p[2].arbitration_id in f.ids)
        return self.counts

    def summary(self) -> str:
        return format_counts(self.report())


def _drive_error_bits(f: _Fault, drives) -> int | None:
    """The error a drive-error fault reports: its ``bits=``, else the drive's default (by name,
    from the DBCs: the emulated node says, ``error_field``); checked against the field it goes
    into. Without drives: ``bits=`` as given."""
    if not drives:
        return f.bits
    node = drives[0 if f.side == "R" else 1]
    default, limit = node.error_field(f.side)
    if f.bits is None:
        return default
    if not 1 <= f.bits <= limit:
        raise ValueError(f"fault {f.spec}: bits={f.bits}: a {node.error_kind} drive's error field holds 1..{limit}")
    return f.bits


def format_counts(counts: dict[str, dict]) -> str:
    """The summary line's fault part: ``faults={"<spec>/<counter>": value, ...}``, one-line JSON
    (flat: e.g. ``"drop:msg=feedback,rate=0.2/dropped": 183``; ``first_tick`` null = never acted)."""
    flat = {f"{label}/{k}": v for label, c in counts.items() for k, v in c.items() if k != "kind"}
    return "faults=" + json.dumps(flat, separators=(",", ":"))
