"""``twip live`` (tools/live.py): the bus served over Foxglove's WebSocket protocol, listening only.

In process (python-can's virtual bus): a client receives the advertised channels, and messages
that are cantools' decode of the frames sent; a frame that waited too long is skipped; the bus
object the server holds cannot send. Across processes (udp_multicast, lockstep): ``twip live`` on
a running simulation, a client that gets a message on every advertised channel and is then
killed, and the run's figures identical to the same run without ``twip live``.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import pytest

from hal.dbc import load_database
from tools.export import RAW_TOPIC, TOPIC_PREFIX, bus_signals
from tools.live import ListenOnly, LiveServer

websockets = pytest.importorskip("websockets")

REPO = Path(__file__).resolve().parent.parent
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _collect(url: str, done, timeout_s: float, send=None):
    """Connect, subscribe to every advertised channel; until ``done(got)``:
    ({topic: schema name}, got = {topic: [payload dicts]}, subprotocol)."""
    adv: dict[str, str] = {}
    got: dict[str, list] = {}
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        topics: dict[int, str] = {}
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and not done(got):
            if send is not None:
                send()
            try:
                m = await asyncio.wait_for(ws.recv(), 0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(m, str):
                o = json.loads(m)
                if o["op"] == "advertise":
                    subs = []
                    for c in o["channels"]:
                        adv[c["topic"]] = c["schemaName"]
                        topics[c["id"]] = c["topic"]
                        subs.append({"id": c["id"], "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            op, sid, _ = struct.unpack_from("<BIQ", m)
            assert op == 1
            got.setdefault(topics[sid], []).append(json.loads(m[13:]))
        return adv, got, ws.subprotocol


def test_a_client_gets_the_decoded_frames(tmp_path):
    db = load_database()
    ch = f"twip-live-{uuid.uuid4().hex}"
    listen = can.Bus(interface="virtual", channel=ch)
    talk = can.Bus(interface="virtual", channel=ch)
    bus = ListenOnly(listen)
    assert not hasattr(bus, "send")  # the server's bus cannot send
    server = LiveServer(bus, bus_signals(), port=0, max_lag_s=0.25)
    port = server.start()
    stop = threading.Event()
    th = threading.Thread(target=server.run, args=(stop,), daemon=True)
    th.start()
    fw = db.get_message_by_name("FwStatus")
    dist = db.get_message_by_name("TelemDist")
    table = {int(k): str(v) for k, v in fw.get_signal_by_name("FwStatus_State").choices.items()}
    state = max(table)
    k = [0]

    def send():
        k[0] += 1
        vals = {s.name: 0 for s in fw.signals} | {"FwStatus_State": state, "FwStatus_Tick": k[0]}
        talk.send(can.Message(arbitration_id=fw.frame_id, data=fw.encode(vals), is_extended_id=False))
        dv = {s.name: 0 for s in dist.signals} | {"TelemDist_D1": -37.48}
        talk.send(can.Message(arbitration_id=dist.frame_id, data=dist.encode(dv), is_extended_id=False))
        talk.send(can.Message(arbitration_id=0x001, data=b"\x00", is_extended_id=False))  # no DBC entry: raw only
        # a frame that waited 5 s: skipped, not shown late
        old = can.Message(timestamp=time.time() - 5.0, arbitration_id=fw.frame_id, data=bytes(8), is_extended_id=False)
        server.handle(old)

    try:
        want = {TOPIC_PREFIX + "FwStatus", TOPIC_PREFIX + "TelemDist", RAW_TOPIC}

        def done(got):
            return want <= set(got) and any(r["id"] == 0x001 for r in got[RAW_TOPIC])

        adv, got, proto = asyncio.run(_collect(f"ws://127.0.0.1:{port}", done, 20.0, send))
    finally:
        stop.set()
        th.join(5)
        server.close()
        listen.shutdown()
        talk.shutdown()
    assert proto in SUBPROTOCOLS
    # advertised: the raw channel and the channels of the messages heard, with their DBC schema names
    assert adv == {
        RAW_TOPIC: "twip.CanFrame",
        TOPIC_PREFIX + "FwStatus": "FwStatus",
        TOPIC_PREFIX + "TelemDist": "TelemDist",
    }
    st = got[TOPIC_PREFIX + "FwStatus"][0]
    assert st["FwStatus_State"] == state and st["FwStatus_State_name"] == table[state]
    assert got[TOPIC_PREFIX + "TelemDist"][0]["TelemDist_D1"] == pytest.approx(
        dist.decode(dist.encode({s.name: 0 for s in dist.signals} | {"TelemDist_D1": -37.48}))["TelemDist_D1"]
    )
    raw_ids = {r["id"] for r in got[RAW_TOPIC]}
    assert 0x001 in raw_ids
    assert all(not r["decoded"] for r in got[RAW_TOPIC] if r["id"] == 0x001)
    assert server.stats.late >= 1 and server.stats.unknown >= 1
    # the skipped 5 s old frame never reached the client (its payload was all zeros: state 0)
    assert all(d["FwStatus_Tick"] > 0 for d in got[TOPIC_PREFIX + "FwStatus"])


def test_bad_input_is_named(capsys):
    from tools import cli

    assert cli.main(["live", "--interface", "no-such-interface", "--port", "0", "--nice", "0"]) == 2
    assert "cannot open the bus" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["live", "--port", "70000"])


def test_live_takes_the_interface_as_interface_and_bus_only_as_a_deprecated_alias(capsys):
    """--bus is the transport of twip run, compare and faults; in live it was the python-can interface."""
    from tools import cli

    assert cli.main(["live", "--bus", "no-such-interface", "--port", "0", "--nice", "0"]) == 2
    err = capsys.readouterr().err
    assert "--bus is deprecated here, give --interface" in err and "cannot open the bus" in err
    help_text = cli.build_parser()._subparsers._group_actions[0].choices["live"].format_help()
    assert "--interface INTERFACE" in help_text and "--bus " not in help_text


# --------------------------------------------------------------------------------------------------
# against a running lockstep simulation


def _reader(p: subprocess.Popen, lines: list) -> threading.Thread:
    def run():
        for line in p.stdout:
            lines.append(line)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.slow
@pytest.mark.bus
@pytest.mark.full  # two 12 s runs and three processes: make test-all (make test: a client and the server in process)
def test_live_on_a_lockstep_run_leaves_it_untouched(tmp_path):
    from hal.bus import unique_udp_channel
    from sim_bus.scenarios import build
    from tools import metrics as M
    from tools.busrun import run_over_bus
    from tools.dev.live_speed import start_live

    sc = replace(build("ramp-climb"), duration_s=12.0)
    cfg = unique_udp_channel()
    live, ready = start_live(cfg, extra=("--nice", "0"))
    probe = late = None
    try:
        probe = subprocess.Popen(
            [sys.executable, "-m", "tools.dev.live_speed", "probe", ready["ws"]],
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        lines: list[str] = []
        readers = [_reader(probe, lines)]
        t0 = time.monotonic()
        while not any('"connected"' in x for x in lines):
            assert time.monotonic() - t0 < 60, f"the client did not connect: {lines}"
            assert probe.poll() is None, "the client ended"
            time.sleep(0.05)
        res: dict = {}

        def run():
            try:
                res["run"] = run_over_bus(sc, "ndob-pitchref", bus=cfg, out_dir=tmp_path / "with-live")
            except Exception as e:  # noqa: BLE001 - reported by the test
                res["error"] = e

        # the second client is started now and connects when told: a lockstep run goes as fast as
        # the machine lets it, and the start of a Python process on a loaded machine took most of
        # the run once (the client then missed the last channels before the run ended)
        late = subprocess.Popen(
            [sys.executable, "-m", "tools.dev.live_speed", "probe", ready["ws"], "--wait"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        late_lines: list[str] = []
        readers.append(_reader(late, late_lines))
        th = threading.Thread(target=run)
        th.start()
        # past tick 200 (0.4 s simulated) the second client connects to the running simulation: the
        # channels are there, and each has a message soon. The first client is killed mid-run (past
        # tick 3000 of 6000, once it has had every channel), the second once it has had every
        # channel. A lockstep run goes as fast as the machine lets it, and on a loaded machine the
        # second client's connection and the 10 Hz wall-clock heartbeats once took the rest of the
        # run (CI: connected at tick 2640 when told at 1000, its last channel at tick ~5500): if the
        # run ends first, what it got by the end is what is judged (the run's frames stop there)
        told = False
        probe_killed_at = late_killed_at = None
        while th.is_alive():
            # the run's progress, as either client saw it (the first one's stops when it is killed)
            ticks = [json.loads(x)["tick"] for x in [*lines, *late_lines] if x.startswith('{"tick"')]
            if not told and ticks and max(ticks) >= 200:
                late.stdin.write("connect\n")
                late.stdin.flush()
                told = True
            if told:
                adv2 = {json.loads(x)["advertised"] for x in list(late_lines) if x.startswith('{"advertised"')}
                got2 = {json.loads(x)["first"] for x in list(late_lines) if x.startswith('{"first"')}
                adv1 = {json.loads(x)["advertised"] for x in list(lines) if x.startswith('{"advertised"')}
                got1 = {json.loads(x)["first"] for x in list(lines) if x.startswith('{"first"')}
                # each client has a message on every channel (the wall-clock heartbeats come last)
                if probe_killed_at is None and max(ticks) >= 3000 and adv1 and adv1 <= got1:
                    os.kill(probe.pid, signal.SIGKILL)
                    probe_killed_at = max(ticks)
                if late_killed_at is None and adv2 and adv2 <= got2:
                    os.kill(late.pid, signal.SIGKILL)
                    late_killed_at = max(ticks)
                if probe_killed_at is not None and late_killed_at is not None:
                    break
            time.sleep(0.02)
        th.join(600)
        assert "error" not in res, res.get("error")
        assert probe_killed_at is not None, f"the first client did not get every channel by tick 3000: {lines}"
        if late_killed_at is None:  # the run ended first: the second client's lines are all it got
            time.sleep(1.0)
            late.kill()
        probe.wait(10)
        late.wait(10)
        for r in readers:  # what the clients printed before they were killed, to its end
            r.join(10)
        assert live.poll() is None, "twip live ended with its clients"
    finally:
        for p in (probe, late):
            if p is not None and p.poll() is None:
                p.kill()
        live.terminate()
        live_out, live_err = live.communicate(timeout=20)
    rec_a, info_a = res["run"]
    stats = json.loads([x for x in live_out.splitlines() if x.startswith('{"live"')][-1])["live"]
    # every channel the client was advertised got a message; those are the run's messages + raw
    adv = {json.loads(x)["advertised"] for x in lines if x.startswith('{"advertised"')}
    first = {json.loads(x)["first"]: json.loads(x) for x in lines if x.startswith('{"first"')}
    db = load_database()
    in_log = set()
    with can.LogReader(info_a["log"]["candump"]) as reader:
        ids = {fr.arbitration_id for fr in reader}
    in_log = {TOPIC_PREFIX + m.name for m in db.messages if m.frame_id in ids}
    assert adv == in_log | {RAW_TOPIC}
    assert set(first) == adv, f"advertised, no message before the kill: {sorted(adv - set(first))}"
    # the client that connected to the running simulation: every channel, each with a message
    adv2 = {json.loads(x)["advertised"] for x in late_lines if x.startswith('{"advertised"')}
    first2 = {json.loads(x)["first"]: json.loads(x) for x in late_lines if x.startswith('{"first"')}
    assert adv2 == adv and set(first2) == adv
    worst = max(f["after_connect_s"] for f in first2.values())
    slowest = max(first2.values(), key=lambda f: f["after_connect_s"])["first"]
    lat = sorted(f["latency_ms"] for f in first2.values())
    # how soon (worst) is a wall-clock figure: printed, not asserted (the channels came before the run ended)
    # the run without twip live, same seed: the firmware's figures are identical
    rec_b, info_b = run_over_bus(sc, "ndob-pitchref", bus=unique_udp_channel(), out_dir=tmp_path / "alone")
    assert info_a["record"]["complete"] and info_b["record"]["complete"]  # nothing extra on the bus: live sent nothing
    assert M.compute(rec_a, sc) == M.compute(rec_b, sc)
    for f in ("theta_rad", "v_mps", "tau_r_nm", "tau_l_nm", "d1_n", "theta_ref_rad"):
        assert (rec_a[f] == rec_b[f]).all(), f
    sa, sb = info_a["status"], info_b["status"]
    for key in ("ticks", "state", "fault", "overruns", "missed_feedback", "e2e"):
        assert sa[key] == sb[key], key
    print(
        f"\ntwip live: {len(adv)} channels advertised, each with a message; a client connecting mid-run had a "
        f"message on every channel within {worst:.3f} s of connecting (slowest {slowest}); latency of those "
        f"messages median {lat[len(lat) // 2]:.1f} ms, max {lat[-1]:.1f} ms; "
        f"clients killed at ticks {probe_killed_at} and {late_killed_at}; "
        f"live heard {stats['frames']} frames, published {stats['published']}, late {stats['late']}, "
        f"kernel drops {stats['kernel_drops']}; rtf with live "
        f"{sa.get('rtf')}, without {sb.get('rtf')}; figures identical"
    )
