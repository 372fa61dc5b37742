"""The bus record loses nothing, and knows it (docs/record.md).

* :func:`tools.completeness.check` on made-up counts: equal counts are complete, every other case
  names what is wrong;
* a real lockstep run over udp_multicast: frames logged = frames sent, per ID, against the nodes'
  own counters and the kernel's drop counter, and the counters agree with the protocol (one Sync
  and one MotorCmd per tick);
* a recorder that cannot keep up (a small receive buffer and a stall, ``TWIP_CAPTURE_STALL``):
  ``twip run`` exits 1, names the loss, prints no metrics, and ``info.json`` holds the count;
* the recorder process writes its logs when it is stopped, and when its parent dies.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import can
import pytest

from hal.bus import open_bus, unique_udp_channel
from sim_bus.scenarios import build
from tools.buslog import BusLogger
from tools.busrun import check_record, run_over_bus
from tools.completeness import check, message_names

NAMES = message_names()
ID = {v: k for k, v in NAMES.items()}


# --- the check itself ----------------------------------------------------------------------------


def test_equal_counts_are_complete():
    c = check({"0x10": 5, "0x20": 3}, {"twip-fw": {"0x10": 5}, "twip-sim": {"0x20": 3}}, kernel_drops=0)
    assert c.complete is True and c.logged == 8 and not c.lost and not c.extra
    assert c.message().startswith("complete: 8 frames logged = 8 sent")


def test_a_lost_frame_is_named_per_message():
    sync = ID["Sync"]
    c = check({f"0x{sync:X}": 9}, {"twip-fw": {f"0x{sync:X}": 10}}, kernel_drops=1)
    assert c.complete is False
    assert c.lost == {"Sync": 1} and c.lost_frames == 1 and c.kernel_drops == 1
    msg = c.message()
    assert "1 of 10 frames sent are not in the log" in msg and "Sync 1" in msg and "kernel dropped 1" in msg


def test_kernel_drops_alone_fail_and_extra_frames_fail():
    assert check({"0x10": 5}, {"a": {"0x10": 5}}, kernel_drops=2).complete is False
    c = check({"0x10": 5, "0x7FF": 1}, {"a": {"0x10": 5}}, kernel_drops=0)
    assert c.complete is False and c.extra == {"0x7FF": 1} and "no node of this run sent" in c.message()


def test_frames_of_a_declared_foreign_sender_are_counted_not_extra():
    """cangen or cansend beside a run: frames of IDs declared foreign beyond what the nodes sent
    are counted in ``foreign``; a node's own frames of such an ID are still checked for loss."""
    logged = {"0x50": 12, "0x7FF": 100, "0x10": 5}
    sent = {"sim": {"0x50": 10}, "fw": {"0x10": 5}}
    assert check(logged, sent, kernel_drops=0).complete is False  # undeclared: another sender
    c = check(logged, sent, kernel_drops=0, foreign_ids=[0x50, 0x7FF])
    assert c.complete is True and not c.extra and c.foreign == {"0x50": 2, "0x7FF": 100}
    assert c.logged == 117 and "+ 102 foreign" in c.message()
    c = check({"0x50": 9, "0x7FF": 100}, {"sim": {"0x50": 10}}, kernel_drops=0, foreign_ids=[0x50, 0x7FF])
    assert c.complete is False and c.lost == {"DriveCmd": 1} and c.foreign == {"0x7FF": 100}


def test_tick_gaps_fail_and_a_silent_node_cannot_be_checked():
    assert check({"0x10": 5}, {"a": {"0x10": 5}}, tick_gaps={"TruthVel": 3}).complete is False
    c = check({"0x10": 5, "0x20": 7}, {"a": {"0x10": 5}, "b": None}, kernel_drops=0)
    assert c.complete is None and c.unverified == ["b"] and not c.extra  # b's frames are not "extra"
    assert "b reported no transmit counters" in c.message()
    # but a loss among the reporting node's frames is still a loss
    assert check({"0x10": 4}, {"a": {"0x10": 5}, "b": None}).complete is False


# --- real runs -----------------------------------------------------------------------------------


@pytest.mark.bus
def test_a_lockstep_run_logs_every_frame_the_nodes_sent(tmp_path):
    sc = replace(build("ramp-climb"), duration_s=4.0)
    rec, info = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "run")
    r = info["record"]
    assert r["complete"] is True, r["message"]
    assert r["lost_frames"] == 0 and r["kernel_drops"] == 0 and not r["extra"] and not r["tick_gaps"], r
    assert r["logged"] == r["sent"]["twip-fw"] + r["sent"]["twip-sim"] == info["frames"], (r, info["frames"])
    # the counters are the protocol's: one Sync and one answer of each device per tick, one
    # command per drive per tick and the zero-torque command of the shutdown
    per_id = json.loads((tmp_path / "run" / "capture.json").read_text())["per_id"]
    ticks = info["status"]["ticks"]
    assert ticks == 2000 and rec.n == ticks, (ticks, rec.n, info["status"])
    counts = {name: per_id.get(f"0x{ID[name]:X}") for name in ID}
    for name in ("Sync", "TruthVel", "TruthPose", "ImuMotion", "MotorFb_R"):
        assert counts[name] == ticks, (name, counts, info["status"])
    for name in ("MotorCmd_R", "MotorCmd_L"):
        assert counts[name] == ticks + 1, (name, counts, info["status"])
    # and the candump log holds exactly what the recorder counted
    with can.LogReader(str(info["log"]["candump"])) as reader:
        assert sum(1 for _ in reader) == r["logged"]
    assert "bus.raw" not in os.listdir(tmp_path / "run")


LOSSY = {"TWIP_CAPTURE_STALL": "3000:1.5", "TWIP_CAPTURE_RCVBUF": "65536"}


@pytest.mark.bus
@pytest.mark.parametrize(
    "argv",
    [
        ["compare", "payload-longitudinal", "--controllers", "pid"],
        # the same check in each command: compare in make test, demo and faults in make test-all
        pytest.param(["demo", "--scenarios", "payload-longitudinal"], marks=pytest.mark.full),
        pytest.param(["faults", "--only", "none", "--scenarios", "climb"], marks=pytest.mark.full),
    ],
    ids=["compare", "demo", "faults"],
)
def test_compare_demo_and_faults_fail_on_an_incomplete_record(tmp_path, argv):
    """The commands that print tables from bus runs: exit 1 with the loss named, no table row
    from the lossy run."""
    out = ["--out", str(tmp_path / "f")] if argv[0] == "faults" else ["--plot", str(tmp_path / "p")]
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", *argv, *out],
        capture_output=True,
        text=True,
        env={**os.environ, **LOSSY},
        timeout=600,
        cwd=tmp_path,
    )
    assert r.returncode == 1, (r.stdout[-2000:], r.stderr[-2000:])
    assert "record incomplete" in r.stderr and "frames sent are not in the log" in r.stderr, r.stderr[-2000:]
    if argv[0] == "faults":
        assert "FAILED" in r.stdout
    else:
        assert " pid " not in r.stdout  # no metrics row


@pytest.mark.bus
# make test-all; make test fails an incomplete record in test_compare_demo_and_faults_fail_on_an_incomplete_record
@pytest.mark.full
def test_a_recorder_that_cannot_keep_up_fails_the_run_and_names_the_loss(tmp_path):
    """The recorder stops reading for 1.5 s with a 64 KiB receive buffer: thousands of frames
    overflow it. The run must fail (exit 1), name the loss per message, print no table."""
    env = {**os.environ, **LOSSY}
    out = tmp_path / "lossy"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "ramp-climb",
            "--controller",
            "pid",
            "--bus",
            "udp",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 1, (r.stdout[-2000:], r.stderr[-2000:])
    assert "record incomplete" in r.stderr and "frames sent are not in the log" in r.stderr, r.stderr[-2000:]
    assert "kernel dropped" in r.stderr
    assert "v RMSE" not in r.stdout  # no metrics from an incomplete record
    info = json.loads((out / "info.json").read_text())
    rec = info["record"]
    assert rec["complete"] is False and rec["lost_frames"] > 1000
    assert rec["lost_frames"] == rec["kernel_drops"]  # the nodes' counters and the kernel's agree
    assert rec["lost"] and all(v > 0 for v in rec["lost"].values())
    assert any("record incomplete" in e for e in info["errors"])


@pytest.mark.bus
def test_the_recorder_writes_its_logs_when_its_parent_dies(tmp_path):
    """A recorder whose parent is SIGKILLed gets SIGHUP (PR_SET_PDEATHSIG) and still writes
    both logs and its summary, with every frame that was sent before."""
    cfg = unique_udp_channel()
    script = (
        "import sys, time\n"
        "from hal.bus import BusConfig\n"
        "from tools.buslog import BusLogger\n"
        f"cfg = BusConfig('udp_multicast', {cfg.channel!r}, None, {cfg.kwargs!r})\n"
        f"log = BusLogger(cfg, {str(tmp_path / 'run')!r}).start()\n"
        "print(log.ready['pid'], flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        rec_pid = int(parent.stdout.readline())
        bus = open_bus(cfg)
        try:
            for i in range(500):
                bus.send(can.Message(arbitration_id=0x123, data=i.to_bytes(2, "little"), is_extended_id=False))
        finally:
            bus.shutdown()
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (tmp_path / "run" / "capture.json").exists():
            time.sleep(0.1)
    finally:
        parent.kill()
    summary = json.loads((tmp_path / "run" / "capture.json").read_text())
    assert summary["per_id"] == {"0x123": 500} and summary["kernel_drops"] == 0 and not summary["errors"]
    with can.LogReader(str(tmp_path / "run" / "bus.log")) as reader:
        got = [int.from_bytes(m.data, "little") for m in reader]
    assert got == list(range(500))
    # and it ends by itself (gone, or a zombie waiting for whoever adopted it)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and _alive(rec_pid):
        time.sleep(0.1)
    assert not _alive(rec_pid)


@pytest.mark.bus
def test_an_orphaned_recorder_records_until_the_nodes_report_files_exist(tmp_path):
    """After a SIGHUP (its parent died) the recorder keeps recording until every --await-file exists:
    frames sent 3 s later (past the 2.5 s quiet it waits without files) are in the log, and the
    summary says why it stopped. Told apart from a stop by the signal, not by getppid()."""
    cfg = unique_udp_channel()
    out, report = tmp_path / "run", tmp_path / "run" / "fw.report.json"
    argv = [sys.executable, "-m", "tools.capture", "--out", str(out), "--interface", "udp_multicast"]
    argv += ["--channel", cfg.channel, "--port", str(cfg.kwargs["port"]), "--await-file", str(report)]
    rec = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert "ready" in json.loads(rec.stdout.readline())
        rec.send_signal(signal.SIGHUP)
        time.sleep(3.0)
        bus = open_bus(cfg)
        try:
            for i in range(10):
                bus.send(can.Message(arbitration_id=0x124, data=i.to_bytes(2, "little"), is_extended_id=False))
        finally:
            bus.shutdown()
        out.mkdir(exist_ok=True)
        report.write_text("{}\n")
        rec.wait(60)
    finally:
        if rec.poll() is None:
            rec.kill()
    summary = json.loads((out / "capture.json").read_text())
    assert summary["per_id"] == {"0x124": 10}, summary
    assert summary["stop"] == "parent died; report files written"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_check_record_reads_the_nodes_counters_from_their_stdout():
    class P:
        def __init__(self, out):
            self.stdout = out

    class L:
        per_id = {"0x10": 3, "0x20": 2}
        kernel_drops = 0

    fw = P('noise\n{"status": {"ticks": 3, "tx_frames": {"0x10": 3}}}\n')
    sim = P('{"sim": {"ticks": 3, "tx_frames": {"0x20": 2}}}\n')
    assert check_record(L(), {"fw": fw, "sim": sim}).complete is True
    assert check_record(L(), {"fw": fw, "sim": P("")}).complete is None
    sim_short = P('{"sim": {"tx_frames": {"0x20": 3}}}\n')
    c = check_record(L(), {"fw": fw, "sim": sim_short})
    assert c.complete is False and c.lost == {NAMES.get(0x20, "0x20"): 1}


def test_bus_logger_refuses_to_start_when_the_recorder_cannot_listen(tmp_path):
    from hal.bus import BusConfig

    bad = BusConfig("socketcan", "nosuchcan9")
    with pytest.raises(RuntimeError, match="recorder could not listen"):
        BusLogger(bad, tmp_path).start()


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
def test_counting_sent_frames_adds_no_heap_growth():
    """NodeBus.send counts every frame (the record's reference): after the first frame of each
    ID, counting allocates nothing that outlives the send (the firmware's tick stays
    allocation-free)."""
    import gc

    from hal.bus import NodeBus

    class Null:
        def send(self, msg, timeout=None):
            pass

    nb = NodeBus.__new__(NodeBus)  # no kernel filter, no socket: the send path alone
    nb.bus, nb.tx_counts = Null(), {}
    msgs = [can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False) for i in range(12)]
    for _ in range(500):  # warm up: every ID's key exists, counts beyond the small-int cache
        for m in msgs:
            nb.send(m)
    gc.collect()
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        for _ in range(20000):
            for m in msgs:
                nb.send(m)
        after = sys.getallocatedblocks()
    finally:
        gc.enable()
    assert after - before < 20, after - before  # 240,000 sends
    assert nb.tx_counts[0x100] == 20500 and nb.tx_report()["0x10B"] == 20500


@pytest.mark.parametrize("kind", ["msgpack", "canframe"])
def test_raw_capture_converts_to_candump_and_blf(tmp_path, kind):
    """The recorder's second phase on a raw file made with python-can's own encoders (what the
    receive loop stores: udp_multicast's msgpack datagram, or SocketCAN's struct can_frame with its
    kernel timestamp, as recvmsg gives them): classic, extended, remote and FD frames come back
    whole in both logs; a torn last record (a kill mid-write) is left out."""
    from can.interfaces.socketcan.socketcan import RECEIVED_TIMESTAMP_STRUCT, build_can_frame
    from can.interfaces.udp_multicast.utils import pack_message

    from tools import capture as C

    T0 = 1.765e9  # kernel receive times are wall-clock times (BLF stores a calendar start time)
    msgs = [
        can.Message(timestamp=T0 + 0.0, arbitration_id=0x10, data=bytes([1, 2, 3]), is_extended_id=False),
        can.Message(timestamp=T0 + 0.5, arbitration_id=0x1ABCDE, data=bytes(range(8)), is_extended_id=True),
        can.Message(timestamp=T0 + 1.0, arbitration_id=0x20, is_remote_frame=True, dlc=2, is_extended_id=False),
        can.Message(
            timestamp=T0 + 1.5,
            arbitration_id=0x30,
            data=bytes(range(12)),
            is_fd=True,
            bitrate_switch=True,
            is_extended_id=False,
        ),
    ]
    raw = tmp_path / C.RAW_NAME
    with open(raw, "wb") as f:
        for m in msgs:
            if kind == "msgpack":
                p, k = pack_message(m), C.KIND_MSGPACK
            else:
                sec = int(m.timestamp)
                ts = RECEIVED_TIMESTAMP_STRUCT.pack(sec, int(round((m.timestamp - sec) * 1e9)))
                p, k = C._CF_HDR.pack(0) + ts + build_can_frame(m), C.KIND_CANFRAME
            f.write(C._HDR.pack(m.timestamp, k, len(p)) + p)
        f.write(C._HDR.pack(T0 + 2.0, k, 40) + b"\x00" * 5)  # torn
    out = C.convert(raw, tmp_path / "bus.log", tmp_path / "bus.blf", "vcan0")
    assert out["frames"] == 4 and out["undecodable"] == 0
    assert out["per_id"] == {"0x10": 1, "0x20": 1, "0x30": 1, "0x1ABCDE": 1}
    for path in ("bus.log", "bus.blf"):
        with can.LogReader(str(tmp_path / path)) as reader:
            got = list(reader)
        assert len(got) == 4, path
        for a, b in zip(got, msgs):
            assert a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id, path
            assert a.is_remote_frame == b.is_remote_frame and bytes(a.data) == bytes(b.data), path
            assert abs(a.timestamp - b.timestamp) < 1e-5, path
        assert got[3].is_fd and got[3].bitrate_switch, path


@pytest.mark.bus
@pytest.mark.slow
def test_a_sigkill_of_twip_run_loses_no_frame(tmp_path):
    """``twip run`` itself is killed with SIGKILL mid-run. The recorder is a process of its own and
    the nodes are told by PR_SET_PDEATHSIG (SIGTERM): the firmware stops, sends its last frames and
    writes its counters to fw.report.json, the simulator likewise to sim.report.json, the recorder
    drains and writes its logs. Every frame the two nodes counted as sent is in bus.log, per ID, and
    readable by python-can (candump and BLF) and cantools."""
    from hal.dbc import load_database

    run = tmp_path / "run"
    argv = [sys.executable, "-m", "tools.cli", "run", "ramp-climb", "--controller", "ndob-pitchref", "--out", str(run)]
    parent = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        raw = run / "bus.raw"
        # mid-run: a few seconds of frames in the recorder's raw file
        while time.monotonic() < deadline and not (raw.exists() and raw.stat().st_size > 4_000_000):
            time.sleep(0.1)
        assert raw.exists(), "the run did not start"
        parent.send_signal(signal.SIGKILL)  # the parent only: its children are in its session
        parent.wait(10)
        files = [run / "capture.json", run / "fw.report.json", run / "sim.report.json"]
        while time.monotonic() < deadline + 60 and not all(f.exists() for f in files):
            time.sleep(0.1)
    finally:
        if parent.poll() is None:
            parent.kill()
        try:
            os.killpg(parent.pid, signal.SIGTERM)  # whatever of the run's session is left
        except ProcessLookupError:
            pass
    summary = json.loads((run / "capture.json").read_text())
    fw = json.loads((run / "fw.report.json").read_text())["status"]
    sim = json.loads((run / "sim.report.json").read_text())["sim"]
    sent: dict[str, int] = {}
    for node in (fw["tx_frames"], sim["tx_frames"]):
        for k, v in node.items():
            sent[k] = sent.get(k, 0) + v
    assert summary["kernel_drops"] == 0 and not summary["errors"]
    db = load_database()
    with can.LogReader(str(run / "bus.log")) as reader:
        logged = list(reader)
    per_id: dict[str, int] = {}
    decoded = 0
    for m in logged:
        key = f"0x{m.arbitration_id:X}"
        per_id[key] = per_id.get(key, 0) + 1
        try:
            db.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue
        db.decode_message(m.arbitration_id, m.data)
        decoded += 1
    with can.BLFReader(str(run / "bus.blf")) as reader:
        blf = sum(1 for _ in reader)
    print(
        f"\nkilled twip run at tick {fw['ticks']} (state {fw['state']}): {len(logged)} frames in bus.log "
        f"({decoded} decoded by cantools), {blf} in bus.blf; sent: twip-fw {sum(fw['tx_frames'].values())} + "
        f"twip-sim {sum(sim['tx_frames'].values())} = {sum(sent.values())}"
    )
    assert 0 < fw["ticks"] < 11_000  # killed mid-run (the climb is 11,000 ticks)
    short = {k: (per_id.get(k), n) for k, n in sent.items() if per_id.get(k) != n}
    assert per_id == sent, f"(logged, sent) where they differ: {short}"
    assert len(logged) == blf == sum(sent.values())
