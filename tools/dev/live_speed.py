"""Lockstep speed with ``twip live`` listening, against without, in one run of this script.

    python -m tools.dev.live_speed [--rounds 3] [--duration 8] [--record] [--max-rate HZ] [--live-options OPTS]

Runs ``ramp-climb`` (its first ``--duration`` simulated seconds, controller ndob-pitchref) in
lockstep over udp_multicast, alternately without and with ``twip live`` on the run's bus and a
Foxglove WebSocket client (:func:`probe`, a separate process) subscribed to every channel, and
prints each run's real-time factor (simulated s per wall s of twip-fw), the medians and their
ratio (with / without), the live process's counts and the client's latency. With ``--record``
the runs are recorded (as ``twip run``) and their figures compared: lockstep is deterministic, so
the metrics must be identical with and without the listener.

``python -m tools.dev.live_speed probe WS_URL``: the client alone: subscribes to every channel the
server advertises and prints one JSON line per channel's first message (``first``: topic,
``after_s``: seconds from the advertisement, ``after_connect_s``: from the connection,
``latency_ms``: now against the message's log time),
and ``{"tick": N}`` lines from ``/can/FwStatus`` (the firmware's tick), until killed. It needs the
``websockets`` package (the ``test`` extra).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # the SDK's, and the older name


async def _probe(url: str, out) -> None:
    import struct

    import websockets

    def say(obj) -> None:
        print(json.dumps(obj), file=out, flush=True)

    t_connect = time.monotonic()
    async with websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None) as ws:
        say({"connected": ws.subprotocol})
        topics: dict[int, str] = {}
        subs: dict[int, int] = {}
        adv_t: dict[str, float] = {}
        seen: set[str] = set()
        last_tick = -1
        while True:
            m = await ws.recv()
            now = time.monotonic()
            if isinstance(m, str):
                o = json.loads(m)
                if o.get("op") == "advertise":
                    new = []
                    for c in o["channels"]:
                        topics[c["id"]] = c["topic"]
                        adv_t[c["topic"]] = now
                        sid = len(subs) + 1
                        subs[sid] = c["id"]
                        new.append({"id": sid, "channelId": c["id"]})
                        say({"advertised": c["topic"], "schema": c.get("schemaName")})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if not m or m[0] != 1:  # 0x01: a message data frame
                continue
            _, sid, log_ns = struct.unpack_from("<BIQ", m)
            topic = topics.get(subs.get(sid, -1), "?")
            if topic not in seen:
                seen.add(topic)
                say(
                    {
                        "first": topic,
                        "after_s": round(now - adv_t.get(topic, now), 4),
                        "after_connect_s": round(now - t_connect, 4),
                        "latency_ms": round((time.time_ns() - log_ns) / 1e6, 3),
                    }
                )
            if topic == "/can/FwStatus":
                tick = json.loads(m[13:]).get("FwStatus_Tick", -1)
                if tick // 250 != last_tick // 250:
                    say({"tick": tick})
                last_tick = tick


def probe(url: str, out=None) -> None:
    import asyncio

    asyncio.run(_probe(url, out or sys.stdout))


def start_live(cfg, max_rate_hz: float = 0.0, extra=()) -> tuple[subprocess.Popen, dict]:
    """``twip live`` on the bus ``cfg`` (a udp_multicast BusConfig), any free port; (process, ready)."""
    from ..live import spawn

    return spawn(cfg, 0, ("--max-rate", f"{max_rate_hz:g}", *extra))


def start_probe(url: str) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-m", "tools.dev.live_speed", "probe", url],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    line = p.stdout.readline()
    if '"connected"' not in line:
        p.kill()
        raise RuntimeError(f"the probe did not connect: {line!r} {p.stderr.read()[-400:]}")
    return p


def _stop(p: subprocess.Popen) -> str:
    p.terminate()
    try:
        out, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    return out


def one_run(
    sc, with_live: bool, record: bool, max_rate_hz: float, out_root: Path, i: int, client_too: bool = True, extra=()
) -> dict:
    from hal.bus import unique_udp_channel

    from .. import metrics as M
    from ..busrun import run_over_bus

    cfg = unique_udp_channel()
    live = client = None
    r: dict = {"live": with_live, "client": None}
    kind = "alone" if not with_live else ("live+client" if client_too else "live")
    r["kind"] = kind
    try:
        if with_live:
            live, ready = start_live(cfg, max_rate_hz, extra)
            if client_too:
                client = start_probe(ready["ws"])
        rec, info = run_over_bus(
            sc,
            "ndob-pitchref",
            bus=cfg,
            out_dir=out_root / f"{i:02d}-{kind.replace('+', '-')}",
            record=record,
        )
    finally:
        probe_out = _stop(client) if client is not None else ""
        live_out = _stop(live) if live is not None else ""
    st = info.get("status") or {}
    r["rtf"] = st.get("rtf") or info.get("rtf")
    r["ticks"] = st.get("ticks")
    r["state"] = st.get("state")
    if record and rec is not None:
        r["metrics"] = M.compute(rec, sc)
    for line in live_out.splitlines():
        if line.startswith('{"live"'):
            s = json.loads(line)["live"]
            r["live_stats"] = {
                k: s[k] for k in ("frames", "published", "late", "kernel_drops", "channels", "lag_ms_max")
            }
    firsts = [json.loads(x) for x in probe_out.splitlines() if x.startswith('{"first"')]
    if firsts:
        r["client"] = {
            "channels_with_data": len(firsts),
            "first_after_s_max": max(f["after_s"] for f in firsts),
            "latency_ms_median": statistics.median(f["latency_ms"] for f in firsts),
        }
    return r


KINDS = ("alone", "live", "live+client")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["probe"]:
        wait = "--wait" in argv[2:]
        if len(argv) not in (2, 3) or (len(argv) == 3 and not wait):
            print("usage: python -m tools.dev.live_speed probe WS_URL [--wait]", file=sys.stderr)
            return 2
        try:
            if wait:  # started ahead, connects when a line comes on standard input (tests/test_live.py)
                sys.stdin.readline()
            probe(argv[1])
        except KeyboardInterrupt:
            pass
        return 0
    p = argparse.ArgumentParser(prog="python -m tools.dev.live_speed", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="rounds of three runs: alone, with twip live, with twip live and a client on every channel (default 3)",
    )
    p.add_argument("--duration", type=float, default=8.0, metavar="S", help="simulated s of ramp-climb (default 8)")
    p.add_argument("--record", action="store_true", help="record the runs (as twip run) and compare their metrics")
    p.add_argument(
        "--max-rate", type=float, default=0.0, metavar="HZ", help="twip live --max-rate (default 0: every frame)"
    )
    p.add_argument("--live-options", default="", metavar="'OPTS'", help='more twip live options, e.g. "--nice 0"')
    p.add_argument("--out", default="runs/live-speed", help="directory of the runs (default runs/live-speed)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    a = p.parse_args(argv)
    if a.rounds < 1 or not 0.5 <= a.duration <= 600:
        print("live_speed: --rounds >= 1 and --duration in [0.5, 600] s", file=sys.stderr)
        return 2
    import shlex

    from sim_bus.scenarios import build

    from ..progress import Progress

    extra = shlex.split(a.live_options)
    sc = replace(build("ramp-climb"), duration_s=a.duration)
    runs = []
    with Progress(len(KINDS) * a.rounds, desc="live_speed", unit="run", quiet=a.json) as bar:
        for _ in range(a.rounds):
            for kind in KINDS:
                bar.note(kind)
                runs.append(
                    one_run(
                        sc, kind != "alone", a.record, a.max_rate, Path(a.out), len(runs), kind == "live+client", extra
                    )
                )
                bar.update(1)
    res: dict = {"scenario": sc.name, "duration_s": sc.duration_s, "live_options": extra, "runs": runs}
    med = {}
    for kind in KINDS:
        xs = [r["rtf"] for r in runs if r["kind"] == kind and r["rtf"]]
        med[kind] = statistics.median(xs) if xs else None
    res["rtf_median"] = med
    res["ratio"] = {
        k: (round(med[k] / med["alone"], 3) if med[k] and med["alone"] else None) for k in KINDS if k != "alone"
    }
    if a.record:
        ms = [json.dumps(r.get("metrics"), sort_keys=True) for r in runs]
        res["metrics_identical"] = len(set(ms)) == 1
    if a.json:
        print(json.dumps(res, indent=2, default=str))
        return 0
    for r in runs:
        extra_txt = ""
        if r["live"]:
            ls = r.get("live_stats") or {}
            extra_txt = (
                f"; live heard {ls.get('frames')} frames, published {ls.get('published')}, late (skipped) "
                f"{ls.get('late')}, kernel drops {ls.get('kernel_drops')}"
            )
            c = r.get("client")
            if c:
                extra_txt += (
                    f"; client: {c.get('channels_with_data')} channels with data, first message <= "
                    f"{c.get('first_after_s_max')} s after its advertisement, median latency "
                    f"{c.get('latency_ms_median')} ms"
                )
        print(f"{r['kind']:<12} rtf {r['rtf']}, {r['ticks']} ticks, {r['state']}{extra_txt}")
    print(
        "lockstep rtf, median: "
        + ", ".join(f"{k} {med[k]}" for k in KINDS)
        + "; ratio to alone: "
        + ", ".join(f"{k} {v}" for k, v in res["ratio"].items())
    )
    if a.record:
        print(f"metrics identical in every run: {res['metrics_identical']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
