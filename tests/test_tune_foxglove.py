"""twip live --tune: the firmware's parameters through foxglove-sdk's parameters capability, got and
set by a WebSocket client speaking the Foxglove protocol (tools/host/wsclient.py), the token rule
off loopback, and twip live staying listen-only without --tune. In process, against the stand-in
firmware of tests/tune_fake.py on a virtual bus."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest
from tune_fake import FakeFirmware

from hal.param_table import PARAMS

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

ROOT = Path(__file__).resolve().parents[1]


def _live(channel: str, token: str | None, host: str = "127.0.0.1"):
    """twip live's server with --tune on ``channel``: (server, its TuneParameters, ws URL)."""
    from tools.export import bus_signals
    from tools.live import ListenOnly, LiveServer
    from tools.tune.client import open_client
    from tools.tune.foxglove import TuneParameters

    client = open_client({"interface": "virtual", "channel": channel}, timeout_s=0.3)
    client.connect()
    tp = TuneParameters(client, token)
    tp.load()
    view = ListenOnly(can.Bus(interface="virtual", channel=channel))
    srv = LiveServer(view, bus_signals(None), host, 0, tune=tp)
    port = srv.start()
    return srv, tp, f"ws://127.0.0.1:{port}"


def _close(srv, tp) -> None:
    srv.close()
    tp.client.close()
    srv.bus.shutdown()


def test_GIVEN_live_tune_THEN_a_foxglove_client_gets_and_sets_through_the_firmwares_rules():
    from tools.host.wsclient import FoxgloveClient

    channel = f"twip-fox-{uuid.uuid4().hex}"
    with FakeFirmware(channel) as fw:
        srv, tp, url = _live(channel, None)

        async def session():
            async with FoxgloveClient(url) as c:
                caps = c.server_info["capabilities"]
                everything = await c.get_parameters()
                one = await c.get_parameters(["kp_vel_nms_per_m"])
                applied = await c.set_parameters({"kp_vel_nms_per_m": 8.25})
                refused = await c.set_parameters({"kp_vel_nms_per_m": 5000.0})  # out of range
                await asyncio.sleep(0.3)
                return caps, everything, one, applied, refused, list(c.statuses)

        try:
            caps, everything, one, applied, refused, statuses = asyncio.run(session())
        finally:
            _close(srv, tp)
    assert "parameters" in caps
    assert [p["name"] for p in everything] == [p.name for p in PARAMS]
    assert one == [{"name": "kp_vel_nms_per_m", "type": "float64", "value": pytest.approx(7.2502, rel=1e-6)}]
    assert applied[0]["value"] == 8.25 and fw.values[0] == 8.25
    assert refused[0]["value"] == 8.25  # the value in force: the panel shows what holds
    assert any("OUT_OF_RANGE (asked 5000: range 0..1000 N m s/m)" in s["message"] for s in statuses), statuses
    assert [r[4] for r in fw.sets()] == [8.25, 5000.0]  # both went to the firmware, which decided


def test_GIVEN_a_network_bind_and_a_token_WHEN_a_client_has_not_logged_in_THEN_its_gets_and_sets_are_refused(caplog):
    from tools.host.wsclient import FoxgloveClient

    channel = f"twip-fox-{uuid.uuid4().hex}"
    with FakeFirmware(channel) as fw:
        srv, tp, url = _live(channel, "s3cret", host="0.0.0.0")  # every address: a token is required
        n_before = len(fw.requests)

        async def session():
            async with FoxgloveClient(url) as c:
                got = await c.get_parameters(["kp_vel_nms_per_m"])
                set_ = await c.set_parameters({"kp_vel_nms_per_m": 9.0})
                wrong = await c.call("/tune/login", {"token": "guess"})
                n_refused = len(fw.requests)
                ok = await c.call("/tune/login", {"token": "s3cret"})
                after = await c.set_parameters({"kp_vel_nms_per_m": 9.0})
                return got, set_, wrong, n_refused, ok, after

        try:
            with caplog.at_level("WARNING", logger="twip.live"):
                got, set_, wrong, n_refused, ok, after = asyncio.run(session())
        finally:
            _close(srv, tp)
    assert got == [] and set_[0]["value"] == pytest.approx(7.2502, rel=1e-6)  # refused: unchanged
    assert n_refused == n_before  # nothing reached the bus before the login
    assert not wrong["ok"] and ok["ok"] and after[0]["value"] == 9.0 and fw.values[0] == 9.0
    assert {r["refused"] for r in tp.gate.refusals} >= {"get parameters", "set parameters", "login with a wrong token"}
    assert any("refused (no token: call /tune/login first)" in r.message for r in caplog.records)


def test_GIVEN_a_terminal_set_WHEN_a_foxglove_client_subscribed_THEN_it_gets_the_change():
    from tools.host.wsclient import FoxgloveClient
    from tools.tune.client import open_client, resolve

    channel = f"twip-fox-{uuid.uuid4().hex}"
    with FakeFirmware(channel):
        srv, tp, url = _live(channel, None)

        async def session():
            async with FoxgloveClient(url) as c:
                await c.subscribe_parameters(["kp_pitch_nm_per_rad"])
                await asyncio.sleep(0.3)
                with open_client({"interface": "virtual", "channel": channel}) as other:  # twip tune set
                    other.connect()
                    other.set(resolve("kp_pitch_nm_per_rad"), 44.0)
                for _ in range(100):
                    if c.parameter_updates:
                        break
                    await asyncio.sleep(0.02)
                return list(c.parameter_updates)

        try:
            updates = asyncio.run(session())
        finally:
            _close(srv, tp)
    assert updates and updates[-1]["parameters"] == [{"name": "kp_pitch_nm_per_rad", "type": "float64", "value": 44.0}]


@pytest.mark.parametrize(
    "args, says",
    [
        (("--tune", "--host", "0.0.0.0"), "--tune: --host 0.0.0.0: a server reachable from the network needs --token"),
        (("--token", "x"), "--token: with --tune"),
    ],
)
def test_GIVEN_tune_on_a_network_address_without_a_token_THEN_twip_live_refuses_in_one_line(args, says):
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "live", "--interface", "virtual", "--channel", "x", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and says in r.stderr, r.stderr


def test_without_tune_twip_live_offers_no_parameters_and_sends_nothing():
    from tools.export import bus_signals
    from tools.host.wsclient import FoxgloveClient
    from tools.live import ListenOnly, LiveServer

    channel = f"twip-fox-{uuid.uuid4().hex}"
    spy = can.Bus(interface="virtual", channel=channel)
    view = ListenOnly(can.Bus(interface="virtual", channel=channel))
    srv = LiveServer(view, bus_signals(None), "127.0.0.1", 0)
    port = srv.start()

    async def session():
        async with FoxgloveClient(f"ws://127.0.0.1:{port}", wait_services=False) as c:
            got = await c.get_parameters(["kp_vel_nms_per_m"], wait_s=0.5)
            return c.server_info["capabilities"], got

    try:
        caps, got = asyncio.run(session())
        heard = spy.recv(0.2)
    finally:
        srv.close()
        view.shutdown()
        spy.shutdown()
    assert "parameters" not in caps and got is None and heard is None
    assert not hasattr(view, "send")
