"""``twip export --mcap`` (tools/export.py): a run's log as MCAP, read back with the ``mcap`` reader.

What is held: one channel per DBC message of the run's bus plus ``/can/raw``; ``/can/raw`` carries
every frame of the log, and decoded messages + undecodable frames = frames in the log; decoded
values are cantools' decode of the same frames (value tables as ``<signal>_name``); the schemas
come from the DBC (units, value tables as enums); the run's metadata and attachments are there.
"""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from hal.dbc import load_database
from tools.export import RAW_TOPIC, TOPIC_PREFIX, export_mcap

REPO = Path(__file__).resolve().parent.parent


def read_mcap(path):
    """(channels by topic, {topic: [decoded JSON in sequence order]}, metadata, attachments, schemas)."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        msgs: dict[str, list] = {t: [] for t in chans}
        for _schema, ch, m in r.iter_messages(log_time_order=False):
            msgs[ch.topic].append((m.sequence, m.log_time, m.publish_time, json.loads(m.data)))
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        att = {a.name: a.data for a in r.iter_attachments()}
    for t in msgs:
        msgs[t].sort(key=lambda x: x[0])
    return chans, msgs, meta, att, schemas, summary


def _expected(log_path, db):
    """Per message name, the cantools decode of each of its frames in log order; and the frames."""
    by_id = {m.frame_id: m for m in db.messages}
    out: dict[str, list] = {}
    frames = []
    with can.LogReader(str(log_path)) as reader:
        for fr in reader:
            frames.append(fr)
            m = by_id.get(fr.arbitration_id)
            if m is None or fr.is_error_frame or fr.is_remote_frame:
                continue
            try:
                out.setdefault(m.name, []).append(
                    (m.decode(bytes(fr.data), decode_choices=False), m.decode(bytes(fr.data)))
                )
            except Exception:  # noqa: BLE001 - undecodable: raw only
                continue
    return out, frames


def _check_against_cantools(mcap_path, log_path, every=1):
    db = load_database()
    chans, msgs, meta, att, schemas, summary = read_mcap(mcap_path)
    expected, frames = _expected(log_path, db)
    # channels: one per DBC message (the twip bus) + the raw one
    assert set(chans) == {TOPIC_PREFIX + m.name for m in db.messages} | {RAW_TOPIC}
    assert len(chans) == len(db.messages) + 1
    # the raw channel carries every frame, in order; decoded + undecodable = frames
    raw = msgs[RAW_TOPIC]
    assert len(raw) == len(frames)
    decoded = sum(len(v) for t, v in msgs.items() if t != RAW_TOPIC)
    undecodable = sum(1 for x in raw if not x[3]["decoded"])
    assert decoded + undecodable == len(frames)
    assert summary.statistics.message_count == len(frames) + decoded
    for (_, _, pub, d), fr in list(zip(raw, frames))[::every]:
        assert d["id"] == fr.arbitration_id and d["data"] == bytes(fr.data).hex() and d["dlc"] == fr.dlc
        assert pub == int(round(fr.timestamp * 1e9))
    # decoded values: cantools' decode of the same frames (a sample: every ``every``-th per message)
    compared = 0
    for name, exp in expected.items():
        got = msgs[TOPIC_PREFIX + name]
        assert len(got) == len(exp), name
        for (_, _, _, g), (num, named) in list(zip(got, exp))[::every]:
            for sig, v in num.items():
                assert g[sig] == pytest.approx(v, abs=0, rel=1e-12), (name, sig)
                if str(named[sig]) != str(v):  # a value table entry: its name beside the number
                    assert g[f"{sig}_name"] == str(named[sig]), (name, sig)
            compared += 1
    return chans, msgs, meta, att, schemas, len(frames), decoded, undecodable, compared


def _encode(db, name, **sig):
    m = db.get_message_by_name(name)
    vals = {s.name: 0 for s in m.signals}
    vals.update({f"{name}_{k}": v for k, v in sig.items()})
    return m.frame_id, m.encode(vals, strict=False)


def test_a_synthetic_log_exports_every_frame(tmp_path):
    db = load_database()
    t = 1_700_000_000.0
    frames = []
    period_us = 2000
    for k in range(40):
        fid, data = _encode(db, "Sync", Tick=100 + k, PeriodUs=period_us)
        frames.append(can.Message(timestamp=t + k * 1e-3, arbitration_id=fid, data=data, is_extended_id=False))
        fid, data = _encode(db, "FwStatus", State=k % 4, Fault=0, Tick=100 + k)
        frames.append(can.Message(timestamp=t + k * 1e-3 + 1e-4, arbitration_id=fid, data=data, is_extended_id=False))
        fid, data = _encode(db, "TelemDist", D1=-37.48 + k * 0.01, D2=0.5, D3=-0.25, Tick=100 + k)
        frames.append(can.Message(timestamp=t + k * 1e-3 + 2e-4, arbitration_id=fid, data=data, is_extended_id=False))
    # an ID with no DBC entry, a frame of a DBC ID that cantools cannot decode (too short), an error frame
    frames.append(can.Message(timestamp=t + 0.05, arbitration_id=0x001, data=b"\x01\x02", is_extended_id=False))
    sync = db.get_message_by_name("FwStatus")
    frames.append(can.Message(timestamp=t + 0.051, arbitration_id=sync.frame_id, data=b"\x01", is_extended_id=False))
    frames.append(can.Message(timestamp=t + 0.052, arbitration_id=0, is_error_frame=True, data=b""))
    run = tmp_path / "run"
    run.mkdir()
    with can.CanutilsLogWriter(str(run / "bus.log"), channel="udp0") as w:
        for fr in frames:
            w.on_message_received(fr)
    (run / "info.json").write_text(
        json.dumps(
            {
                "scenario": "ramp-climb",
                "controller": "ndob-pitchref",
                "realtime": False,
                "ticks": 40,
                "bus": {"interface": "udp_multicast"},
                "argv": {"sim": ["sim", "ramp-climb", "--seed", "7"], "fw": ["fw", "--controller", "ndob-pitchref"]},
            }
        )
    )
    s = export_mcap(run, quiet=True)
    assert Path(s.path) == run / "run.mcap"
    assert (s.frames, s.undecodable, s.decoded) == (len(frames), 3, len(frames) - 3)
    assert s.unknown_ids == {"0x1": 1}
    assert s.channels == len(db.messages) + 1 and s.clock == "tick"
    chans, msgs, meta, att, schemas, n, decoded, undecodable, compared = _check_against_cantools(
        s.path, run / "bus.log"
    )
    assert (n, decoded, undecodable) == (len(frames), len(frames) - 3, 3)
    assert compared == 120
    raw = [x[3] for x in msgs[RAW_TOPIC]]
    assert [r for r in raw if not r["decoded"]] == [
        {**raw[-3], "id": 1, "name": None},
        {**raw[-2], "name": "FwStatus", "dlc": 1},
        {**raw[-1], "error": True},
    ]
    # the value tables: FwStatus_State is a number and its DBC name
    st = [x[3] for x in msgs[TOPIC_PREFIX + "FwStatus"]]
    table = {int(k): str(v) for k, v in sync.get_signal_by_name("FwStatus_State").choices.items()}
    assert [d["FwStatus_State_name"] for d in st] == [table[k % 4] for k in range(40)]
    # the schema from the DBC: units, value tables as enums
    sch = json.loads(schemas[chans[TOPIC_PREFIX + "FwStatus"].schema_id].data)
    assert sch["properties"]["FwStatus_State_name"]["enum"] == [*table.values(), None]
    d1 = json.loads(schemas[chans[TOPIC_PREFIX + "TelemDist"].schema_id].data)["properties"]["TelemDist_D1"]
    assert d1["unit"] == db.get_message_by_name("TelemDist").get_signal_by_name("TelemDist_D1").unit
    assert chans[TOPIC_PREFIX + "FwStatus"].metadata["frame_id"] == f"0x{sync.frame_id:X}"
    # the tick clock: each frame at its tick's simulated time (plus its offset after the Sync)
    sync_times = [x[1] for x in msgs[TOPIC_PREFIX + "Sync"]]
    assert [b - a for a, b in zip(sync_times, sync_times[1:])] == [period_us * 1000] * 39
    raw_times = [x[1] for x in msgs[RAW_TOPIC]]
    assert raw_times == sorted(raw_times)
    # the run's metadata and attachments
    run_meta = meta["twip.run"]
    assert (run_meta["scenario"], run_meta["controller"], run_meta["seed"]) == ("ramp-climb", "ndob-pitchref", "7")
    assert run_meta["frames"] == str(len(frames)) and run_meta["cantools_version"]
    assert "info.json" in att and "twip.dbc" in att
    assert att["twip.dbc"] == (REPO / "dbc" / "twip.dbc").read_bytes()
    # --clock bus: log_time is the receive time
    s2 = export_mcap(run, tmp_path / "bus.mcap", clock="bus", quiet=True)
    _, msgs2, *_ = read_mcap(s2.path)
    with can.LogReader(str(run / "bus.log")) as reader:
        logged = [int(round(fr.timestamp * 1e9)) for fr in reader]
    assert [x[1] for x in msgs2[RAW_TOPIC]] == logged


def test_bad_input_is_named(tmp_path, capsys):
    from tools import cli

    assert cli.main(["export", str(tmp_path), "--mcap"]) == 2
    assert "holds no bus log (bus.log or bus.blf)" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "nowhere"), "--mcap"]) == 2
    assert "is not a run directory" in capsys.readouterr().err
    (tmp_path / "bus.log").write_text("")
    assert cli.main(["export", str(tmp_path)]) == 2
    assert "--mcap" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.bus
@pytest.mark.full  # the whole climb: make test-all (the export itself: the synthetic log above)
def test_a_recorded_climb_exports_as_mcap(tmp_path, capsys):
    """``twip run ramp-climb --mcap``: the recorded climb, read back and checked against cantools."""
    from tools import cli

    out = tmp_path / "climb"
    rc = cli.main(
        ["run", "ramp-climb", "--controller", "ndob-pitchref", "--bus", "udp", "--out", str(out), "--json", "--mcap"]
    )
    res = json.loads(capsys.readouterr().out)
    assert rc == 0, res.get("errors")
    mcap = res["mcap"]
    assert Path(mcap["path"]) == out / "run.mcap"
    chans, msgs, meta, att, schemas, n, decoded, undecodable, compared = _check_against_cantools(
        mcap["path"], out / "bus.log", every=97
    )
    assert n == res["frames"] == mcap["frames"] and undecodable == 0
    db = load_database()
    print(
        f"\nclimb: {len(chans)} channels ({len(db.messages)} DBC messages + {RAW_TOPIC}), {n} frames in the log, "
        f"{len(msgs[RAW_TOPIC])} on {RAW_TOPIC}, {decoded} decoded + {undecodable} undecodable, "
        f"{compared} decoded messages compared with cantools, export {mcap['wall_s']} s"
    )
    assert meta["twip.run"]["scenario"] == "ramp-climb" and meta["twip.run"]["record_complete"] == "True"
    assert compared > 1000


def test_the_layout_file_is_built_from_the_dbc():
    """docs/foxglove-layout.json is what tools.export.foxglove_layout builds; every path in it names a
    channel and a field of the export (a DBC signal, or its ``_name``)."""
    from tools.export import bus_signals, foxglove_layout

    layout = foxglove_layout()
    assert json.loads((REPO / "docs" / "foxglove-layout.json").read_text()) == layout
    fields = {}
    for e in bus_signals().entries:
        fields[e.topic] = set(e.schema["properties"])
    paths = []

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k in ("value", "topicPath") and isinstance(v, str):
                    paths.append(v)
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(layout)
    assert len(paths) >= 30
    for p in paths:
        topic, _, field = p.partition(".")
        assert topic in fields, p
        assert not field or field in fields[topic], p
    panels = json.dumps(layout)
    for title in (
        "velocity and command",
        "pitch and theta_ref",
        "disturbance estimates",
        "torques",
        "state and faults",
    ):
        assert title in panels
