"""A short soak (``twip soak``, tools/soak.py and sim_bus/soak.py) over udp_multicast in lockstep: two
simulated minutes of the climb and the standstill back to back with random faults injected and
cleared; the 2-hour soak is run by hand (docs/safety.md). Nothing here depends on the machine's
speed: the figures are ticks, frames and heap blocks."""

from __future__ import annotations

import pytest

from tools.soak import format_report, run_soak

pytestmark = [pytest.mark.bus, pytest.mark.slow, pytest.mark.full]  # make test-all


def test_a_two_minute_soak(tmp_path):
    r = run_soak(120.0, tmp_path / "soak", seed=0, mem_every_ticks=5000)
    print("\n" + format_report(r))
    assert not r["errors"], r["errors"]
    assert r["ticks"] == r["ticks_planned"] == 60_000
    # the record: every frame the two nodes sent is in the log, per ID, and the kernel dropped none
    assert r["record_complete"] and r["frames_lost"] == 0 and r["kernel_drops"] == 0
    assert r["frames_logged"] == r["frames_sent"] > 60_000 * 10
    # scenarios back to back, a fault in each, the host resetting between them (after each FAULT too)
    import json

    segs = json.loads((tmp_path / "soak" / "soak.json").read_text())["segments_list"]
    assert len(segs) >= 5 and r["resets"] == len(segs) - 1
    assert {s["scenario"] for s in segs} == {"ramp-climb", "ramp-standstill"}
    assert r["faults_injected"] >= 4 and r["faults_detected"] >= r["faults_injected"] - 1
    assert r["fw_faults"] >= 1 and r["resets_after_fault"] >= 1
    # every segment that ran for a while balanced, the ones after a FAULT included: the reset works
    assert all(s["balanced"] for s in segs if s["sim_s"] > 1.0), [s for s in segs if not s["balanced"]]
    # the firmware's memory: sampled, flat (one leaked object per tick would be 30,000 blocks here)
    m = r["memory"]
    assert m["samples"] >= 10
    assert abs(m["second_half_growth"]["heap_blocks"]) < 500 and m["second_half_growth"]["rss_kb"] < 2048
