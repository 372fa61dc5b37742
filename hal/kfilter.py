"""Kernel receive filters for python-can's ``udp_multicast``: drop a node's unwanted frames in the
kernel, as SocketCAN's ``CAN_RAW_FILTER`` does for a CAN socket.

Why: every udp_multicast socket on the port gets every datagram, its own included, and python-can
filters only after ``select``, ``recvmsg``, ``msgpack`` and a ``can.Message`` per frame (about
8-10 us of CPU per frame on the CI machines; ``twip bench`` measures it). In lockstep the firmware
and the simulator would spend most of a tick receiving frames they then throw away: their own
echoes, and the simulator's truth frames, which the firmware never reads. A classic BPF program
attached to the socket (``SO_ATTACH_FILTER``) drops them before they are queued.

What the program matches: python-can packs each frame as a msgpack map whose first entries are
``timestamp`` (a float64) and ``arbitration_id`` (an int), then ``is_extended_id`` (a bool). The
program checks those structural bytes first; a datagram laid out in any other way (another
python-can version, another sender) is **accepted**, so the filter can only ever drop frames it
has positively identified: standard-ID frames whose ID is in the drop set. The layout is not
assumed: :func:`layout` derives it from ``pack_message`` of probe frames at run time and refuses
(no filter, software filtering only) if python-can packs differently. The node's own software
filter (:class:`hal.bus.NodeBus`) stays in place either way, so correctness never depends on this.

Frames dropped here are not seen by the process at all, so they are not counted by it.
"""

from __future__ import annotations

import ctypes
import os
import socket
from dataclasses import dataclass
from typing import Any, Iterable

__all__ = [
    "Layout",
    "layout",
    "drop_program",
    "attach_drop_filter",
    "detach",
    "KernelFilterError",
    "SO_ATTACH_FILTER",
    "SO_DETACH_FILTER",
    "UDP_HEADER_B",
]

SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)  # asm-generic/socket.h
SO_DETACH_FILTER = getattr(socket, "SO_DETACH_FILTER", 27)
UDP_HEADER_B = 8  # a UDP socket's filter sees the datagram from its UDP header on

# classic BPF opcodes (linux/filter.h, linux/bpf_common.h)
_LD_B_ABS = 0x30  # A = byte at k
_LD_H_ABS = 0x28  # A = big-endian 16-bit at k
_JEQ_K = 0x15  # pc += (A == k) ? jt : jf
_JGE_K = 0x35  # pc += (A >= k) ? jt : jf
_RET_K = 0x06
_JA = 0x05  # pc += k
ACCEPT = 0xFFFFFFFF  # keep the whole datagram
DROP = 0

_MSGPACK_FALSE = 0xC2
_MAX_IDS = 200  # conditional jump offsets are 8 bits


class KernelFilterError(Exception):
    """No kernel filter could be attached (reason in the message); software filtering still works."""


@dataclass(frozen=True)
class Layout:
    """Payload offsets of python-can's packed frame: fixed marker bytes, where the ID starts,
    and the distance from the end of the ID to the ``is_extended_id`` bool."""

    markers: tuple  # ((offset, byte), ...) that every frame of this layout has
    id_offset: int
    ext_after_id: int


class _Filter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class _Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_Filter))]


def _pack(arbitration_id: int, is_extended_id: bool = False) -> bytes:
    import can
    from can.interfaces.udp_multicast.utils import pack_message

    return pack_message(
        can.Message(arbitration_id=arbitration_id, is_extended_id=is_extended_id, data=bytes(8), timestamp=1234.5)
    )


def _id_bytes(i: int) -> bytes:
    """msgpack's encoding of a non-negative int below 65536 (positive fixint, uint8, uint16)."""
    if i < 0x80:
        return bytes([i])
    if i < 0x100:
        return bytes([0xCC, i])
    return bytes([0xCD, i >> 8, i & 0xFF])


def layout() -> Layout:
    """Derive the layout from python-can's own ``pack_message``; raise KernelFilterError if frames
    are not packed as the program expects (the ID's encoding at one fixed offset for all three
    int widths, the same bytes before it, the ``is_extended_id`` bool a fixed distance after)."""
    try:
        probes = {i: _pack(i) for i in (0x10, 0x90, 0x600)}
        ext = _pack(0x600, True)
    except Exception as exc:  # noqa: BLE001 - no msgpack, no udp_multicast: no filter
        raise KernelFilterError(f"cannot pack a probe frame: {exc}") from None
    first = probes[0x10]
    id_off = first.find(b"arbitration_id")
    if id_off < 0:
        raise KernelFilterError("python-can's packed frame has no 'arbitration_id' key")
    id_off += len("arbitration_id")
    prefix = first[:id_off]
    ext_after = None
    for i, b in probes.items():
        enc = _id_bytes(i)
        if b[:id_off] != prefix or b[id_off : id_off + len(enc)] != enc:
            raise KernelFilterError(f"python-can packs ID 0x{i:X} in an unexpected layout")
        rest = b[id_off + len(enc) :]
        key = rest.find(b"is_extended_id")
        if key < 0:
            raise KernelFilterError("python-can's packed frame has no 'is_extended_id' key")
        d = key + len("is_extended_id")
        if rest[d] != _MSGPACK_FALSE or (ext_after is not None and d != ext_after):
            raise KernelFilterError("python-can's is_extended_id is not where the filter expects it")
        ext_after = d
    if ext_after is None:
        raise KernelFilterError("python-can packed no frame to find is_extended_id in")
    if ext[id_off + 3 + ext_after] == _MSGPACK_FALSE:
        raise KernelFilterError("an extended frame's is_extended_id does not differ from a standard one's")
    if len(prefix) > 64:
        raise KernelFilterError("python-can's packed frame starts with an unexpectedly long prefix")
    # markers: every byte before the ID that is not the timestamp's value (which varies per frame)
    ts_key = prefix.find(b"timestamp")
    ts_val = ts_key + len("timestamp")
    if ts_key < 0 or prefix[ts_val] != 0xCB:  # msgpack float64, 8 bytes follow
        raise KernelFilterError("python-can's timestamp is not packed as a float64")
    # markers: the map header, the timestamp's float64 tag and the arbitration_id key's header
    key_hdr = id_off - len("arbitration_id") - 1
    markers = ((0, prefix[0]), (ts_val, 0xCB), (key_hdr, prefix[key_hdr]))
    return Layout(markers=markers, id_offset=id_off, ext_after_id=ext_after)


def drop_program(ids: Iterable[int], lay: Layout) -> list:
    """Classic BPF for a UDP socket: DROP standard frames whose ID is in ``ids`` (0..0x7FF), ACCEPT
    everything else (other layouts, extended frames, other IDs). Returns (code, jt, jf, k) tuples.

    Written with symbolic labels, resolved at the end::

            check the layout's marker bytes         (any mismatch: ACCEPT)
            A = first byte of the ID; A >= 0x80 ? MULTI : FIX
      FIX:  is_extended_id False? (else ACCEPT); A = ID; A == id ? DROP ...; ACCEPT
      MULTI: A == 0xCC ? U8 : (A == 0xCD ? U16 : ACCEPT)
      U8:   is_extended_id False?; A = byte after 0xCC; A == id ? DROP ...; ACCEPT
      U16:  is_extended_id False?; A = big-endian 16 bits after 0xCD; A == id ? DROP ...; ACCEPT
    """
    ids = sorted({int(i) for i in ids})
    if any(not 0 <= i <= 0x7FF for i in ids):
        raise ValueError("kernel filters take standard 11-bit IDs only")
    if len(ids) > _MAX_IDS:
        raise ValueError(f"at most {_MAX_IDS} IDs")
    base = UDP_HEADER_B
    io = base + lay.id_offset
    code: list = []  # [opcode, jt, jf, k]; jt/jf (or k for JA) may be a label name
    labels: dict = {}

    def label(name: str) -> None:
        labels[name] = len(code)

    def emit(op: int, jt: Any = 0, jf: Any = 0, k: Any = 0) -> None:
        code.append([op, jt, jf, k])

    for off, byte in lay.markers:
        emit(_LD_B_ABS, k=base + off)
        emit(_JEQ_K, 0, "ACCEPT", byte)
    emit(_LD_B_ABS, k=io)
    emit(_JGE_K, "MULTI", 0, 0x80)
    for name, lo, hi, width in (("FIX", 0, 0x80, 1), ("U8", 0x80, 0x100, 2), ("U16", 0x100, 0x800, 3)):
        if name == "U8":
            label("MULTI")
            emit(_JEQ_K, 0, 1, 0xCC)
            emit(_JA, k="U8")
            emit(_JEQ_K, "U16", "ACCEPT", 0xCD)
        label(name)
        emit(_LD_B_ABS, k=io + width + lay.ext_after_id)
        emit(_JEQ_K, 0, "ACCEPT", _MSGPACK_FALSE)
        if width == 1:
            emit(_LD_B_ABS, k=io)
        elif width == 2:
            emit(_LD_B_ABS, k=io + 1)
        else:
            emit(_LD_H_ABS, k=io + 1)
        for i in ids:
            if lo <= i < hi:
                emit(_JEQ_K, "DROP", 0, i)
        emit(_JA, k="ACCEPT")
    label("ACCEPT")
    emit(_RET_K, k=ACCEPT)
    label("DROP")
    emit(_RET_K, k=DROP)
    out = []
    for pc, (op, jt, jf, k) in enumerate(code):
        if op == _JA:
            k = labels[k] - pc - 1 if isinstance(k, str) else k
        jt = labels[jt] - pc - 1 if isinstance(jt, str) else jt
        jf = labels[jf] - pc - 1 if isinstance(jf, str) else jf
        if not (0 <= jt <= 255 and 0 <= jf <= 255):
            raise ValueError("too many IDs for 8-bit BPF jumps")
        out.append((op, jt, jf, k))
    return out


def run_program(prog: list, payload: bytes) -> int:
    """Interpret ``prog`` on a datagram ``payload`` (with a zero UDP header in front), as the
    kernel would: for tests, and to check a program before attaching it."""
    pkt = bytes(UDP_HEADER_B) + bytes(payload)
    a = 0
    pc = 0
    while True:
        code, jt, jf, k = prog[pc]
        if code == _LD_B_ABS:
            if k >= len(pkt):
                return DROP  # the kernel aborts the program on an out-of-bounds load
            a = pkt[k]
        elif code == _LD_H_ABS:
            if k + 2 > len(pkt):
                return DROP
            a = (pkt[k] << 8) | pkt[k + 1]
        elif code == _JEQ_K:
            pc += jt if a == k else jf
        elif code == _JGE_K:
            pc += jt if a >= k else jf
        elif code == _JA:
            pc += k
        elif code == _RET_K:
            return k
        else:
            raise ValueError(f"opcode 0x{code:X} not interpreted")
        pc += 1


def _fprog_bytes(prog: list) -> tuple[bytes, Any]:
    arr = (_Filter * len(prog))(*[_Filter(*p) for p in prog])
    fp = _Prog(len(prog), arr)
    return ctypes.string_at(ctypes.addressof(fp), ctypes.sizeof(fp)), arr  # keep arr alive


def _sock_of(bus: Any) -> socket.socket:
    fd = bus.fileno()
    if not isinstance(fd, int) or fd < 0:
        raise KernelFilterError("the bus has no socket file descriptor")
    return socket.socket(fileno=os.dup(fd))  # same open socket; closing the dup leaves it open


def attach_drop_filter(bus: Any, ids: Iterable[int]) -> int:
    """Attach (or replace) a drop filter for ``ids`` on a python-can ``udp_multicast`` bus;
    returns the program's length. Raises KernelFilterError where it cannot (another interface,
    no ``SO_ATTACH_FILTER``, an unexpected python-can packing)."""
    if type(bus).__name__ != "UdpMulticastBus":
        raise KernelFilterError(f"{type(bus).__name__} is not python-can's UdpMulticastBus")
    prog = drop_program(ids, layout())
    blob, keep = _fprog_bytes(prog)
    s = _sock_of(bus)
    try:
        s.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, blob)
    except OSError as exc:
        raise KernelFilterError(f"SO_ATTACH_FILTER refused: {exc.strerror or exc}") from None
    finally:
        s.close()
        del keep
    return len(prog)


def detach(bus: Any) -> None:
    """Remove the kernel filter (ignores a bus that has none)."""
    s = _sock_of(bus)
    try:
        s.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
    except OSError:
        pass
    finally:
        s.close()
