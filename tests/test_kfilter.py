"""hal.kfilter: the BPF receive filter a NodeBus attaches to a udp_multicast socket.

The program is checked two ways: interpreted in Python on python-can's own packed frames (every
standard ID, extended frames, foreign layouts), and attached to real loopback sockets, where the
kernel must drop exactly the frames the interpreter drops.
"""

from __future__ import annotations

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from hal import kfilter as K
from hal.bus import NodeBus, open_bus, open_node_bus, unique_udp_channel

DROP_IDS = [0x000, 0x010, 0x020, 0x07F, 0x080, 0x090, 0x0FF, 0x100, 0x600, 0x604, 0x7FF]


def packed(aid: int, ext: bool = False, ts: float = 1.5) -> bytes:
    return pack_message(can.Message(arbitration_id=aid, is_extended_id=ext, data=bytes(8), timestamp=ts))


def test_layout_is_derived_from_python_can():
    lay = K.layout()
    b = packed(0x123)
    assert b[lay.id_offset : lay.id_offset + 3] == bytes([0xCD, 0x01, 0x23])
    for off, byte in lay.markers:
        assert b[off] == byte


def test_program_drops_exactly_the_listed_standard_ids():
    prog = K.drop_program(DROP_IDS, K.layout())
    for aid in range(0x800):
        verdict = K.run_program(prog, packed(aid))
        assert (verdict == K.DROP) == (aid in DROP_IDS), hex(aid)


def test_extended_frames_and_foreign_layouts_are_accepted():
    prog = K.drop_program(DROP_IDS, K.layout())
    for aid in DROP_IDS:
        assert K.run_program(prog, packed(aid, ext=True)) == K.ACCEPT  # 29-bit ID with the same value
    b = bytearray(packed(0x010))
    assert K.run_program(prog, bytes(b)) == K.DROP
    b[0] = 0x8C  # a map of another size: not python-can's layout
    assert K.run_program(prog, bytes(b)) == K.ACCEPT
    import msgpack

    # an integer timestamp shifts every field: the structural check must not match it
    other = msgpack.packb({"timestamp": 0, "arbitration_id": 0x10, "is_extended_id": False}, use_bin_type=True)
    assert K.run_program(prog, other) == K.ACCEPT


def test_bad_id_lists_are_refused():
    lay = K.layout()
    with pytest.raises(ValueError, match="11-bit"):
        K.drop_program([0x800], lay)
    with pytest.raises(ValueError, match="at most"):
        K.drop_program(range(300), lay)


def _received(rx, timeout: float = 0.3) -> list:
    out = []
    while (m := rx.recv(timeout)) is not None:
        out.append((m.arbitration_id, m.is_extended_id))
        timeout = 0.1
    return out


def test_kernel_drops_what_the_program_drops_on_a_real_socket():
    cfg = unique_udp_channel()
    sent = [
        (0x010, False),
        (0x011, False),
        (0x090, False),
        (0x091, False),
        (0x600, False),
        (0x601, False),
        (0x010, True),
        (0x7FF, False),
    ]
    with open_bus(cfg) as rx, open_bus(cfg) as tx:
        n = K.attach_drop_filter(rx, [0x010, 0x090, 0x600, 0x7FF])
        assert n > 10
        for aid, ext in sent:
            tx.send(can.Message(arbitration_id=aid, is_extended_id=ext, data=bytes(8)))
        assert _received(rx) == [(0x011, False), (0x091, False), (0x601, False), (0x010, True)]
        K.detach(rx)
        tx.send(can.Message(arbitration_id=0x010, is_extended_id=False, data=bytes(8)))
        assert _received(rx) == [(0x010, False)]


def test_nodebus_drops_own_and_ignored_ids_in_the_kernel():
    cfg = unique_udp_channel()
    with open_node_bus(cfg, tx_ids=[0x020], ignore_ids=[0x600]) as node, open_bus(cfg) as other:
        assert node.kernel_filter_state.startswith("bpf: 2 IDs")
        for _ in range(5):
            node.send(can.Message(arbitration_id=0x020, is_extended_id=False, data=bytes(8)))
        other.send(can.Message(arbitration_id=0x600, is_extended_id=False, data=bytes(8)))
        other.send(can.Message(arbitration_id=0x030, is_extended_id=False, data=bytes(8)))
        assert _received(node) == [(0x030, False)]
        assert node.own_dropped == 0  # never reached python-can, so never counted
        node.add_ignored_ids([0x030])
        assert node.kernel_filter_state.startswith("bpf: 3 IDs")
        other.send(can.Message(arbitration_id=0x030, is_extended_id=False, data=bytes(8)))
        other.send(can.Message(arbitration_id=0x031, is_extended_id=False, data=bytes(8)))
        assert _received(node) == [(0x031, False)]
        assert "kernel filter bpf" in repr(node)


def test_nodebus_without_kernel_filter_or_on_other_interfaces():
    cfg = unique_udp_channel()
    with open_node_bus(cfg, tx_ids=[0x020], kernel_filter=False) as node:
        assert node.kernel_filter_state == "off (disabled)"
    with NodeBus(can.Bus(interface="virtual", channel="twip-kfilter-test"), [0x20], [0x600]) as node:
        assert node.kernel_filter_state == "off (not udp_multicast or socketcan: VirtualBus)"
        with pytest.raises(K.KernelFilterError):
            K.attach_drop_filter(node.bus, [0x20])
