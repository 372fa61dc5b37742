"""tools.bench and ``twip bench``: every piece runs and gives well-formed figures.

Nothing here asserts a speed (these machines stall processes for tens of ms): only shapes, keys,
finite numbers and the correctness of what is timed (the replayed tick reproduces the recorded
closed loop, the naive tick sends the same frames)."""

from __future__ import annotations

import json
import math

import pytest
from conftest import run_twip

from sim_bus import kernel
from tools import bench as B

DIST_KEYS = {"n", "median", "p99", "p999", "max", "mean"}


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def well_formed_dist(d: dict, n: int) -> None:
    assert DIST_KEYS <= set(d)
    assert d["n"] == n
    for k in DIST_KEYS - {"n"}:
        assert finite(d[k]) and d[k] >= 0.0
    assert d["median"] <= d["p99"] <= d["p999"] <= d["max"] + 1e-9


@pytest.fixture(scope="module")
def rec():
    return B.record_feedback(1200)


def test_machine_and_timer():
    m = B.machine()
    assert {"nproc", "cpu_model", "python", "platform", "numpy", "cantools", "python_can"} <= set(m)
    assert isinstance(m["cpu_model"], str) and m["cpu_model"]
    t = B.timer_overhead_ns(1000)
    assert t["n"] == 1000 and finite(t["median"]) and t["median"] >= 0 and t["min"] >= 0


def test_bench_step():
    r = B.bench_step(300, modes=("pid", "ndob-pitchref"), warmup=50)
    assert set(r) == {"pid", "ndob-pitchref"}
    for d in r.values():
        well_formed_dist(d, 300)
        assert finite(d["batched_mean"]) and d["batched_mean"] >= 0.0
        assert d["tipped"] is False


def test_recording_replays_the_closed_loop_exactly(rec):
    assert rec.n == 1200 and len(rec.blob) == 32 * 1200 and len(rec.torques) == 2 * 1200
    assert any(abs(t) > 0.01 for t in rec.torques)  # the closed loop did something
    t = B.FastTick(rec)
    assert B.replay_torque_error(t, rec.n) == 0.0  # deterministic: same frames, same torques
    c = t.check()
    assert c["state"] == "BALANCING" and c["missed_feedback"] == 0 and c["e2e_rejected"] == 0
    assert c["steps"] == rec.n
    with pytest.raises(ValueError):
        t.run(rec.n - 1, 2)  # beyond the recording


def test_naive_tick_is_the_same_math(rec):
    v = B.verify_naive(rec, 600)
    assert v["frames_fast"] == v["frames_naive"] > 600 * 3
    assert v["frames_differing"] == 0
    assert v["fast_vs_recorded_torque_nm"] == 0.0
    assert v["naive_vs_recorded_torque_nm"] < 1e-9
    assert v["codecs_swapped"] > 10
    assert v["naive"]["state"] == "BALANCING"


def test_bench_tick(rec):
    r = B.bench_tick(rec, 400, 100, warmup=100, verify_ticks=100)
    well_formed_dist(r["tick_us"], 400)
    well_formed_dist(r["naive_tick_us"], 100)
    for key in ("tick_us", "naive_tick_us"):
        assert finite(r[key]["status_tick_median"]) and finite(r[key]["plain_tick_median"])
    assert finite(r["tick_speedup"]) and r["tick_speedup"] > 0
    tr = r["tick_speedup_rounds"]  # 10 alternating blocks, every sample of both filled
    assert tr["rounds"] == 10 and 0 < tr["min"] <= tr["median"] <= tr["max"]
    assert r["tick_us"]["n"] == 400 and r["naive_tick_us"]["n"] == 100
    assert r["mode"] == "ndob-pitchref"
    assert r["tick_check"]["fast"]["state"] == "BALANCING"
    assert r["tick_check"]["fast"]["steps"] == 100 + 400  # warm-up, then the blocks, each tick once


def test_bench_tick_blocks_continue_the_recording(rec):
    """Alternating blocks must replay consecutive ticks, not restart: a replay that skipped or
    repeated ticks would break the alive-counter sequence and show as rejected frames."""
    r = B.bench_tick(rec, 300, 60, warmup=50, verify_ticks=50, rounds=3)
    for side in ("fast", "naive"):
        assert r["tick_check"][side]["e2e_rejected"] == 0 and r["tick_check"][side]["missed_feedback"] == 0


def test_bench_alloc(rec):
    r = B.bench_alloc(rec, 400, 100, warmup=200, start_tick=100)
    for k in ("heap_growth_blocks", "gc_collections", "tracemalloc_growth_b", "tracemalloc_growth_project_b"):
        assert isinstance(r[k], int)
    assert r["gc_collections"] >= 0 and len(r["gc_collections_by_generation"]) == 3
    assert isinstance(r["tracemalloc_top"], list)
    assert {"ticks", "heap_growth_blocks", "gc_collections"} <= set(r["naive"])
    assert r["state"] == "BALANCING"


@pytest.mark.full  # 36,000 recorded ticks: make test-all (test_bench_alloc measures the same in short form)
def test_full_tick_leaves_no_heap_growth():
    """The measurement behind heap_growth_blocks, asserted: 4000 full ticks (gc on) after the
    counters have left the small-int cache (those updated every 50th tick pass 256 by tick 12,800)
    leave no block behind and trigger no collection. A tick that kept one object per tick would
    read 4000 here, and twice as many over twice the ticks. A state value that sits in the
    small-int cache at one end of the window and outside it at the other (an encoded field's raw
    count) reads as a block or two without any leak: with the standstill bleed this window read 2
    over 4000 ticks and 2 over 8000 (0 from tick 15,000). So: no more than 2, and none that grows
    with the ticks."""
    growth = {}
    for n in (4000, 8000):
        r = B.record_feedback(B.alloc_ticks_needed(n, warmup=1000, start_tick=13_000))
        a = B.bench_alloc(r, n, 100, warmup=1000, start_tick=13_000)
        assert a["state"] == "BALANCING"
        assert a["gc_collections"] == 0 and a["gc_unreachable_after"] == 0
        growth[n] = a["heap_growth_blocks"]
    assert max(growth.values()) <= 2 and growth[8000] <= growth[4000], growth


@pytest.mark.one_process  # counts the whole process's allocated blocks: outside pytest-xdist's workers
def test_block_counter_sees_a_leak():
    """_blocks_across is not blind: a run that keeps one small object per call is counted."""
    keep = []
    growth, counts, _ = B._blocks_across(lambda: keep.extend(object() for _ in range(1000)))
    assert 1000 <= growth <= 1010


def test_bench_plant():
    r = B.bench_plant(200)
    assert r["substeps"] == 200 * 4 and r["substep_hz"] == 2000.0
    assert finite(r["plant_steps_per_s"]) and r["plant_steps_per_s"] > 0
    assert r["fell"] is False
    plain = r["plain_python"]  # the same loop with the kernel as plain Python, for the ratio
    assert plain["substeps"] == 200 * 4 and plain["fell"] is False and plain["plant_steps_per_s"] > 0
    assert r["kernel"] == kernel.JIT_STATUS
    assert (r["jit_speedup"] > 0) if kernel.JIT else (r["jit_speedup"] is None)


def test_lockstep_in_one_process():
    import os

    before = os.sched_getaffinity(0)
    r = B.bench_lockstep(0.5, transports=("inprocess", "virtual", "virtual_one_cpu", "socketcan"))
    assert os.sched_getaffinity(0) == before  # the pinned case gives the CPUs back
    assert r["scenario"] == "ramp-climb" and r["duration_s"] == 0.5
    for t in ("inprocess", "virtual", "virtual_one_cpu"):
        assert finite(r[t]["rtf"]) and r[t]["rtf"] > 0, r[t]
        assert r[t]["sim_s"] == pytest.approx(0.5)
    cpus = B.split_cpus()
    assert r["virtual"]["cpu"] is None and r["virtual_one_cpu"]["cpu"] == (cpus[1] if cpus else None)
    assert r["virtual_one_cpu"]["state"] == "BALANCING" and r["virtual_one_cpu"]["missed_feedback"] == 0
    runs = r["inprocess"]["rtf_runs"]  # best of LOCKSTEP_REPEATS: the reported one is the highest
    assert len(runs) == B.LOCKSTEP_REPEATS["inprocess"] and r["inprocess"]["rtf"] == max(runs)
    assert len(r["virtual"]["rtf_runs"]) == 1
    assert r["virtual"]["state"] == "BALANCING" and r["virtual"]["missed_feedback"] == 0
    from hal.bus import vcan_available

    if not vcan_available("vcan0")[0]:
        assert "skipped" in r["socketcan"]


def test_sleep_baseline():
    r = B.sleep_baseline(0.05)
    assert r["n"] > 0 and r["sleep_us"] == 1000.0
    assert finite(r["median"]) and r["over_1ms"] >= 0 and r["over_10ms"] >= 0


def test_report_renders_every_section(rec):
    res = {
        "quick": True,
        "machine": B.machine(),
        "timer_overhead_ns": B.timer_overhead_ns(100),
        "step_us": B.bench_step(100, warmup=10),
        "recording": {"ticks": rec.n},
    }
    res.update(B.bench_tick(rec, 200, 50, warmup=50, verify_ticks=50))
    res["alloc"] = B.bench_alloc(rec, 200, 50, warmup=100, start_tick=100)
    res["plant"] = B.bench_plant(50)
    res["plant_steps_per_s"] = res["plant"]["plant_steps_per_s"]
    res["lockstep_rtf"] = {
        "scenario": "ramp-climb",
        "duration_s": 4.0,
        "mode": "ndob-pitchref",
        "inprocess": {"rtf": 40.0, "sim_s": 4.0, "wall_s": 0.1},
        "udp_multicast": {"error": "boom"},
        "socketcan": {"skipped": "no CAN"},
    }
    res["realtime"] = {
        "duration_s": 3.0,
        "transport": "udp_multicast",
        "rt_options": [],
        "baseline_sleep_1ms_us": B.sleep_baseline(0.02),
        "cases": [
            {
                "rate_hz": 500.0,
                "options": "",
                "state": "BALANCING",
                "ticks": 1500,
                "lateness_us": {"p50": 100.0, "p99": 900.0, "p999": 2000.0, "max": 3000.0},
                "period_jitter_us": None,
                "sync_period_us": {"n": 0},
                "errors": ["x"],
            }
        ],
    }
    text = B.format_report(res)
    for word in (
        "controller step",
        "full tick",
        "tick_speedup",
        "allocation",
        "plant",
        "lockstep",
        "skipped: no CAN",
        "error: boom",
        "baseline time.sleep(0.001)",
        "500 Hz",
    ):
        assert word in text
    json.dumps(res)  # JSON-ready


# --- twip bench ---------------------------------------------------------------------------------------


def twip(argv, capsys):
    return run_twip(argv, capsys)


def test_cli_quick_json_without_processes(capsys):
    rc, out = twip(["bench", "--quick", "--json", "--sections", "step,plant"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert d["quick"] is True
    assert set(d["step_us"]) == {"pid", "ndob", "ndob-pitchref"}
    for v in d["step_us"].values():
        well_formed_dist(v, 20_000)
    assert finite(d["plant_steps_per_s"])
    assert {"nproc", "cpu_model", "python"} <= set(d["machine"])


def test_cli_bad_sections(capsys):
    rc, _ = twip(["bench", "--sections", "step,nope"], capsys)
    assert rc == 2


@pytest.mark.slow
@pytest.mark.bus
@pytest.mark.full  # a benchmark (real-time cases included): its pieces are tested above one by one
def test_cli_quick_everything(capsys):
    """The whole ``twip bench --quick``, processes included (about a minute)."""
    rc, out = twip(["bench", "--quick", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    for k in (
        "step_us",
        "tick_us",
        "naive_tick_us",
        "tick_speedup",
        "heap_growth_blocks",
        "gc_collections",
        "lockstep_rtf",
        "realtime",
        "plant_steps_per_s",
        "machine",
    ):
        assert k in d, k
    ls = d["lockstep_rtf"]
    for t in ("inprocess", "virtual", "udp_multicast"):
        assert finite(ls[t].get("rtf")), ls[t]
    rt = d["realtime"]
    assert [c["rate_hz"] for c in rt["cases"]] == [500.0, 1000.0]
    assert rt["baseline_sleep_1ms_us"]["n"] > 0
    for c in rt["cases"]:
        assert c.get("ticks"), c  # twip-fw ran and reported (it may end in FAULT on a stalling VM)
        assert {"p50", "p99", "p999", "max"} <= set(c["lateness_us"])
