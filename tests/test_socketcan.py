"""The kernel's SocketCAN (vcan0, vcan1), met by tools no one here wrote (can-utils), and what only
a kernel CAN stack does: receive filters in the kernel, no echo of a socket's own frames, a send
refused with ENOBUFS when the transmit queue is full.

Every test here carries the ``socketcan`` marker and needs vcan0 up: ``make test-vcan`` runs them
natively where the kernel has CAN, else in a VM with Debian's stock kernel (tools/dev/vcan_tests.py).
The can-utils tests need ``candump``, ``cansend``, ``cangen`` and ``canbusload`` (Debian's
``can-utils``); the ENOBUFS test needs root and ``tc`` (a rate-limiting qdisc on vcan1).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest
from conftest import needs_vcan

from hal.bus import BusConfig, open_node_bus
from hal.dbc import load_database
from hal.e2e import protect
from hal.sockstat import grow_rcvbuf, kernel_drops, raw_socket
from sim_bus.scenarios import build
from tools import metrics
from tools.busrun import run_over_bus

pytestmark = [pytest.mark.socketcan, pytest.mark.bus, needs_vcan]

REPO = Path(__file__).resolve().parent.parent
VCAN0 = BusConfig("socketcan", "vcan0")
DB = load_database()
ID = {m.name: m.frame_id for m in DB.messages}
#: an ID no DBC message uses (lowest priority on a real bus): the flood's and the probes'
UNUSED_ID = 0x7FF
assert UNUSED_ID not in ID.values()


def _need(*tools):
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found: apt-get install can-utils (make test-vcan installs it)")


def _msg(i, data=bytes(8)):
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def _drain(bus, quiet_s=0.3):
    out = []
    while True:
        m = bus.recv(quiet_s)
        if m is None:
            return out
        out.append(m)


# --------------------------------------------------------------------------------------------------
# the kernel's receive filter and own-frame handling


def test_each_node_filters_in_the_kernel_and_never_hears_itself():
    node = open_node_bus(VCAN0, tx_ids=[0x10], read_ids=[0x30, 0x40])
    plain = open_node_bus(VCAN0)  # the control: the same socket without a read set
    other = can.Bus(interface="socketcan", channel="vcan0")
    try:
        assert node.kernel_filter_state.startswith("can_filters: 2 IDs accepted in the kernel"), (
            node.kernel_filter_state
        )
        _drain(node, 0.1), _drain(plain, 0.1), _drain(other, 0.1)
        assert node.send(_msg(0x10)) is True
        heard = _drain(other)
        assert [m.arbitration_id for m in heard] == [0x10]  # the others hear it ...
        for i in (0x30, 0x31, UNUSED_ID, 0x40, 0x10):
            other.send(_msg(i))
        got = [m.arbitration_id for m in _drain(node)]
        # ... the node itself does not: the kernel passes only its read set, and its own frame never
        # came back (CAN_RAW_RECV_OWN_MSGS off), so there was no echo to drop in Python
        assert got == [0x30, 0x40], got
        assert node.own_dropped == 0
        assert [m.arbitration_id for m in _drain(plain)] == [0x10, 0x30, 0x31, UNUSED_ID, 0x40, 0x10]
        assert node.kernel_drops() == 0
        assert node.tx_counts == {0x10: 1}
    finally:
        node.shutdown(), plain.shutdown(), other.shutdown()


# --------------------------------------------------------------------------------------------------
# ENOBUFS: a full transmit queue


@pytest.fixture
def slow_vcan1():
    """vcan1 behind a token-bucket qdisc of 20 kbit/s with a 1 kB queue: the kernel queues
    what the "bus" cannot carry yet and refuses (ENOBUFS) what does not fit, as a real can0's
    queue does when its controller cannot keep up. (20 kbit/s, about 180 frames/s: even Python
    in a software-emulated VM sends faster than that; at 200 kbit/s a TCG guest's sends once
    never filled the queue.)"""
    if os.geteuid() != 0 or shutil.which("tc") is None or shutil.which("ip") is None:
        pytest.fail("needs root, ip and tc (iproute2) to shape vcan1")
    if not Path("/sys/class/net/vcan1").exists():
        subprocess.run(["ip", "link", "add", "dev", "vcan1", "type", "vcan"], check=True)
    subprocess.run(["ip", "link", "set", "up", "vcan1"], check=True)
    subprocess.run(
        ["tc", "qdisc", "replace", "dev", "vcan1", "root", "tbf", "rate", "20kbit", "burst", "1600", "limit", "1024"],
        check=True,
    )
    yield BusConfig("socketcan", "vcan1")
    subprocess.run(["tc", "qdisc", "del", "dev", "vcan1", "root"], check=False)


def test_a_send_refused_by_a_full_queue_is_counted_and_nothing_is_lost_unknown(slow_vcan1):
    sender = open_node_bus(slow_vcan1)
    listener = can.Bus(interface="socketcan", channel="vcan1")
    sock = raw_socket(listener)
    grow_rcvbuf(sock, 32 << 20)  # it reads only after the burst: room for all of it (root)
    try:
        results = [sender.send(_msg(0x20, bytes([i & 0xFF] * 8))) for i in range(2000)]
        refused = results.count(False)
        time.sleep(1.0)  # the qdisc drains its 1 kB at 20 kbit/s (0.4 s)
        heard = _drain(listener, 1.0)
        listener_drops = kernel_drops(sock)
    finally:
        sender.shutdown(), listener.shutdown()
    print(f"\nvcan1 at 20 kbit/s: {len(results)} sends, {refused} refused (ENOBUFS), {len(heard)} on the bus")
    assert listener_drops == 0  # the listener itself lost nothing: what it heard is what was sent
    assert refused > 0, "the queue never filled: no ENOBUFS provoked"
    assert sender.tx_refused == {0x20: refused}
    # every frame the node counted as sent is on the bus, and only those: none lost unknown
    assert sender.tx_counts == {0x20: len(results) - refused} and len(heard) == len(results) - refused
    expect = [bytes([i & 0xFF] * 8) for i, ok in enumerate(results) if ok]
    assert [bytes(m.data) for m in heard] == expect


# --------------------------------------------------------------------------------------------------
# can-utils beside a run


class CanUtil:
    """A can-utils program in the background, line-buffered into a file; stopped with SIGINT."""

    def __init__(self, argv, path: Path):
        self.path = path
        self.f = open(path, "w")
        self.p = subprocess.Popen(["stdbuf", "-oL", *argv], stdout=self.f, stderr=subprocess.PIPE, text=True)

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self.f.close()
        return self.path.read_text()


def _candump_ready(dump: CanUtil, timeout_s=30.0):
    """candump is listening once a probe frame sent now shows up in its file."""
    with can.Bus(interface="socketcan", channel="vcan0") as b:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            b.send(_msg(UNUSED_ID, b"PROBE\x00\x00\x00"))
            time.sleep(0.2)
            if f"{UNUSED_ID:03X}#" in dump.path.read_text():
                return
    pytest.fail("candump did not start listening")


def _per_id(frames, skip=(UNUSED_ID,)):
    seqs = {}
    for m in frames:
        if m.arbitration_id not in skip:
            seqs.setdefault(m.arbitration_id, []).append(bytes(m.data))
    return seqs


def test_candump_records_the_same_run_as_our_logger(tmp_path):
    _need("candump", "stdbuf")
    dump = CanUtil(["candump", "-L", "vcan0"], tmp_path / "candump.log")
    try:
        _candump_ready(dump)
        sc = replace(build("ramp-climb"), duration_s=6.0)
        rec, info = run_over_bus(sc, "ndob-pitchref", bus="socketcan", out_dir=tmp_path / "run")
        time.sleep(0.5)
    finally:
        text = dump.stop()
    assert not info["errors"], info["errors"]
    with can.LogReader(str(tmp_path / "candump.log")) as r:
        theirs = _per_id(list(r))
    with can.LogReader(info["log"]["candump"]) as r:
        ours = _per_id(list(r))
    n = sum(map(len, ours.values()))
    print(f"\ncandump -L vcan0: {sum(map(len, theirs.values()))} frames; twip run's logger: {n} frames")
    assert n > 6.0 * 500 * 10
    assert theirs.keys() == ours.keys()
    for i in ours:
        assert theirs[i] == ours[i], f"0x{i:X}: candump {len(theirs[i])} frames, ours {len(ours[i])}"
    # cantools decodes candump's log (its own log reader, not ours)
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(REPO / "dbc/twip.dbc")],
        input=text,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-500:]
    decoded = [ln for ln in r.stdout.splitlines() if "DriveCmd(" in ln or "MotorCmd_R(" in ln]
    assert len(decoded) >= len(ours[ID["MotorCmd_R"]]), len(decoded)


def _run_in_thread(sc, mode, out, **kw):
    box = {}

    def go():
        try:
            box["result"] = run_over_bus(sc, mode, bus="socketcan", out_dir=out, **kw)
        except Exception as e:  # noqa: BLE001 - re-raised in the test
            box["error"] = e

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th, box


def _wait_balancing(bus, timeout_s=600.0):
    t0 = time.monotonic()
    fw = DB.get_message_by_name("FwStatus")
    while time.monotonic() - t0 < timeout_s:
        m = bus.recv(1.0)
        if m is not None and m.arbitration_id == fw.frame_id:
            if fw.decode(m.data, decode_choices=False)["FwStatus_State"] == 3:
                return
    pytest.fail("the firmware never reported BALANCING")


def test_cansend_bad_crc_and_old_counter_are_counted_not_acted_on(tmp_path):
    _need("cansend")
    sc = replace(build("ramp-climb"), duration_s=8.0)
    drive = DB.get_message_by_name("DriveCmd")
    listen = can.Bus(
        interface="socketcan",
        channel="vcan0",
        can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in (ID["FwStatus"], ID["DriveCmd"])],
    )
    v_bad = 1.234  # m/s: a speed the scenario never commands
    try:
        th, box = _run_in_thread(sc, "ndob-pitchref", tmp_path / "run", foreign_ids=[ID["DriveCmd"]])
        _wait_balancing(listen)
        last = None
        while last is None:
            m = listen.recv(5.0)
            if m is not None and m.arbitration_id == ID["DriveCmd"]:
                last = m
        alive = last.data[1] & 0x0F
        sig = drive.decode(last.data, decode_choices=False)
        sig["DriveCmd_VelRef"] = v_bad
        bad_crc = bytearray(drive.encode(sig))
        protect(bad_crc, ID["DriveCmd"], alive + 1)
        bad_crc[0] ^= 0x5A
        old = bytearray(drive.encode(sig))
        protect(old, ID["DriveCmd"], alive - 3)  # three counts back: WRONG_SEQUENCE
        for data in (bad_crc, old):
            subprocess.run(["cansend", "vcan0", f"{ID['DriveCmd']:03X}#{bytes(data).hex().upper()}"], check=True)
            time.sleep(0.05)
        th.join(900)
    finally:
        listen.shutdown()
    assert "error" not in box, box.get("error")
    rec, info = box["result"]
    assert not info["errors"], info["errors"]
    assert info["record"]["foreign"] == {"0x50": 2}, info["record"]  # both on the bus, beyond the host's own
    st = info["status"]
    host = st["e2e"]["host"]
    print(f"\ncansend: bad CRC and old alive counter into a climb; firmware's host E2E counters: {host}")
    assert host["wrong_crc"] == 1, host
    assert host["wrong_sequence"] >= 1, host
    assert st["state"] == "BALANCING"
    # never acted on: the firmware's velocity reference never took the injected value
    with can.LogReader(info["log"]["candump"]) as r:
        refs = [
            DB.decode_message(m.arbitration_id, m.data)["TelemRef_VelRef"]
            for m in r
            if m.arbitration_id == ID["TelemRef"]
        ]
    assert refs and all(abs(v - v_bad) > 1e-3 for v in refs)


def _tx_packets(dev="vcan0") -> int:
    """Frames sent on the interface since it came up, the kernel's count (vcan counts every frame)."""
    return int(Path(f"/sys/class/net/{dev}/statistics/tx_packets").read_text())


def test_the_recorder_keeps_an_ignored_id_out_in_the_kernel(tmp_path):
    """``tools.capture --ignore-id``: two inverted filters, joined, keep exactly those IDs out."""
    from tools.buslog import BusLogger

    keep = [ID["Sync"], ID["MotorCmd_R"], 0x123]
    with open_node_bus(VCAN0) as tx:
        with BusLogger(VCAN0, tmp_path, ignore_ids=[UNUSED_ID, 0x124]) as logger:
            for k in range(20):
                for i in (*keep, UNUSED_ID, 0x124):
                    tx.send(_msg(i, bytes([k]) * 8))
        summary = logger.summary
    with can.LogReader(logger.paths["candump"]) as r:
        got = [m.arbitration_id for m in r]
    print(f"\nrecorder, --ignore-id 0x7FF and 0x124: {summary['captured']} frames, per ID {summary['per_id']}")
    assert summary["ignored_ids"] == ["0x7FF", "0x124"]
    assert sorted(got) == sorted(keep * 20)


@pytest.mark.long
def test_cangen_flood_is_dropped_in_the_kernel_and_the_climb_goes_on(tmp_path):
    """``cangen vcan0 -g 0 -I 7FF`` during the climb. The flood is kept out of the recorder in the
    kernel too (``ignore_ids``: on an emulated machine a Python recorder taking every flood frame
    falls behind the run), so it is counted by the kernel: the interface's frames during the run
    (``tx_packets``) less the frames of the record."""
    _need("cangen")
    sc = build("ramp-climb")
    tx0 = _tx_packets()
    gen = CanUtil(
        ["cangen", "vcan0", "-g", "0", "-I", f"{UNUSED_ID:03X}", "-L", "8", "-D", "i"], tmp_path / "cangen.out"
    )
    try:
        # the recorder's kernel filter is set just after its socket is bound: flood frames of that
        # instant are in the record, declared (foreign_ids) and counted there
        rec, info = run_over_bus(
            sc,
            "ndob-pitchref",
            bus="socketcan",
            out_dir=tmp_path / "run",
            ignore_ids=[UNUSED_ID],
            foreign_ids=[UNUSED_ID],
        )
    finally:
        gen.stop()
    in_record = info["record"]["foreign"].get(f"0x{UNUSED_ID:X}", 0)
    flood = _tx_packets() - tx0 - (info["frames"] - in_record)
    assert not info["errors"], info["errors"]
    st = info["status"]
    m = metrics.compute(rec, sc)
    print(
        f"\ncangen -g 0 -I {UNUSED_ID:03X} during ramp-climb: {flood} flood frames on vcan0 (tx_packets less the "
        f"run's {info['frames'] - in_record} frames; {in_record} of the flood in the record); "
        f"firmware {st['state']} after {st['ticks']} ticks, unknown frames "
        f"{st['unknown_frames']}, kernel drops {st['rx_dropped_in_kernel']}, filter {st['kernel_filter']}; "
        f"v RMSE {m['velocity_rmse_mps']:.4f} m/s, fell {m['fell']}"
    )
    assert flood > 10 * st["ticks"], flood  # a flood: many frames per tick, on the bus the whole climb
    assert st["state"] == "BALANCING" and not m["fell"]
    assert st["kernel_filter"].startswith("can_filters")
    assert st["unknown_frames"] == 0 and st["rx_dropped_in_kernel"] == 0  # never reached the firmware
    assert st["missed_feedback"] == 0


@pytest.mark.long
def test_canbusload_agrees_with_twip_busload(tmp_path):
    """canbusload (worst-case bit stuffing by default, as ``twip busload``) on vcan0 during a 500 Hz
    lockstep run (an emulated machine cannot hold 500 Hz in real time: there the firmware faulted on
    IMU timeouts), against ``twip busload --with-sim`` (``hal.busload.summary``) at the tick rate the
    run achieved in each of canbusload's one-second blocks (the Sync frames of the run's log in that
    second): a lockstep run's frames per tick are those of a real-time run, and it is the frames
    per tick and the bits per frame that are compared, second by second."""
    from hal.busload import summary

    _need("canbusload", "stdbuf")
    sc = replace(build("ramp-standstill"), duration_s=14.0)
    load = CanUtil(["canbusload", "-t", "vcan0@1000000"], tmp_path / "canbusload.out")
    try:
        rec, info = run_over_bus(sc, "pid", bus="socketcan", out_dir=tmp_path / "run")
    finally:
        text = load.stop()
    assert not info["errors"], info["errors"]
    # one block a second: "canbusload 2026-12-16 17:37:57 (worst case bitstuffing)", then
    # " vcan0@1000000  FRAMES  BITS  DATABITS  LOAD%"
    blocks = re.findall(
        r"canbusload (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \(worst case bitstuffing\)\s*\n"
        r"\s*vcan0@1000000\s+(\d+)\s+(\d+)\s+\d+\s+\d+%",
        text,
    )
    assert blocks, text[-2000:]
    with can.LogReader(info["log"]["candump"]) as r:
        log = [(m.timestamp, m.arbitration_id) for m in r]
    syncs = [t for t, i in log if i == ID["Sync"]]
    drives = [t for t, i in log if i == ID["DriveCmd"]]
    rows = []
    for stamp, frames, bits in blocks:
        t_end = time.mktime(time.strptime(stamp, "%Y-%m-%d %H:%M:%S"))
        n = sum(1 for t in syncs if t_end - 1.0 <= t < t_end)
        nd = sum(1 for t in drives if t_end - 1.0 <= t < t_end)
        rows.append((stamp, int(frames), int(bits), n, nd))
    # whole seconds inside the run (a Sync in the second before and after too): start-up excluded
    busy = [r for i, r in enumerate(rows) if 0 < i < len(rows) - 1 and r[3] and rows[i - 1][3] and rows[i + 1][3]]
    assert len(busy) >= 5, rows
    theirs = sum(r[2] for r in busy)
    # twip busload --with-sim counts the simulator's DriveCmd every tick (its worst case: a command
    # that changes every tick); the scenario node sends it at its 20 ms cycle of sim time and on
    # every change, which no static budget knows: that row is taken from the log's count
    drive_bits = next(m["bits_per_frame"] for m in summary(500.0, 0.6, 5, True)["messages"] if m["name"] == "DriveCmd")
    ours = sum(summary(r[3], 0.6, 5, True)["bits_per_s"] - r[3] * drive_bits + r[4] * drive_bits for r in busy)
    rate = sum(r[3] for r in busy) / len(busy)
    ratio = theirs / ours
    print(
        f"\ncanbusload -t vcan0@1000000 over {len(busy)} s of a 500 Hz lockstep run: {theirs / len(busy):.0f} bit/s "
        f"(load {theirs / len(busy) / 1e4:.1f} %); twip busload --with-sim at the achieved {rate:.1f} ticks/s: "
        f"{ours / len(busy):.0f} bit/s (load {ours / len(busy) / 1e4:.1f} %); ratio {ratio:.3f}; "
        f"at 500 Hz twip busload says {summary(500.0, 0.6, 5, True)['bits_per_s']:.0f} bit/s"
    )
    for stamp, frames, bits, n, nd in busy:
        print(f"  {stamp}: canbusload {frames} frames {bits} bits; {n} Syncs, {nd} DriveCmd in the log")
    assert abs(ratio - 1.0) <= 0.05, ratio


@pytest.mark.long
def test_lockstep_speed_over_vcan_against_udp_in_the_same_machine():
    """The real-time factor of a lockstep run over socketcan and over udp_multicast, back to back,
    twice (a ratio: an emulated machine's absolute speed means nothing)."""
    from tools.bench.lockstep import bench_lockstep

    rounds = []
    for _ in range(2):
        r = bench_lockstep(4.0, transports=("socketcan", "udp_multicast"), repeats=1)
        for t in ("socketcan", "udp_multicast"):
            assert r[t].get("rtf"), (t, r[t])
        rounds.append((r["socketcan"]["rtf"], r["udp_multicast"]["rtf"]))
    for vc, udp in rounds:
        print(f"\nlockstep rtf: socketcan (vcan0) {vc:.3f}, udp_multicast {udp:.3f}, ratio vcan/udp {vc / udp:.2f}")
    assert all(vc > 0 and udp > 0 for vc, udp in rounds)
