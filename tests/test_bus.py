"""hal.bus: configuration, transports (virtual, udp_multicast across processes, socketcan where
the kernel has it), run isolation, own-echo filtering and clean open errors."""

from __future__ import annotations

import dataclasses
import os
import select
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import can
import pytest

from hal.bus import (
    BusConfig,
    BusOpenError,
    NodeBus,
    default_transport,
    open_bus,
    open_buses,
    open_node_bus,
    unique_udp_channel,
    vcan_available,
)
from hal.codec import CodecSet
from hal.e2e import E2EChecker, E2EProtector, E2EStatus

REPO = Path(__file__).resolve().parent.parent
CODECS = CodecSet.from_dbc()
VCAN_OK, VCAN_REASON = vcan_available("vcan0")


@pytest.fixture(autouse=True)
def clean_can_config(monkeypatch, tmp_path):
    """No CAN_* variables or user config files from the machine leak into these tests."""
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    yield


def virtual_cfg() -> BusConfig:
    return BusConfig("virtual", f"twip-test-{uuid.uuid4().hex}")


# --- configuration --------------------------------------------------------------------------


def test_bus_config_is_frozen_and_hashable():
    cfg = BusConfig("udp_multicast", "ff11::1", None, {"port": 5000, "hop_limit": 0})
    assert cfg.kwargs == {"port": 5000, "hop_limit": 0}
    assert cfg == BusConfig("udp_multicast", "ff11::1", None, {"hop_limit": 0, "port": 5000})
    assert hash(cfg) == hash(BusConfig("udp_multicast", "ff11::1", None, {"hop_limit": 0, "port": 5000}))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.channel = "x"  # type: ignore[misc]
    assert cfg.as_kwargs() == {"interface": "udp_multicast", "channel": "ff11::1", "port": 5000, "hop_limit": 0}
    assert cfg.replace(channel="ff11::2").channel == "ff11::2"


def test_environment_config(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    with open_bus() as bus:
        assert isinstance(bus, can.interfaces.virtual.VirtualBus) and bus.channel_id == "from-env"
    # explicit config beats the environment, overrides beat the config
    with open_bus(BusConfig("virtual", "explicit")) as bus:
        assert bus.channel_id == "explicit"
    with open_bus(BusConfig("virtual", "explicit"), channel="override") as bus:
        assert bus.channel_id == "override"


def test_config_file_and_context(monkeypatch, tmp_path):
    (tmp_path / ".canrc").write_text(
        "[default]\ninterface = virtual\nchannel = from-file\n\n[twip]\ninterface = virtual\nchannel = ctx\n"
    )
    with open_bus() as bus:
        assert bus.channel_id == "from-file"
    with open_bus(config_context="twip") as bus:
        assert bus.channel_id == "ctx"
    monkeypatch.setenv("CAN_CHANNEL", "env-wins")
    with open_bus() as bus:
        assert bus.channel_id == "env-wins"


def test_falls_back_to_default_transport():
    expected = default_transport()
    if not VCAN_OK:
        assert expected.interface == "udp_multicast" and expected.kwargs["hop_limit"] == 0
    with open_bus() as bus:
        kind = {"udp_multicast": "UdpMulticastBus", "socketcan": "SocketcanBus"}[expected.interface]
        assert type(bus).__name__ == kind


def test_open_buses_tracks_shutdown():
    bus = open_bus(virtual_cfg())
    assert bus in open_buses()
    bus.shutdown()
    assert bus not in open_buses()


# --- open errors ----------------------------------------------------------------------------


def _one_line_error(**kw) -> BusOpenError:
    with pytest.raises(BusOpenError) as ei:
        open_bus(**kw)
    err = ei.value
    assert "\n" not in str(err)
    assert err.__suppress_context__  # no chained traceback of python-can internals
    return err


def test_bogus_interface_is_a_clear_error():
    err = _one_line_error(interface="bogus", channel="x")
    assert str(err).startswith("cannot open CAN bus interface=bogus channel=x: ")
    assert "Unknown interface" in str(err)


def test_missing_serial_port_is_a_clear_error(tmp_path):
    port = str(tmp_path / "ttyNOPE")
    err = _one_line_error(interface="slcan", channel=port)
    assert port in str(err) and "No such file" in str(err)


@pytest.mark.skipif(VCAN_OK, reason="vcan0 exists here")
def test_socketcan_without_vcan0_is_a_clear_error():
    err = _one_line_error(interface="socketcan", channel="vcan0")
    assert "interface=socketcan channel=vcan0" in str(err)
    if VCAN_REASON == "kernel has no CAN support":
        assert "EAFNOSUPPORT" in str(err) and "no CAN support" in str(err)


def test_vcan_available_reports_a_reason():
    ok, reason = vcan_available("vcan0")
    assert isinstance(ok, bool) and reason
    if not Path("/sys/class/net/vcan0").exists():
        assert not ok
    ok2, reason2 = vcan_available("twipnope0")
    assert not ok2 and ("no CAN support" in reason2 or "does not exist" in reason2)


# --- virtual: in-process round trip -----------------------------------------------------------


def test_virtual_round_trip_of_a_protected_frame():
    cfg = virtual_cfg()
    cmd = CODECS["MotorCmd_R"]
    with open_node_bus(cfg, tx_ids=[cmd.frame_id]) as fw, open_node_bus(cfg, tx_ids=[0x030]) as drv:
        tx, rx = E2EProtector(cmd), E2EChecker(cmd)
        for k in range(5):
            msg = cmd.encode(0, 0, 1, 0.25 * k, k)
            tx.protect(msg.data)
            fw.send(msg)
            got = drv.recv(1.0)
            assert got is not None and got.arbitration_id == cmd.frame_id and got.dlc == 8
            assert rx.check(got.data) in (E2EStatus.INITIAL, E2EStatus.OK)
            vals = CODECS.by_id[got.arbitration_id].decode(got.data)
            assert vals[3] == pytest.approx(0.25 * k) and vals[4] == k
        assert rx.counts[E2EStatus.OK] == 4
        assert fw.recv(0.05) is None  # virtual honours receive_own_messages=False


# --- udp_multicast: isolation, echo, two processes ---------------------------------------------


def test_unique_udp_channels():
    a, b = unique_udp_channel(), unique_udp_channel()
    assert a.interface == "udp_multicast" and a.kwargs["hop_limit"] == 0
    assert a.channel != b.channel
    assert a.channel.startswith(("ff11:", "239.255."))
    assert unique_udp_channel("run-42") == unique_udp_channel("run-42")
    s1, s2 = unique_udp_channel("run-42"), unique_udp_channel("run-43")
    assert (s1.channel, s1.kwargs["port"]) != (s2.channel, s2.kwargs["port"])
    assert 20000 <= s1.kwargs["port"] < 32000


def test_two_unique_channels_do_not_hear_each_other():
    c1, c2 = unique_udp_channel(), unique_udp_channel()
    with open_bus(c1) as a, open_bus(c2) as b, open_bus(c1) as c:
        a.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        got = c.recv(2.0)
        assert got is not None and got.arbitration_id == 0x123
        assert b.recv(0.2) is None


def test_udp_echoes_own_frames_and_nodebus_drops_them():
    """The software path (kernel filter off): echoes reach python-can and NodeBus counts them."""
    cfg = unique_udp_channel()
    with open_bus(cfg) as raw, open_node_bus(cfg, tx_ids=[0x010], kernel_filter=False) as node, open_bus(cfg) as other:
        assert node.kernel_filter_state.startswith("off")
        # python-can's udp_multicast delivers a bus's own frames back to it
        raw.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
        echo = raw.recv(2.0)
        assert echo is not None and echo.arbitration_id == 0x7FF
        assert node.recv(2.0).arbitration_id == 0x7FF  # another node's frame passes
        other.recv(2.0)
        for _ in range(5):
            node.send(can.Message(arbitration_id=0x010, data=bytes(8), is_extended_id=False))
        t0 = time.monotonic()
        assert node.recv(0.3) is None  # only own echoes arrived
        assert 0.25 <= time.monotonic() - t0 < 2.0
        assert node.own_dropped == 5
        other.send(can.Message(arbitration_id=0x030, data=bytes(8), is_extended_id=False))
        got = node.recv(2.0)
        assert got is not None and got.arbitration_id == 0x030


def test_to_env_reaches_python_can(monkeypatch):
    cfg = unique_udp_channel()
    with open_bus(cfg) as a:
        for k, v in cfg.to_env().items():
            monkeypatch.setenv(k, v)
        loaded = can.util.load_config()
        assert loaded["interface"] == "udp_multicast" and loaded["port"] == cfg.kwargs["port"]
        with open_bus() as b:
            a.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
            got = b.recv(2.0)
            assert got is not None and got.arbitration_id == 0x100


CHILD = textwrap.dedent(
    """
    import sys, time
    from hal.bus import open_node_bus
    from hal.codec import CodecSet
    from hal.e2e import E2EProtector
    n = int(sys.argv[1])
    cs = CodecSet.from_dbc()
    sync, fb = cs["Sync"], cs["MotorFb_R"]
    bus = open_node_bus(None, tx_ids=[fb.frame_id])  # from CAN_INTERFACE/CAN_CHANNEL/CAN_CONFIG
    tx = E2EProtector(fb)
    try:
        print("ready", flush=True)
        deadline = time.monotonic() + 20
        done = 0
        while done < n and time.monotonic() < deadline:
            m = bus.recv(0.5)
            if m is None or m.arbitration_id != sync.frame_id:
                continue
            tick = sync.decode(m.data)[0]
            out = fb.encode(0, 0, 1, tick * 10, 0.01 * tick, tick & 0xFF)
            tx.protect(out.data)
            bus.send(out)
            done += 1
        print("done", done, bus.own_dropped, bus.kernel_filter_state.split(":")[0], flush=True)
    finally:
        bus.shutdown()
    """
)


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    r, _, _ = select.select([proc.stdout], [], [], timeout)
    if not r:
        raise TimeoutError(f"child said nothing in {timeout} s")
    return proc.stdout.readline().strip()


@pytest.mark.bus
def test_udp_multicast_lockstep_between_two_processes():
    """A child process plays the right motor driver: it answers each Sync with MotorFb_R."""
    n = 100
    cfg = unique_udp_channel()
    sync, fb = CODECS["Sync"], CODECS["MotorFb_R"]
    env = {**os.environ, **cfg.to_env(), "PYTHONPATH": str(REPO)}
    with open_node_bus(cfg, tx_ids=[sync.frame_id], kernel_filter=False) as fw:
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(n)],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert _readline(proc, 20.0) == "ready"
            rx = E2EChecker(fb)
            t0 = time.perf_counter()
            for k in range(n):
                fw.send(sync.encode(k, 2000))
                deadline = time.monotonic() + 2.0
                while True:
                    m = fw.recv(max(0.0, deadline - time.monotonic()))
                    assert m is not None, f"no feedback for tick {k}"
                    if m.arbitration_id == fb.frame_id:
                        break
                assert rx.check(m.data) in (E2EStatus.INITIAL, E2EStatus.OK)
                vals = fb.decode(m.data)
                assert vals[3] == k * 10 and vals[5] == k & 0xFF
                assert vals[4] == pytest.approx(0.01 * k)
            rtt = (time.perf_counter() - t0) / n
            line = _readline(proc, 10.0)
            assert line.split()[:2] == ["done", str(n)]
            # the child's kernel filter dropped its own echoes before python-can saw them; the
            # parent (kernel filter off) dropped and counted its own
            assert line.split()[2:] == ["0", "bpf"]
            assert fw.own_dropped == n and rx.counts[E2EStatus.OK] == n - 1
            assert proc.wait(10) == 0, proc.stderr.read()
            assert rtt < 0.05
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            proc.stdout.close()
            proc.stderr.close()


# --- socketcan where the kernel has CAN ----------------------------------------------------------


@pytest.mark.socketcan
@pytest.mark.parametrize("channel", ["vcan0"])
@pytest.mark.skipif(not VCAN_OK, reason=f"vcan0 not available: {VCAN_REASON}")
def test_socketcan_round_trip(channel):
    cfg = BusConfig("socketcan", channel)
    with open_node_bus(cfg, tx_ids=[0x010]) as a, open_node_bus(cfg, tx_ids=[0x030]) as b:
        a.send(CODECS["Sync"].encode(7, 2000))
        got = b.recv(2.0)
        assert got is not None and CODECS["Sync"].decode(got.data) == [7, 2000]
        assert a.recv(0.05) is None


def test_nodebus_passthrough():
    with NodeBus(open_bus(virtual_cfg()), [1, 2]) as nb:
        nb.add_tx_ids([3])
        assert nb.tx_ids == frozenset({1, 2, 3})
        assert "NodeBus" in repr(nb)
        assert nb.recv(0.0) is None
