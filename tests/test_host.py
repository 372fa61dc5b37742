"""twip host on a bus: the sender (tools/host/node.py) with the plan and keyboard inputs, and the
command's refusals of bad input (exit 2, one line, nothing sent)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from hal.bus import unique_udp_channel
from hal.codec import CodecSet
from hal.dbc import default_database
from hal.e2e import VALID, E2EChecker
from hal.plan import loads
from tools.host.inputs import KeyboardInput, PlanInput
from tools.host.logic import HostLimits, HostLogic
from tools.host.node import HostNode

ROOT = Path(__file__).resolve().parents[1]
CODECS = CodecSet(default_database())
DRIVE = CODECS["DriveCmd"]
HB = CODECS["Heartbeat_HOST"]


def _pair():
    ch = f"twip-host-{uuid.uuid4().hex}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)


def _drain(bus, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


def _drives(frames) -> list:
    return [tuple(DRIVE.decode(m.data)) for m in frames if m.arbitration_id == DRIVE.frame_id]  # decode reuses its list


def test_GIVEN_a_plan_THEN_the_host_sends_protected_DriveCmds_with_the_edge_and_zero_at_the_end():
    plan = loads(
        "[plan]\nduration_s = 0.6\n[[step]]\nt_s = 0.0\nspeed_mps = 0.5\nyaw_rate_rps = -0.3\n",
        "t.toml",
    )
    tx, rx = _pair()
    node = HostNode(tx, HostLogic(HostLimits(max_accel_mps2=5.0, max_decel_mps2=5.0, max_yaw_accel_rps2=5.0)))
    node.firmware_up = lambda: True  # no firmware on this bus: the plan starts at once
    pi = PlanInput(plan)
    node.polls.append(pi)
    node.start()
    try:
        frames = _drain(rx, 1.4)
    finally:
        node.stop()
        tx.shutdown()
        rx.shutdown()
    chk = E2EChecker(DRIVE)
    statuses = [chk.check(m.data) for m in frames if m.arbitration_id == DRIVE.frame_id]
    assert statuses and all(s in VALID for s in statuses), statuses  # CRC and alive counter: each +1
    d = _drives(frames)
    # _crc, _alive, mode, enable, estop, v, yaw, reset
    assert d[0][3] == 0 and d[1][3] == 1  # Enable 0, then 1: the edge
    assert max(x[5] for x in d) == pytest.approx(0.5, abs=1e-3) and min(x[6] for x in d) == pytest.approx(
        -0.3, abs=1e-3
    )
    assert d[-1][5] == 0.0 and d[-1][6] == 0.0 and d[-1][3] == 1  # the plan ended: zero, still enabled
    assert pi.done.is_set()
    assert any(m.arbitration_id == HB.frame_id for m in frames)  # Heartbeat_HOST
    assert not any(x[4] for x in d)  # no E-stop


def test_GIVEN_an_input_that_stalls_THEN_the_cycle_goes_on_and_the_references_go_to_zero():
    tx, rx = _pair()
    node = HostNode(tx, HostLogic(HostLimits(max_accel_mps2=50.0, max_decel_mps2=50.0)))
    stall = threading.Event()

    def feeder():  # an input thread that feeds, then hangs (never returns while the test runs)
        while not stall.is_set():
            node.feed(1.0, 0.0, True)
            time.sleep(0.01)
        stall.wait()
        time.sleep(5.0)

    with node.lock:
        node.logic.enable_now()
    threading.Thread(target=feeder, daemon=True).start()
    node.start()
    try:
        before = _drives(_drain(rx, 0.5))
        stall.set()
        after = _drives(_drain(rx, 1.0))
    finally:
        node.stop()
        tx.shutdown()
        rx.shutdown()
    assert before[-1][5] == pytest.approx(1.0, abs=1e-3)
    assert len(after) >= 10  # the sender kept its cycle (20 ms) with the input hung
    assert after[-1][5] == 0.0 and after[-1][3] == 1


def test_GIVEN_the_keyboard_THEN_space_estops_at_once_and_a_held_key_drives_until_let_go():
    tx, rx = _pair()
    node = HostNode(tx, HostLogic(HostLimits(max_accel_mps2=50.0, max_decel_mps2=50.0)))
    r, w = os.pipe()
    kb = KeyboardInput(node, 2.0, 2.0, fd=r)
    threading.Thread(target=kb.run, daemon=True).start()
    node.start()
    try:
        os.write(w, b"E")
        time.sleep(0.1)
        os.write(w, b"y5")
        for _ in range(20):  # a held key: its autorepeat, 25 a second
            os.write(w, b"w")
            time.sleep(0.04)
        held = _drives(_drain(rx, 0.05))
        let_go = _drives(_drain(rx, 1.2))
        os.write(w, b" ")
        estop = _drives(_drain(rx, 0.3))
        os.close(w)
        time.sleep(0.2)
    finally:
        kb.quit.set()
        node.stop()
        tx.shutdown()
        rx.shutdown()
    assert held and held[-1][3] == 1 and held[-1][5] == pytest.approx(1.0, abs=1e-3)  # 50 % of 2 m/s
    assert let_go[-1][5] == 0.0 and let_go[-1][3] == 1  # let go: dead-man released, still balancing
    assert estop[-1][4] == 1 and estop[-1][3] == 0
    assert kb.closed.is_set()  # the pipe closed: the terminal is gone


def _host(tmp_path, *args, plan: str | None = None, listen: bool = True):
    """twip host with args on a fresh udp group; (returncode, stderr, frames heard on the group)."""
    cfg = unique_udp_channel()
    port = dict(cfg.extra)["port"]
    rf = tmp_path / "robot.toml"
    rf.write_text('[host]\nenable = "edge"\nmax_speed_mps = 1.0\n')
    argv = [sys.executable, "-m", "tools.cli", "host", "--config", str(rf), "--no-view", "--duration", "1"]
    argv += ["--interface", "udp_multicast", "--channel", str(cfg.channel), "--port", str(port), *args]
    if plan is not None:
        p = tmp_path / "plan.toml"
        p.write_text(plan)
        argv += ["--input", "plan", str(p)]
    bus = can.Bus(interface="udp_multicast", channel=cfg.channel, port=port, hop_limit=0) if listen else None
    try:
        proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
        heard = _drain(bus, 0.3) if bus is not None else []
    finally:
        if bus is not None:
            bus.shutdown()
    return proc.returncode, proc.stderr.strip(), heard


@pytest.mark.parametrize(
    "plan, args, says",
    [
        (
            "[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nspeed_mps = 1.5\n",
            (),
            "step 1.speed_mps: 1.5 m/s at t = 0 s is above the [host] limit max_speed_mps = 1 m/s",
        ),
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nspeed = 0.5\n", (), "unknown key 'speed' (did you mean"),
        (None, ("--input", "plan"), "--input plan: give the plan file"),
        (None, ("--input", "joystick"), "--input: unknown input 'joystick'"),
    ],
)
def test_GIVEN_bad_input_THEN_one_line_exit_2_and_nothing_sent(tmp_path, plan, args, says):
    rc, err, heard = _host(tmp_path, *args, plan=plan)
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and says in err, err
    assert heard == []


def _fox(token):
    """A HostNode on a virtual bus with the Foxglove input on loopback, any free port."""
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    from tools.host.foxglove_input import INPUT_TIMEOUT_S, FoxgloveInput

    tx, rx = _pair()
    node = HostNode(
        tx, HostLogic(HostLimits(max_accel_mps2=50.0, max_decel_mps2=50.0, input_timeout_s=INPUT_TIMEOUT_S))
    )
    fox = FoxgloveInput(node, "127.0.0.1", 0, token)
    port = fox.start()
    node.start()
    return node, fox, tx, rx, f"ws://127.0.0.1:{port}"


def _close(node, fox, tx, rx):
    fox.stop()
    node.stop()
    tx.shutdown()
    rx.shutdown()


def test_GIVEN_foxglove_THEN_teleop_and_services_drive_through_the_host_logic_and_silence_is_an_input_loss():
    import asyncio

    from tools.host.wsclient import FoxgloveClient

    node, fox, tx, rx, url = _fox(None)

    async def session():
        async with FoxgloveClient(url) as c:
            assert {"/host/enable", "/host/confirm", "/host/estop", "/host/reset"} <= set(c.services)
            await c.call("/host/enable")
            a = await c.call("/host/confirm")
            assert a["ok"] and a["host"]["enabled"]
            await c.advertise()
            for _ in range(15):  # the Teleop panel at 10 Hz, a button held
                await c.twist(5.0, 0.4)  # asks for more than the limit
                await asyncio.sleep(0.1)
            return await c.call("/host/estop")

    try:
        driving = []
        t = threading.Thread(target=lambda: driving.extend(_drives(_drain(rx, 1.3))))
        t.start()
        estop = asyncio.run(session())
        t.join()
        after = _drives(_drain(rx, 0.3))
    finally:
        _close(node, fox, tx, rx)
    assert max(d[5] for d in driving) == pytest.approx(2.0, abs=1e-3)  # the [host] limit, not 5 m/s
    assert estop["ok"] and estop["host"]["estop_latched"]
    assert after[-1][4] == 1 and after[-1][3] == 0


def test_GIVEN_a_token_WHEN_a_client_has_not_logged_in_THEN_it_gets_no_control_and_the_refusal_is_logged(caplog):
    import asyncio

    from tools.host.wsclient import FoxgloveClient

    node, fox, tx, rx, url = _fox("s3cret")

    async def session():
        async with FoxgloveClient(url) as c:
            refused = await c.call("/host/enable")
            await c.advertise()
            for _ in range(5):
                await c.twist(1.0, 0.0)
                await asyncio.sleep(0.05)
            wrong = await c.call("/host/login", {"token": "guess"})
            ok = await c.call("/host/login", {"token": "s3cret"})
            await c.call("/host/estop")
            return refused, wrong, ok

    try:
        with caplog.at_level("WARNING", logger="twip.host"):
            refused, wrong, ok = asyncio.run(session())
        frames = _drives(_drain(rx, 0.3))
    finally:
        _close(node, fox, tx, rx)
    assert not refused["ok"] and not wrong["ok"] and ok["ok"]
    assert fox.teleop_messages == 0 and not node.logic.enabled
    assert {r["refused"] for r in fox.refusals} >= {"/host/enable", "teleop", "login with a wrong token"}
    assert any("refused" in r.message for r in caplog.records)
    assert frames[-1][4] == 1  # after the login, the E-stop was taken


def test_GIVEN_a_network_bind_without_token_THEN_twip_host_refuses_in_one_line(tmp_path):
    rc, err, heard = _host(tmp_path, "--input", "foxglove", "--foxglove-bind", "0.0.0.0")
    assert rc == 2 and len(err.splitlines()) == 1 and "needs --token" in err, err
    assert heard == []


def test_GIVEN_a_network_bind_with_a_token_THEN_twip_host_serves_and_asks_for_it(tmp_path):
    """The token given with --token reaches the server (it was dropped once: a bind other than
    loopback then refused to start, and on loopback the token was ignored)."""
    pytest.importorskip("foxglove")
    rc, err, _ = _host(
        tmp_path,
        "--input",
        "foxglove",
        "--foxglove-bind",
        "0.0.0.0",
        "--foxglove-port",
        "0",
        "--token",
        "s3cret",
        listen=False,
    )
    assert rc == 0, err


@pytest.mark.full
@pytest.mark.slow
@pytest.mark.bus
def test_twip_host_replaying_ramp_climb_in_lockstep_gives_the_commanders_climb_rmse_within_1_percent(tmp_path):
    """twip host --input plan (sync clock) against twip-sim --host external: the climb's velocity
    RMSE against the scenario's own commander, same world, same seed (measured: +0.07 %), and the
    same record twice: the simulator waits for the host's DriveCmd on the grid (sim_bus/server.py),
    so a host process that runs late changes nothing. Before that wait three runs gave 0.038296 to
    0.038531 m/s on a quiet machine and CI saw -1.12 %."""
    from sim_bus.scenarios import build
    from tools import metrics as M
    from tools.busrun import run_over_bus

    plan = tmp_path / "climb.toml"
    plan.write_text("[plan]\nduration_s = 22.0\n[[step]]\nt_s = 0.0\nspeed_mps = 1.5\n")
    sc = build("ramp-climb")
    base, _ = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "base")
    from hal.plan import load
    from sim_bus.scenarios import with_plan

    ext, info = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "ext", plan=load(plan), host="external")
    ext2, info2 = run_over_bus(
        sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "ext2", plan=load(plan), host="external"
    )
    m0 = M.compute(base, sc)["velocity_rmse_mps"]
    m1 = M.compute(ext, with_plan(sc, load(plan)))["velocity_rmse_mps"]
    assert info["status"]["e2e"]["host"]["rejected"] == 0
    # every answer on the DriveCmd grid (each 10th of 11,000 ticks) waited for the host's DriveCmd
    assert info["host_gate"] == {"waited": round(sc.duration_s / 0.02), "timed_out": 0}, info["host_gate"]
    assert abs(m1 / m0 - 1.0) <= 0.01, (m0, m1)
    if info2["host_gate"]["timed_out"] == 0:  # (a host stalled past 0.5 s is said in the sim's log)
        assert ext.n == ext2.n
        for name in ("v_mps", "theta_rad", "x_m"):
            assert np.array_equal(ext[name], ext2[name]), name


def test_twip_compare_drives_a_plan_instead_of_the_scenarios_commands(tmp_path):
    import json as _json

    from tools.cli import main

    plan = tmp_path / "p.toml"
    plan.write_text("[plan]\nname = 'short'\nduration_s = 2.0\n[[step]]\nt_s = 0.0\nspeed_mps = 0.4\n")
    out = tmp_path / "out.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(
            ["compare", "flat-accel", "--plan", str(plan), "--bus", "inprocess", "--controllers", "pid", "--json"]
        )
    out.write_text(buf.getvalue())
    res = _json.loads(buf.getvalue())
    assert rc == 0 and res["scenario"] == "flat-accel+plan:short", res.get("scenario")


def test_the_checked_in_host_layout_is_what_host_layout_builds():
    import json as _json

    pytest.importorskip("foxglove")
    from tools.host.foxglove_input import host_layout

    assert _json.loads((ROOT / "docs" / "foxglove-host-layout.json").read_text()) == host_layout()
