"""A short soak (``twip soak``, tools/soak.py and sim_bus/soak.py) over udp_multicast in lockstep: two
simulated minutes of the climb and the standstill back to back with random faults injected and
cleared (45 s in make test); the 2-hour soak is run by hand (docs/safety.md). Nothing here depends on the machine's
speed: the figures are ticks, frames and heap blocks."""

from __future__ import annotations

import pytest

from tools.soak import format_report, run_soak

pytestmark = [pytest.mark.bus, pytest.mark.slow]


# make test: 45 simulated s (three segments with seed 0: a FAULT and the reset after it, a fault
# ridden through); make test-all: the two minutes
@pytest.mark.parametrize(
    "sim_s, min_segments, mem_every", [(45.0, 3, 2000), pytest.param(120.0, 5, 5000, marks=pytest.mark.full)]
)
def test_a_soak(tmp_path, sim_s, min_segments, mem_every):
    r = run_soak(sim_s, tmp_path / "soak", seed=0, mem_every_ticks=mem_every)
    print("\n" + format_report(r))
    assert not r["errors"], r["errors"]
    assert r["ticks"] == r["ticks_planned"] == int(sim_s * 500)
    # the record: every frame the two nodes sent is in the log, per ID, and the kernel dropped none
    assert r["record_complete"] and r["frames_lost"] == 0 and r["kernel_drops"] == 0
    assert r["frames_logged"] == r["frames_sent"] > r["ticks"] * 10
    # scenarios back to back, a fault in each, the host resetting between them (after each FAULT too)
    import json

    segs = json.loads((tmp_path / "soak" / "soak.json").read_text())["segments_list"]
    assert len(segs) >= min_segments and r["resets"] == len(segs) - 1
    assert {s["scenario"] for s in segs} == {"ramp-climb", "ramp-standstill"}
    assert r["faults_injected"] >= min_segments - 1 and r["faults_detected"] >= r["faults_injected"] - 1
    assert r["fw_faults"] >= 1 and r["resets_after_fault"] >= 1
    # every segment that ran for a while balanced, the ones after a FAULT included: the reset works
    assert all(s["balanced"] for s in segs if s["sim_s"] > 1.0), [s for s in segs if not s["balanced"]]
    # the firmware's memory: sampled, flat (one leaked object per tick would be a block per tick: 11,250
    # over the second half of the short soak, 30,000 of the long one)
    m = r["memory"]
    assert m["samples"] >= 10
    assert abs(m["second_half_growth"]["heap_blocks"]) < 500 and m["second_half_growth"]["rss_kb"] < 2048
