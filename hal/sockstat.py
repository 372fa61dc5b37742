"""The OS socket under a python-can bus, and what the kernel says about it.

``SO_MEMINFO`` (``linux/sock_diag.h``) gives a socket's queue figures as an array of u32:
``SK_MEMINFO_RMEM_ALLOC`` (bytes queued for receive), ``SK_MEMINFO_RCVBUF`` (the buffer's size)
and ``SK_MEMINFO_DROPS`` (frames the kernel dropped for this socket: on a CAN_RAW socket, receive
queue overflows, the counter ``SO_RXQ_OVFL`` reports per frame and ``candump -d`` prints; on a UDP
socket also the datagrams a socket filter refused). Read outside any hot path: one system call.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

__all__ = ["raw_socket", "meminfo", "kernel_drops", "grow_rcvbuf", "MEMINFO_RMEM_ALLOC", "MEMINFO_RCVBUF"]

SO_MEMINFO = 55
SO_RCVBUFFORCE = 33
MEMINFO_RMEM_ALLOC, MEMINFO_RCVBUF, MEMINFO_DROPS = 0, 1, 8


def raw_socket(bus: Any) -> socket.socket | None:
    """The OS socket under a python-can bus (udp_multicast, socketcan), else None."""
    for path in (("_multicast", "_socket"), ("socket",)):
        obj: Any = bus
        for attr in path:
            obj = getattr(obj, attr, None)
        if isinstance(obj, socket.socket):
            return obj
    return None


def meminfo(sock: socket.socket) -> tuple[int, ...] | None:
    """The socket's ``SO_MEMINFO`` counters (queued bytes, buffer size, ..., drops), None where the
    kernel has none."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 9 * 4)
    except OSError:
        return None
    n = len(raw) // 4
    return struct.unpack(f"{n}I", raw[: n * 4]) if n > MEMINFO_DROPS else None


def kernel_drops(sock: socket.socket | None) -> int | None:
    """``SK_MEMINFO_DROPS`` of the socket since it was opened, None where unknown."""
    if sock is None:
        return None
    mi = meminfo(sock)
    return None if mi is None else mi[MEMINFO_DROPS]


def grow_rcvbuf(sock: socket.socket, nbytes: int) -> tuple[int, str]:
    """Enlarge the receive buffer: ``SO_RCVBUFFORCE`` (root, beyond ``rmem_max``), else
    ``SO_RCVBUF``. Returns (the size the kernel reports, how it was set)."""
    how = "SO_RCVBUFFORCE"
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except OSError:
        how = "SO_RCVBUF (capped by net.core.rmem_max; root lifts the cap)"
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
        except OSError:
            how = "unchanged"
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF), how
