"""DBC-compiled fast codecs: the per-frame hot path, with no cantools call per frame.

At start-up, :class:`CodecSet` compiles every message of a cantools database into a
:class:`MessageCodec` whose ``encode_into`` / ``encode`` / ``decode`` functions are generated
Python source specialised to that message's layout (the same technique as
``collections.namedtuple``): constants are inlined, a frame is one 64-bit integer, packed with a
pre-bound ``struct.Struct('<Q').pack_into`` into a preallocated buffer and unpacked with
``int.from_bytes(data, 'little')``.

Numerics match cantools (the reference the tests hold us to):

* encode: ``raw = round((value - offset) / scale)`` (``round(value)`` for identity signals), i.e.
  Python's round-half-to-even, exactly as cantools' ``numeric_scaled_to_raw``;
* decode: ``raw * scale + offset`` (``raw`` as an int for identity signals), as cantools'
  ``raw_to_scaled``.

Out-of-range values (``range_mode``):

* ``"clamp"`` (default, hot path): a value whose rounded raw would leave the signal's raw range
  (the DBC [min|max], intersected with the bit width) is clamped to the nearest end; NaN encodes
  as raw 0 (or the raw minimum when 0 is outside the range). Each such signal adds one to
  ``codec.clamps``. Nothing is raised.
* ``"raise"``: :class:`EncodeRangeError` for a value outside [min|max] with cantools' strict
  tolerance (``abs(scale) * 1e-6``) and for NaN.

Supported layouts: classic 8-byte frames, little-endian (Intel) integer signals, no
multiplexing. Anything else raises :class:`CodecError` when compiling.

``decode`` writes into the codec's preallocated ``values`` list and returns that same list:
copy it if you need to keep a frame's values past the next decode of the same message.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import can

__all__ = [
    "CodecError",
    "EncodeRangeError",
    "DecodeLengthError",
    "SignalLayout",
    "MessageCodec",
    "CodecSet",
    "FRAME_LENGTH",
]

FRAME_LENGTH = 8
_RANGE_MODES = ("clamp", "raise")


class CodecError(Exception):
    """A message layout this codec does not support (raised when compiling)."""


class EncodeRangeError(ValueError):
    """A physical value outside its signal's [min|max] (``range_mode="raise"``)."""


class DecodeLengthError(ValueError):
    """A frame whose payload is not 8 bytes long."""


@dataclass(frozen=True)
class SignalLayout:
    """Precomputed layout of one signal (all that the generated code needs)."""

    name: str
    index: int
    start: int  # LSB bit position in the little-endian 64-bit frame word
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    identity: bool  # scale == 1 and offset == 0: raw ints pass through
    raw_min: int  # clamp range (DBC range intersected with the bit range)
    raw_max: int
    mask: int
    unit: str | None
    choices: Mapping[int, str] | None

    @property
    def bit_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def bit_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    def to_physical(self, raw: int) -> float | int:
        """Physical value of a raw int (the generated decode's formula)."""
        if self.identity:
            return raw
        return raw * self.scale + self.offset if self.offset else raw * self.scale


def _num(x: float | int) -> str:
    """Exact source literal of a number (repr round-trips floats)."""
    if isinstance(x, bool):
        return str(int(x))
    if isinstance(x, int):
        return str(x)
    if math.isfinite(x) and x == int(x) and abs(x) < 2**53:
        return repr(float(x))
    return repr(x)


def _layout_signal(message: Any, signal: Any, index: int) -> SignalLayout:
    where = f"message {message.name} (0x{message.frame_id:X}), signal {signal.name}"
    if signal.byte_order != "little_endian":
        raise CodecError(f"{where}: big-endian (Motorola) signals are not supported")
    conv = signal.conversion
    if conv.is_float:
        raise CodecError(f"{where}: float signals are not supported")
    if getattr(signal, "multiplexer_ids", None) or getattr(signal, "is_multiplexer", False):
        raise CodecError(f"{where}: multiplexed signals are not supported")
    start, length = signal.start, signal.length
    if length < 1 or start < 0 or start + length > 64:
        raise CodecError(f"{where}: bits {start}..{start + length - 1} outside an 8-byte frame")
    scale, offset = conv.scale, conv.offset
    if scale == 0:
        raise CodecError(f"{where}: scale 0")
    signed = bool(signal.is_signed)
    bit_min = -(1 << (length - 1)) if signed else 0
    bit_max = (1 << (length - 1)) - 1 if signed else (1 << length) - 1
    identity = scale == 1 and offset == 0

    def raw_of(phys: float) -> int:
        return round(conv.numeric_scaled_to_raw(phys))

    def phys_of(raw: int) -> float:
        return raw * scale + offset

    tol = abs(scale) * 1e-6
    lo, hi = bit_min, bit_max
    mn, mx = signal.minimum, signal.maximum
    if mn is not None or mx is not None:
        # Raws of the physical range ends, moved inward where rounding put them outside.
        if mn is not None and mx is not None:
            a, b = sorted((raw_of(mn), raw_of(mx)))
        elif mn is not None:
            a, b = (raw_of(mn), bit_max) if scale > 0 else (bit_min, raw_of(mn))
        else:
            a, b = (bit_min, raw_of(mx)) if scale > 0 else (raw_of(mx), bit_min)

        def inside(raw: int) -> bool:
            p = phys_of(raw)
            return (mn is None or p >= mn - tol) and (mx is None or p <= mx + tol)

        while a <= b and not inside(a):
            a += 1
        while b >= a and not inside(b):
            b -= 1
        lo, hi = max(lo, a), min(hi, b)
    if lo > hi:
        raise CodecError(f"{where}: range [{mn}|{mx}] has no raw value in {length} bits")
    return SignalLayout(
        name=signal.name,
        index=index,
        start=start,
        length=length,
        signed=signed,
        scale=scale,
        offset=offset,
        minimum=mn,
        maximum=mx,
        identity=identity,
        raw_min=lo,
        raw_max=hi,
        mask=(1 << length) - 1,
        unit=signal.unit,
        choices=dict(conv.choices) if conv.choices else None,
    )


def _gen_source(name: str, sigs: Sequence[SignalLayout], range_mode: str) -> str:
    """Python source of the specialised encode/decode functions of one message."""
    args = ", ".join(f"v{s.index}" for s in sigs)
    enc: list[str] = []
    if range_mode == "clamp":
        enc.append("    c = 0")
    for s in sigs:
        i = s.index
        if s.identity:
            enc.append(f"    x = v{i}")
        elif s.offset:
            enc.append(f"    x = (v{i} - {_num(s.offset)}) / {_num(s.scale)}")
        else:
            enc.append(f"    x = v{i} / {_num(s.scale)}")
        if range_mode == "clamp":
            nan_raw = 0 if s.raw_min <= 0 <= s.raw_max else s.raw_min
            if s.identity:
                # an int in range is its own raw value (what round() would return): the tick
                # counters, modes, flags and E2E fields take this branch
                enc += [
                    f"    if x.__class__ is int and {s.raw_min} <= x <= {s.raw_max}:",
                    f"        r{i} = x",
                ]
            enc += [
                f"    {'elif' if s.identity else 'if'} x >= {_num(s.raw_max + 0.5)}:",
                f"        r{i} = {s.raw_max}; c += 1",
                f"    elif x <= {_num(s.raw_min - 0.5)}:",
                f"        r{i} = {s.raw_min}; c += 1",
                "    elif x == x:",
                f"        r{i} = round(x)",
                "    else:",
                f"        r{i} = {nan_raw}; c += 1",
            ]
        else:
            tol = abs(s.scale) * 1e-6
            lo = s.to_physical(s.raw_min) if s.minimum is None else s.minimum
            hi = s.to_physical(s.raw_max) if s.maximum is None else s.maximum
            enc += [
                f"    if not ({_num(lo - tol)} <= v{i} <= {_num(hi + tol)}):",
                f"        _range_error({i}, v{i})",
                f"    r{i} = round(x)",
            ]
    if range_mode == "clamp":
        enc += ["    if c:", "        codec.clamps += c"]

    # after a clamp, unsigned raws lie in [raw_min, raw_max], a subset of [0, 2^len): no mask
    def field_of(s: SignalLayout) -> str:
        r = f"r{s.index}" if range_mode == "clamp" and not s.signed else f"(r{s.index} & {s.mask:#x})"
        return f"({r} << {s.start})" if s.start else r

    word = " | ".join(field_of(s) for s in sigs) or "0"

    dec: list[str] = []
    raw_dec: list[str] = []
    for s in sigs:
        i = s.index
        shifted = f"(w >> {s.start})" if s.start else "w"
        # the top field has nothing above it to mask off
        field = shifted if s.start + s.length == 64 else f"({shifted} & {s.mask:#x})"
        if s.signed:
            sb = 1 << (s.length - 1)
            raw = f"(({field} ^ {sb:#x}) - {sb:#x})"
        else:
            raw = field
        raw_dec.append(f"    rv[{i}] = {raw}")
        if s.identity:
            dec.append(f"    v[{i}] = {raw}")
        elif s.offset:
            dec.append(f"    v[{i}] = {raw} * {_num(s.scale)} + {_num(s.offset)}")
        else:
            dec.append(f"    v[{i}] = {raw} * {_num(s.scale)}")

    raw_enc = (
        " | ".join(
            f"((r{s.index} & {s.mask:#x}) << {s.start})" if s.start else f"(r{s.index} & {s.mask:#x})" for s in sigs
        )
        or "0"
    )
    rargs = ", ".join(f"r{s.index}" for s in sigs)
    src = [
        f"# generated codec of message {name}",
        f"def encode_into(buf, {args}):" if args else "def encode_into(buf):",
        *enc,
        f"    _pack_into(buf, 0, {word})",
        "",
        f"def encode({args}):" if args else "def encode():",
        *[line for line in enc],
        f"    _pack_into(_data, 0, {word})",
        "    return _msg",
        "",
        f"def encode_raw_into(buf, {rargs}):" if rargs else "def encode_raw_into(buf):",
        f"    _pack_into(buf, 0, {raw_enc})",
        "",
        "def decode(data):",
        "    if len(data) != 8:",
        "        _length_error(data)",
        "    w = _from_bytes(data, 'little')",
        "    v = values",
        *dec,
        "    return v",
        "",
        "def decode_raw(data):",
        "    if len(data) != 8:",
        "        _length_error(data)",
        "    w = _from_bytes(data, 'little')",
        "    rv = raw_values",
        *raw_dec,
        "    return rv",
        "",
    ]
    return "\n".join(src)


class MessageCodec:
    """Compiled codec of one message.

    Hot-path attributes (generated functions, bound to this codec's preallocated state):

    * ``encode_into(buf, *values)``: physical values in ``signal_names`` order into ``buf`` (a
      writable 8-byte buffer such as a ``bytearray``);
    * ``encode(*values) -> can.Message``: the same into this codec's reusable ``msg.data``, returns
      ``msg`` (the same object every call: send it before encoding again);
    * ``decode(data) -> list``: fills and returns ``values`` (the same list every call);
    * ``encode_raw_into(buf, *raws)`` / ``decode_raw(data) -> raw_values``: raw integers (masked to
      their bit width, two's complement for signed signals), no scaling and no range handling.
    """

    __slots__ = (
        "name",
        "frame_id",
        "is_extended_id",
        "length",
        "signals",
        "signal_names",
        "index",
        "values",
        "raw_values",
        "msg",
        "clamps",
        "range_mode",
        "cycle_time",
        "senders",
        "crc_index",
        "alive_index",
        "source",
        "encode_into",
        "encode",
        "encode_raw_into",
        "decode",
        "decode_raw",
        "_message",
    )

    def __init__(self, message: Any, range_mode: str = "clamp") -> None:
        if range_mode not in _RANGE_MODES:
            raise ValueError(f"range_mode must be one of {_RANGE_MODES}, not {range_mode!r}")
        where = f"message {message.name} (0x{message.frame_id:X})"
        if message.is_multiplexed():
            raise CodecError(f"{where}: multiplexed messages are not supported")
        if getattr(message, "is_container", False):
            raise CodecError(f"{where}: container messages are not supported")
        if getattr(message, "is_fd", False):
            raise CodecError(f"{where}: CAN FD messages are not supported")
        if message.length != FRAME_LENGTH:
            raise CodecError(f"{where}: length {message.length}, only 8-byte frames are supported")
        sigs = tuple(_layout_signal(message, s, i) for i, s in enumerate(message.signals))
        used = 0
        for s in sigs:
            bits = ((1 << s.length) - 1) << s.start
            if used & bits:
                raise CodecError(f"{where}: signal {s.name} overlaps another signal")
            used |= bits

        self._message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended_id: bool = bool(message.is_extended_frame)
        self.length: int = FRAME_LENGTH
        self.signals: tuple[SignalLayout, ...] = sigs
        self.signal_names: tuple[str, ...] = tuple(s.name for s in sigs)
        self.index: dict[str, int] = {s.name: s.index for s in sigs}
        self.values: list = [0] * len(sigs)
        self.raw_values: list = [0] * len(sigs)
        self.msg = can.Message(
            arbitration_id=self.frame_id,
            is_extended_id=self.is_extended_id,
            data=bytearray(FRAME_LENGTH),
            dlc=FRAME_LENGTH,
        )
        self.clamps: int = 0
        self.range_mode = range_mode
        self.cycle_time: int | None = message.cycle_time
        self.senders: tuple[str, ...] = tuple(message.senders or ())
        self.crc_index, self.alive_index = self._e2e_fields(where)

        self.source = _gen_source(self.name, sigs, range_mode)
        ns: dict[str, Any] = {
            "_pack_into": struct.Struct("<Q").pack_into,
            "_from_bytes": int.from_bytes,
            "_data": self.msg.data,
            "_msg": self.msg,
            "values": self.values,
            "raw_values": self.raw_values,
            "codec": self,
            "_range_error": self._range_error,
            "_length_error": self._length_error,
            "round": round,
        }
        exec(compile(self.source, f"<codec {self.name}>", "exec"), ns)  # noqa: S102 - generated
        self.encode_into = ns["encode_into"]
        self.encode = ns["encode"]
        self.encode_raw_into = ns["encode_raw_into"]
        self.decode = ns["decode"]
        self.decode_raw = ns["decode_raw"]

    def require_fields(self, *names: str) -> None:
        """Check that ``decode`` returns exactly these signals in this order (names without the
        message prefix: ``"State"`` for ``MotorFb_R_State``), so that a caller may unpack the
        decoded values into named variables: ``_crc, _alive, state, ... = codec.decode(data)``.

        :raises CodecError: naming the message and both orders, when the DBC differs.
        """
        prefix = self.name + "_"
        have = tuple(n[len(prefix) :] if n.startswith(prefix) else n for n in self.signal_names)
        if have != tuple(names):
            raise CodecError(
                f"message {self.name}: signals are {', '.join(have)} in the DBC; the code unpacks {', '.join(names)}"
            )

    # --- E2E layout -------------------------------------------------------------------------------
    def _e2e_fields(self, where: str) -> tuple[int | None, int | None]:
        crc = self.index.get(f"{self.name}_Crc")
        alive = self.index.get(f"{self.name}_Alive")
        if crc is None and alive is None:
            return None, None
        if crc is None or alive is None:
            raise CodecError(f"{where}: E2E needs both {self.name}_Crc and {self.name}_Alive")
        c, a = self.signals[crc], self.signals[alive]
        if (c.start, c.length, c.signed) != (0, 8, False) or not c.identity:
            raise CodecError(f"{where}: {c.name} must be unsigned 0|8 (byte 0)")
        if (a.start, a.length, a.signed) != (8, 4, False) or not a.identity:
            raise CodecError(f"{where}: {a.name} must be unsigned 8|4 (low nibble of byte 1)")
        return crc, alive

    @property
    def has_e2e(self) -> bool:
        """True when the frame carries ``<name>_Crc`` (byte 0) and ``<name>_Alive`` (bits 8..11)."""
        return self.crc_index is not None

    # --- errors raised from generated code ---------------------------------------------------------
    def _range_error(self, i: int, value: Any) -> None:
        s = self.signals[i]
        raise EncodeRangeError(
            f"{self.name}.{s.name} = {value!r} outside [{s.minimum}|{s.maximum}] {s.unit or ''}".rstrip()
        )

    def _length_error(self, data: Any) -> None:
        raise DecodeLengthError(f"{self.name}: {len(data)}-byte payload, expected {FRAME_LENGTH}")

    # --- convenience (not for the hot path) --------------------------------------------------------
    def get_raw(self, data: Any, signal: str | int) -> int:
        """Raw integer of one signal in ``data``."""
        s = self.signals[signal if isinstance(signal, int) else self.index[signal]]
        r = (int.from_bytes(data, "little") >> s.start) & s.mask
        if s.signed and r >> (s.length - 1):
            r -= 1 << s.length
        return r

    def set_raw(self, buf: bytearray, signal: str | int, raw: int) -> None:
        """Write one signal's raw integer into ``buf`` in place (masked to its width)."""
        s = self.signals[signal if isinstance(signal, int) else self.index[signal]]
        w = int.from_bytes(buf, "little")
        w = (w & ~(s.mask << s.start)) | ((raw & s.mask) << s.start)
        buf[:FRAME_LENGTH] = w.to_bytes(FRAME_LENGTH, "little")

    def _physical(self, s: SignalLayout, value: Any) -> Any:
        if isinstance(value, str) or hasattr(value, "value") and not isinstance(value, (int, float)):
            if s.choices is None:
                raise TypeError(f"{s.name} has no value table, got {value!r}")
            key = str(value)
            for raw, label in s.choices.items():
                if str(label) == key:
                    return s.to_physical(raw)
            raise KeyError(f"{s.name}: no choice {key!r}")
        return value

    def encode_dict(self, values: Mapping[str, Any], buf: bytearray | None = None) -> bytearray:
        """Encode a ``{signal: value}`` mapping (choice names allowed); every signal required."""
        missing = [n for n in self.signal_names if n not in values]
        if missing:
            raise KeyError(f"{self.name}: missing signals {missing}")
        unknown = set(values) - set(self.signal_names)
        if unknown:
            raise KeyError(f"{self.name}: unknown signals {sorted(unknown)}")
        out = bytearray(FRAME_LENGTH) if buf is None else buf
        self.encode_into(out, *(self._physical(s, values[s.name]) for s in self.signals))
        return out

    def decode_dict(self, data: Any, choices: bool = False) -> dict[str, Any]:
        """Decode into a new dict; with ``choices=True`` enum raws become their value-table names."""
        vals = self.decode(data)
        out: dict[str, Any] = {}
        for s, v in zip(self.signals, vals):
            if choices and s.choices is not None:
                raw = self.raw_of(s, v)
                out[s.name] = s.choices.get(raw, v)
            else:
                out[s.name] = v
        return out

    @staticmethod
    def raw_of(s: SignalLayout, value: float) -> int:
        return value if s.identity else round((value - s.offset) / s.scale)

    def __repr__(self) -> str:
        return f"<MessageCodec {self.name} 0x{self.frame_id:03X} {len(self.signals)} signals>"


class CodecSet:
    """Codecs of every message of a database, compiled once.

    ``by_name[name]`` and ``by_id[frame_id]`` give the :class:`MessageCodec`; iteration is in frame
    ID order.
    """

    def __init__(self, db: Any, range_mode: str = "clamp", names: Iterable[str] | None = None) -> None:
        wanted = None if names is None else set(names)
        messages = [m for m in db.messages if wanted is None or m.name in wanted]
        if wanted is not None:
            absent = wanted - {m.name for m in messages}
            if absent:
                raise KeyError(f"messages not in the database: {sorted(absent)}")
        codecs = [MessageCodec(m, range_mode) for m in sorted(messages, key=lambda m: m.frame_id)]
        self.db = db
        self.range_mode = range_mode
        self.codecs: tuple[MessageCodec, ...] = tuple(codecs)
        self.by_name: dict[str, MessageCodec] = {c.name: c for c in codecs}
        self.by_id: dict[int, MessageCodec] = {c.frame_id: c for c in codecs}

    @classmethod
    def from_dbc(cls, path: Any = None, range_mode: str = "clamp") -> "CodecSet":
        """Load ``path`` (default: the repository's DBC) and compile it."""
        from .dbc import default_database, load_database

        return cls(default_database() if path is None else load_database(path), range_mode)

    def __getitem__(self, key: str | int) -> MessageCodec:
        return self.by_id[key] if isinstance(key, int) else self.by_name[key]

    def __iter__(self):
        return iter(self.codecs)

    def __len__(self) -> int:
        return len(self.codecs)

    def __contains__(self, key: object) -> bool:
        return key in self.by_name or key in self.by_id

    @property
    def clamps(self) -> int:
        """Total clamp count of all codecs."""
        return sum(c.clamps for c in self.codecs)
