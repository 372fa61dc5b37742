"""Every section in order (:func:`run_all`, what ``twip bench`` runs)."""

from __future__ import annotations

import os
import shlex
import time
from typing import Any, Callable, Sequence

from .alloc import alloc_ticks_needed, bench_alloc
from .common import SECTIONS, machine, timer_overhead_ns
from .lockstep import BUS_REPEATS, bench_lockstep
from .plant import bench_plant
from .realtime import bench_realtime, sleep_baseline
from .replay import record_feedback
from .step import bench_step
from .tick import bench_tick


def run_all(
    quick: bool = False,
    rt_options: str | Sequence[str] = "",
    sections: Sequence[str] = SECTIONS,
    progress: Callable[[str], None] | None = None,
    realtime_s: float | None = None,
    rates: Sequence[float] = (500.0, 1000.0),
) -> dict:
    """Every section in ``sections``; ``quick``: smaller counts and shorter runs."""
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise ValueError(f"sections: unknown {', '.join(bad)}; choose from {', '.join(SECTIONS)}")
    say = progress or (lambda msg: None)
    extra = shlex.split(rt_options) if isinstance(rt_options, str) else list(rt_options)
    n_step = 20_000 if quick else 100_000
    n_tick = 20_000 if quick else 100_000
    n_naive = 4_000 if quick else 20_000
    t_start = time.perf_counter()
    res: dict[str, Any] = {"quick": bool(quick), "machine": machine()}
    ov = timer_overhead_ns(100_000 if not quick else 20_000)
    res["timer_overhead_ns"] = ov
    rec = None
    if "step" in sections or "tick" in sections or "alloc" in sections:
        n_rec = max(n_tick, n_step) + 10_000
        if "alloc" in sections:
            n_rec = max(n_rec, alloc_ticks_needed(n_tick))
        say(f"recording {n_rec} ticks of closed-loop feedback")
        rec = record_feedback(n_rec)
        res["recording"] = {
            "ticks": rec.n,
            "scenario": rec.scenario,
            "mode": rec.mode,
            "rate_hz": rec.rate_hz,
            "wall_s": rec.wall_s,
        }
    if "step" in sections:
        say(f"controller step: {n_step} steps per mode")
        res["step_us"] = bench_step(n_step, overhead_ns=ov["median"], recording=rec)
    if "tick" in sections:
        say(f"full tick: {n_tick} ticks, naive {n_naive}")
        r = bench_tick(rec, n_tick, n_naive, overhead_ns=ov["median"])
        res.update(r)
    if "alloc" in sections:
        say(f"allocation across {n_tick} ticks")
        a = bench_alloc(rec, n_tick, n_naive)
        res["alloc"] = a
        res["heap_growth_blocks"] = a["heap_growth_blocks"]
        res["gc_collections"] = a["gc_collections"]
    if "plant" in sections:
        say("plant steps")
        p = bench_plant(2_000 if quick else 11_000)
        res["plant"] = p
        res["plant_steps_per_s"] = p["plant_steps_per_s"]
    if "lockstep" in sections:
        res["lockstep_rtf"] = bench_lockstep(
            4.0 if quick else None, progress=say, bus_repeats=1 if quick else BUS_REPEATS
        )
    if "realtime" in sections:
        dur = float(realtime_s if realtime_s is not None else (3.0 if quick else 20.0))
        say(f"baseline: time.sleep(0.001) for {dur:g} s")
        rt: dict[str, Any] = {
            "duration_s": dur,
            "transport": "udp_multicast",
            "baseline_sleep_1ms_us": sleep_baseline(dur),
            "rt_options": extra,
            "cases": [],
        }
        for rate in rates:
            for opts in [(), extra] if extra else [()]:
                say(f"realtime {rate:g} Hz for {dur:g} s" + (f" with {' '.join(opts)}" if opts else ""))
                case = bench_realtime(rate, dur, opts)
                case["options"] = " ".join(opts)
                rt["cases"].append(case)
        res["realtime"] = rt
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    try:
        res["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        res["loadavg_end"] = None
    return res
