"""Open a python-can bus from configuration; transports, run isolation and own-echo filtering.

Configuration follows python-can's own conventions, resolved by python-can itself
(``can.Bus`` / ``can.util.load_config``): explicit arguments > ``can.rc`` > the environment
(``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` as a JSON dict of further
keyword arguments, e.g. ``{"port": 43200}``) > config files (``~/can.conf``, ``/etc/can.conf``,
``~/.can``, ``~/.canrc``). Only when none of these names an interface does :func:`open_bus` fall
back to :func:`default_transport`.

Transports: ``socketcan`` (``can0``, ``vcan0``) where the kernel has CAN; ``udp_multicast`` between
processes on one machine (what CI uses here: the kernel has no CAN); ``virtual`` in one process;
``slcan`` for USB-serial adapters.

udp_multicast facts (python-can 4.6, checked on this machine):

* It needs ``msgpack`` (python-can's ``multicast`` extra: ``pip install 'python-can[multicast]'``).
* Every bus binds the UDP *port* on all addresses with ``SO_REUSEPORT``, and Linux delivers a
  group's datagrams to every socket bound to that port that any socket on the host joined
  (``IP_MULTICAST_ALL``), so a different group alone does **not** isolate two runs: the port has
  to differ. :func:`unique_udp_channel` gives a fresh group *and* port.
* Frames stay on the host: groups are IPv6 interface-local scope (``ff11::/16``; the kernel never
  sends them out of a non-loopback interface and sends no MLD reports for them), with
  ``hop_limit=0``. Where IPv6 is missing, IPv4 ``239.255.x.y`` with TTL 0 is used (the kernel
  loops TTL-0 multicast back locally and never transmits it; only IGMP joins are seen on the
  link).
* A node receives its own frames back (``receive_own_messages=False`` is python-can's default but
  not honoured by this interface, and ``True`` raises). :class:`NodeBus` drops frames whose ID is
  in the node's own TX set and counts them.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import socket
import time
import weakref
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping

import can

if TYPE_CHECKING:
    from can.typechecking import CanFilter

from .sockstat import kernel_drops, raw_socket

__all__ = [
    "BusConfig",
    "BusOpenError",
    "open_bus",
    "open_node_bus",
    "default_transport",
    "vcan_available",
    "unique_udp_channel",
    "NodeBus",
    "open_buses",
    "DEFAULT_UDP_GROUP_V6",
    "DEFAULT_UDP_GROUP_V4",
    "DEFAULT_UDP_PORT",
]

#: Default udp_multicast group (IPv6 interface-local scope; "twip" in hex) and port.
DEFAULT_UDP_GROUP_V6 = "ff11::7477:6970:0:1"
DEFAULT_UDP_GROUP_V4 = "239.255.116.119"
DEFAULT_UDP_PORT = 43200

_SYS_NET = Path("/sys/class/net")

#: errnos of a send the kernel refuses for want of queue space (the frame was not sent)
_REFUSED = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK})


# --------------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class BusConfig:
    """One bus: python-can interface, channel, bitrate and further keyword arguments (``extra``).

    ``None`` fields are left to python-can's configuration search. ``extra`` is stored as a sorted
    tuple of pairs so that the config stays hashable; pass a dict.
    """

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    extra: Any = field(default=())

    def __post_init__(self) -> None:
        items = self.extra.items() if isinstance(self.extra, Mapping) else self.extra
        object.__setattr__(self, "extra", tuple(sorted((str(k), v) for k, v in items)))

    @property
    def kwargs(self) -> dict[str, Any]:
        return dict(self.extra)

    def as_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus`` (only the fields that are set)."""
        out = {k: v for k, v in self.extra if v is not None}
        for k in ("interface", "channel", "bitrate"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out

    def replace(self, **changes: Any) -> "BusConfig":
        return dataclasses.replace(self, **changes)

    def to_env(self) -> dict[str, str]:
        """Environment variables that make python-can (e.g. in a subprocess) open this bus."""
        env: dict[str, str] = {}
        if self.interface is not None:
            env["CAN_INTERFACE"] = str(self.interface)
        if self.channel is not None:
            env["CAN_CHANNEL"] = str(self.channel)
        if self.bitrate is not None:
            env["CAN_BITRATE"] = str(self.bitrate)
        if self.extra:
            env["CAN_CONFIG"] = json.dumps(dict(self.extra))
        return env

    def describe(self) -> str:
        parts = [f"interface={self.interface}", f"channel={self.channel}"]
        if self.bitrate is not None:
            parts.append(f"bitrate={self.bitrate}")
        parts += [f"{k}={v}" for k, v in self.extra]
        return " ".join(parts)


class BusOpenError(Exception):
    """A bus could not be opened. ``str()`` is one human-readable line."""

    def __init__(self, interface: Any, channel: Any, reason: str) -> None:
        self.interface = interface
        self.channel = channel
        self.reason = reason
        super().__init__(f"cannot open CAN bus interface={interface} channel={channel}: {reason}")


def _reason(exc: BaseException) -> str:
    """One line: the exception's message plus the innermost OS reason found in its chain."""
    text = str(exc) or type(exc).__name__
    os_err: OSError | None = None
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError):
            os_err = e
        elif str(e) and str(e) not in text:
            text = f"{text}: {e}"
        e = e.__cause__ or e.__context__
    if os_err is not None:
        if os_err.strerror and os_err.strerror not in text:
            text = f"{text}: {os_err.strerror}" if text != type(exc).__name__ else os_err.strerror
        name = errno.errorcode.get(os_err.errno) if isinstance(os_err.errno, int) else None
        if name and name not in text:
            text = f"{text} ({name})"
    if "msgpack not installed" in text:
        text += " (udp_multicast needs python-can[multicast])"
    if "EAFNOSUPPORT" in text:
        text += " (kernel has no CAN support)"
    return " ".join(text.split())


# --------------------------------------------------------------------------------------------------
# transports


def vcan_available(name: str = "vcan0") -> tuple[bool, str]:
    """Whether SocketCAN interface ``name`` exists and is up; ``(False, reason)`` otherwise."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no AF_CAN sockets"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False, "kernel has no CAN support"
        return False, f"cannot create a CAN socket: {exc.strerror or exc}"
    else:
        s.close()
    dev = _SYS_NET / name
    if not dev.exists():
        return False, (
            f"{name} does not exist (modprobe vcan; ip link add dev {name} type vcan; ip link set up {name})"
        )
    try:
        flags = int((dev / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        flags = 1
    if not flags & 0x1:  # IFF_UP
        return False, f"{name} is down (ip link set up {name})"
    return True, f"{name} is up"


@lru_cache(maxsize=1)
def _ipv6_multicast_ok() -> bool:
    """Whether this host can join an interface-local IPv6 multicast group."""
    if not socket.has_ipv6:
        return False
    try:
        s = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    except OSError:
        return False
    try:
        s.bind(("::", 0))
        req = socket.inet_pton(socket.AF_INET6, DEFAULT_UDP_GROUP_V6) + (0).to_bytes(4, "little")
        s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, req)
        return True
    except OSError:
        return False
    finally:
        s.close()


def _udp_config(group_v6: str, group_v4: str, port: int) -> BusConfig:
    group = group_v6 if _ipv6_multicast_ok() else group_v4
    return BusConfig("udp_multicast", group, None, {"port": port, "hop_limit": 0})


def default_transport() -> BusConfig:
    """``socketcan`` on ``vcan0`` where it exists and is up, else ``udp_multicast`` kept on
    this host (default group and port)."""
    if vcan_available("vcan0")[0]:
        return BusConfig("socketcan", "vcan0")
    return _udp_config(DEFAULT_UDP_GROUP_V6, DEFAULT_UDP_GROUP_V4, DEFAULT_UDP_PORT)


def _free_udp_port() -> int:
    """A UDP port no socket on this host has bound right now (the kernel's choice)."""
    fam = socket.AF_INET6 if _ipv6_multicast_ok() else socket.AF_INET
    with socket.socket(fam, socket.SOCK_DGRAM) as s:
        s.bind(("::" if fam == socket.AF_INET6 else "", 0))
        return s.getsockname()[1]


def unique_udp_channel(seed: Any = None) -> BusConfig:
    """A udp_multicast config with its own group and port, for one isolated run.

    ``seed=None``: a port the kernel reports free now (ephemeral range) and a random group.
    With a seed (any str/int): a deterministic group and a port in 20000..31999 derived from it,
    so that cooperating processes can compute the same channel; different seeds collide with
    probability about 1/12000. The port is what isolates (see the module docstring).
    """
    if seed is None:
        port = _free_udp_port()
        tag = int.from_bytes(os.urandom(4), "little")
    else:
        h = zlib.crc32(repr(seed).encode()) & 0xFFFFFFFF
        port = 20000 + h % 12000
        tag = zlib.crc32(b"twip-group:" + repr(seed).encode()) & 0xFFFFFFFF
    hi, lo = tag >> 16, tag & 0xFFFF
    v6 = f"ff11::7477:6970:{hi:x}:{lo:x}"
    v4 = f"239.255.{hi & 0xFF}.{(lo & 0xFF) or 1}"
    return _udp_config(v6, v4, port)


# --------------------------------------------------------------------------------------------------
# opening

_OPEN: "weakref.WeakSet[Any]" = weakref.WeakSet()


def open_buses() -> list[Any]:
    """Buses opened by :func:`open_bus` that are not shut down yet (for leak checks in tests)."""
    return [b for b in list(_OPEN) if not getattr(b, "_is_shutdown", False)]


def _interface_unset(exc: BaseException) -> bool:
    # python-can's load_config raises CanInterfaceNotImplementedError('Unknown interface type
    # "None"') when no source names an interface.
    return isinstance(exc, can.CanInterfaceNotImplementedError) and '"None"' in str(exc)


def open_bus(config: BusConfig | None = None, **overrides: Any) -> can.BusABC:
    """Open a python-can bus.

    ``overrides`` (``interface=``, ``channel=``, ``bitrate=``, ``config_context=`` to select a
    config-file section, any interface keyword) take
    precedence over ``config``; what neither sets is resolved by python-can (``can.rc``,
    ``CAN_*`` environment variables, config files); if nothing names an interface,
    :func:`default_transport` is used.

    :raises BusOpenError: with one line naming interface, channel and the OS reason.
    """
    explicit = config.as_kwargs() if config is not None else {}
    explicit.update({k: v for k, v in overrides.items() if v is not None})
    context = explicit.pop("config_context", None)
    try:
        resolved = dict(can.util.load_config(config=dict(explicit), context=context))
    except Exception as exc:  # noqa: BLE001 - every failure becomes one BusOpenError line
        if not _interface_unset(exc):
            raise BusOpenError(explicit.get("interface"), explicit.get("channel"), _reason(exc)) from None
        resolved = None
    if resolved is None:
        kwargs = {**default_transport().as_kwargs(), **explicit}
    else:
        kwargs = explicit
        if context is not None:
            kwargs["config_context"] = context
    iface = kwargs.get("interface", (resolved or {}).get("interface"))
    chan = kwargs.get("channel", (resolved or {}).get("channel"))
    try:
        bus = can.Bus(**kwargs)
    except Exception as exc:  # noqa: BLE001
        raise BusOpenError(iface, chan, _reason(exc)) from None
    _OPEN.add(bus)
    return bus


def open_node_bus(
    config: BusConfig | None = None,
    tx_ids: Iterable[int] = (),
    *,
    ignore_ids: Iterable[int] = (),
    kernel_filter: bool = True,
    read_ids: Iterable[int] | None = None,
    **overrides: Any,
) -> "NodeBus":
    """:func:`open_bus` wrapped in a :class:`NodeBus` that drops the node's own TX IDs (and
    ``ignore_ids``, in the kernel where it can; on socketcan only ``read_ids`` pass the kernel)."""
    return NodeBus(open_bus(config, **overrides), tx_ids, ignore_ids, kernel_filter, read_ids)


# --------------------------------------------------------------------------------------------------
# own-echo filtering


class NodeBus:
    """A bus as seen by one node: ``recv`` drops frames whose ID is in ``tx_ids``.

    On udp_multicast a node hears its own frames; CAN gives every ID a single sender, so a frame
    with one of the node's own TX IDs is its own echo. Dropped frames are counted in
    ``own_dropped``; the remaining timeout keeps running while echoes are dropped. The wrapped bus
    is ``.bus``; ``shutdown`` and context management pass through. The recv path adds no
    allocation beyond python-can's own ``Message``.

    ``send`` passes through and counts each frame sent per ID in ``tx_counts`` (:meth:`tx_report`).
    A frame the kernel refuses (``ENOBUFS``: the interface's transmit queue is full, as a real
    ``can0`` gives when the bus is slower than its senders; or python-can's "Transmit buffer
    full") is not sent: ``send`` returns False and counts it in ``tx_refused`` per ID instead of
    raising, so the caller knows which frame did not go out and decides what that means (the
    firmware faults after a run of refused torque commands). Any other send error raises.

    Receive filters, in the kernel where the transport has one, never deciding alone what a node
    accepts (its software checks stay in place):

    * ``read_ids``: the IDs the node reads. On socketcan they become the socket's
      ``CAN_RAW_FILTER`` (python-can's ``set_filters``: one exact-match filter per ID), so
      nothing else (another node's frames, a flood on an unknown ID) reaches the process; the
      kernel does not count what a filter rejects. A CAN_RAW socket never receives its own frames
      (``CAN_RAW_RECV_OWN_MSGS`` off, python-can's default), so ``own_dropped`` stays 0 there.
    * ``tx_ids`` and ``ignore_ids`` on udp_multicast (with ``kernel_filter``, the default): a BPF
      program (:mod:`hal.kfilter`) drops them before python-can sees them.

    ``kernel_filter_state`` says which filter is in place; :meth:`kernel_drops` reads the kernel's
    drop counter of the socket (receive queue overflows; on UDP also what the BPF filter dropped).
    """

    __slots__ = (
        "bus",
        "tx_ids",
        "ignore_ids",
        "read_ids",
        "own_dropped",
        "use_kernel_filter",
        "kernel_filter_state",
        "tx_counts",
        "tx_refused",
        "_drops0",
        "pre_filter_dropped",
        "__weakref__",
    )

    def __init__(
        self,
        bus: can.BusABC,
        tx_ids: Iterable[int] = (),
        ignore_ids: Iterable[int] = (),
        kernel_filter: bool = True,
        read_ids: Iterable[int] | None = None,
    ) -> None:
        self.bus = bus
        self.tx_ids: frozenset[int] = frozenset(int(i) for i in tx_ids)
        self.ignore_ids: frozenset[int] = frozenset(int(i) for i in ignore_ids)
        self.read_ids: frozenset[int] | None = None if read_ids is None else frozenset(int(i) for i in read_ids)
        self.own_dropped = 0
        self.tx_counts: dict[int, int] = {}  # frames handed to the bus without error, per arbitration ID
        self.tx_refused: dict[int, int] = {}  # frames the kernel refused (ENOBUFS), per arbitration ID
        self.use_kernel_filter = bool(kernel_filter)
        self.kernel_filter_state = "off"
        self.pre_filter_dropped = 0  # socketcan: frames queued before the filter was set, discarded
        self._drops0 = kernel_drops(raw_socket(bus))
        self._refilter()

    def _refilter(self) -> None:
        if not self.use_kernel_filter:
            self.kernel_filter_state = "off (disabled)"
            return
        kind = type(self.bus).__name__
        if kind == "SocketcanBus":
            self._socketcan_filter()
            return
        if kind != "UdpMulticastBus":
            self.kernel_filter_state = f"off (not udp_multicast or socketcan: {kind})"
            return
        from . import kfilter

        ids = self.tx_ids | self.ignore_ids
        try:
            if not ids:
                kfilter.detach(self.bus)
                self.kernel_filter_state = "off (nothing to drop)"
                return
            n = kfilter.attach_drop_filter(self.bus, ids)
        except (kfilter.KernelFilterError, ValueError, OSError) as exc:
            self.kernel_filter_state = f"off ({exc})"
            return
        self.kernel_filter_state = f"bpf: {len(ids)} IDs dropped in the kernel ({n} instructions)"

    def _socketcan_filter(self) -> None:
        read = self.read_ids
        if read is None:
            self.kernel_filter_state = "off (socketcan: no read set given; own frames are not delivered)"
            return
        read = read - self.tx_ids
        filters: list[CanFilter] = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(read)]
        if not filters:  # an empty CAN_RAW_FILTER would accept nothing at all: say so instead
            self.kernel_filter_state = "off (socketcan: empty read set)"
            return
        self.bus.set_filters(filters)
        if getattr(self.bus, "_is_filtered", False):
            # python-can binds the socket before it sets the filter: what another sender (a flood)
            # put in the queue in between is not this node's; discarded, counted, and the kernel's
            # drop counter starts again from here (set up before the node runs)
            while self.bus.recv(0.0) is not None:
                self.pre_filter_dropped += 1
            self._drops0 = kernel_drops(raw_socket(self.bus))
            self.kernel_filter_state = f"can_filters: {len(filters)} IDs accepted in the kernel (CAN_RAW_FILTER)"
            if self.pre_filter_dropped:
                self.kernel_filter_state += f"; {self.pre_filter_dropped} frames queued before it discarded"
        else:  # python-can fell back to software filtering (it logs why)
            self.kernel_filter_state = f"software: CAN_RAW_FILTER refused, {len(filters)} IDs matched by python-can"

    def add_tx_ids(self, ids: Iterable[int]) -> None:
        self.tx_ids = self.tx_ids | frozenset(int(i) for i in ids)
        self._refilter()

    def add_ignored_ids(self, ids: Iterable[int]) -> None:
        """IDs this node never reads (dropped in the kernel where a kernel filter is attached)."""
        self.ignore_ids = self.ignore_ids | frozenset(int(i) for i in ids)
        self._refilter()

    def set_read_ids(self, ids: Iterable[int]) -> None:
        """The IDs this node reads (the kernel's accept list on socketcan)."""
        self.read_ids = frozenset(int(i) for i in ids)
        self._refilter()

    def kernel_drops(self) -> int | None:
        """Frames the kernel dropped for this socket since it was opened (``SO_MEMINFO``), None
        where the transport has no such counter."""
        now = kernel_drops(raw_socket(self.bus))
        if now is None or self._drops0 is None:
            return None
        return now - self._drops0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        bus = self.bus
        own = self.tx_ids
        msg = bus.recv(timeout)
        if msg is None or msg.arbitration_id not in own:
            return msg
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self.own_dropped += 1
            if deadline is None:
                msg = bus.recv(None)
            else:
                left = deadline - time.monotonic()
                msg = bus.recv(left if left > 0.0 else 0.0)
            if msg is None or msg.arbitration_id not in own:
                return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> bool:
        """Send, and count the frame in ``tx_counts`` once python-can has accepted it: the node's
        own word on what it put on the bus, which the run's record is checked against
        (docs/record.md). A frame the kernel refuses for want of queue space is counted in
        ``tx_refused`` and False is returned; any other error raises (and is not counted)."""
        try:
            self.bus.send(msg, timeout)
        except can.CanOperationError as exc:
            if exc.error_code not in _REFUSED and not (exc.error_code is None and "buffer full" in str(exc)):
                raise
            i = msg.arbitration_id
            c = self.tx_refused
            c[i] = c.get(i, 0) + 1
            return False
        i = msg.arbitration_id
        c = self.tx_counts
        c[i] = c.get(i, 0) + 1
        return True

    def tx_report(self) -> dict[str, int]:
        """``tx_counts`` keyed by the ID in hex (``"0x10"``), as the nodes print it in their status."""
        return {f"0x{i:X}": n for i, n in sorted(self.tx_counts.items())}

    def refused_report(self) -> dict[str, int]:
        """``tx_refused`` keyed by the ID in hex: frames the kernel refused, never on the bus."""
        return {f"0x{i:X}": n for i, n in sorted(self.tx_refused.items())}

    def fileno(self) -> int:
        return self.bus.fileno()

    def shutdown(self) -> None:
        self.bus.shutdown()

    @property
    def channel_info(self) -> str:
        """python-can's channel_info, or where it has none ("unknown" on udp_multicast) the
        transport's own address: ``udp_multicast GROUP port PORT``."""
        info = getattr(self.bus, "channel_info", None)
        if info and info != "unknown":
            return info
        mc = getattr(self.bus, "_multicast", None)
        if mc is not None and getattr(mc, "group", None):
            return f"udp_multicast {mc.group} port {mc.port}"
        return info or type(self.bus).__name__

    def __enter__(self) -> "NodeBus":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    def __iter__(self):
        while True:
            msg = self.recv(1.0)
            if msg is not None:
                yield msg

    def __repr__(self) -> str:
        ids = ",".join(f"0x{i:X}" for i in sorted(self.tx_ids))
        return (
            f"<NodeBus {self.channel_info} own=[{ids}] dropped={self.own_dropped} "
            f"kernel filter {self.kernel_filter_state}>"
        )
