"""``alloc``: ``sys.getallocatedblocks()`` and tracemalloc across the full ticks, gc enabled, gc
collections counted with ``gc.callbacks``."""

from __future__ import annotations

import gc
import os
import sys
import tracemalloc
from typing import Callable

from .naive import NaiveTick
from .replay import FastTick, Recording


class _GcCounter:
    def __init__(self) -> None:
        self.counts = [0, 0, 0]

    def __call__(self, phase, info) -> None:
        if phase == "start":
            self.counts[info["generation"]] += 1


def _blocks_across(run: Callable[[], None]) -> tuple[int, list, int]:
    """(allocated-block growth across ``run()``, gc collections per generation during it, objects
    a full collection found unreachable right after it).

    ``sys.getallocatedblocks()`` counts the interpreter's free lists (tuples, floats, frames...) as
    allocated, so a free list whose high-water mark rises by one during the run would read as
    growth. A full collection empties them; one is done just before and just after the run (outside
    the counted window: the gc callback is attached only around ``run()``), so what remains is
    objects still alive. Cyclic garbage the run left behind would be freed by the second collection
    and is reported as the third value instead."""
    cnt = _GcCounter()
    gc.collect()
    b0 = sys.getallocatedblocks()
    b1 = sys.getallocatedblocks()
    before = sys.getallocatedblocks()
    gc.callbacks.append(cnt)
    try:
        run()
    finally:
        gc.callbacks.remove(cnt)
    unreachable = gc.collect()
    after = sys.getallocatedblocks()
    return after - before - (b1 - b0), cnt.counts, unreachable


#: the allocation run starts past this tick, so that the measured window sees no counter's first
#: values (an int counter that passes 256 leaves CPython's small-int cache: one heap block, once);
#: the first pass through the 16-bit Tick fields' range is measured and reported apart
ALLOC_START_TICK = 1 << 16


def alloc_ticks_needed(ticks: int, warmup: int = 5000, start_tick: int = ALLOC_START_TICK) -> int:
    """Recorded ticks :func:`bench_alloc` needs."""
    return start_tick + 2 * warmup + ticks


def bench_alloc(
    recording: Recording,
    ticks: int = 100_000,
    naive_ticks: int = 20_000,
    top: int = 5,
    warmup: int = 5000,
    start_tick: int = ALLOC_START_TICK,
) -> dict:
    """Heap blocks (``sys.getallocatedblocks``) and traced memory (tracemalloc) across ``ticks``
    full ticks with gc enabled, from tick ``start_tick + 2 * warmup`` on; gc collections
    counted with ``gc.callbacks``. ``first_pass``: the same across ticks ``warmup`` ..
    ``start_tick + warmup`` (start-up: every counter's first values). Needs
    :func:`alloc_ticks_needed` recorded ticks (and ``naive_ticks + 2 * warmup``)."""
    if not gc.isenabled():
        gc.enable()
    fast = FastTick(recording)
    fast.run(0, warmup)
    gc.collect()
    k_first = warmup
    first_growth, first_counts, _ = _blocks_across(lambda: fast.run(k_first, start_tick))
    k_warm = k_first + start_tick
    gc.collect()
    fast.run(k_warm, warmup)  # refill the interpreter's free lists that gc.collect() emptied
    k_meas = k_warm + warmup
    growth, counts, garbage = _blocks_across(lambda: fast.run(k_meas, ticks))
    state = fast.check()
    # tracemalloc, a fresh firmware: growth of everything traced, and of the project's own lines
    fast = FastTick(recording)
    fast.run(0, k_meas)
    tracemalloc.start(1)
    try:
        fast.run(k_meas, warmup)
        gc.collect()  # empty the free lists at both snapshots, as _blocks_across does
        s0 = tracemalloc.take_snapshot()
        fast.run(k_meas + warmup, ticks - warmup)
        gc.collect()
        s1 = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    ignore = [
        tracemalloc.Filter(False, tracemalloc.__file__),
        tracemalloc.Filter(False, "<frozen importlib._bootstrap>"),
    ]
    diff = s1.filter_traces(ignore).compare_to(s0.filter_traces(ignore), "lineno")
    total = sum(d.size_diff for d in diff)
    proj = [d for d in diff if any(p in d.traceback[0].filename for p in ("firmware_py", "hal"))]
    proj_growth = sum(d.size_diff for d in proj)
    tops = [
        {
            "where": f"{os.path.relpath(d.traceback[0].filename)}:{d.traceback[0].lineno}",
            "size_diff_b": d.size_diff,
            "count_diff": d.count_diff,
        }
        for d in sorted(diff, key=lambda d: -d.size_diff)[:top]
        if d.size_diff > 0
    ]
    # the obvious way, for contrast
    naive = NaiveTick(recording)
    nw = min(warmup, 2000)
    naive.run(0, nw)
    gc.collect()
    naive.run(nw, nw)
    ngrowth, ncounts, _ = _blocks_across(lambda: naive.run(2 * nw, naive_ticks))
    return {
        "ticks": ticks,
        "from_tick": k_meas,
        "heap_growth_blocks": int(growth),
        "gc_collections": int(sum(counts)),
        "gc_collections_by_generation": counts,
        "gc_unreachable_after": int(garbage),
        "first_pass": {
            "from_tick": k_first,
            "ticks": start_tick,
            "heap_growth_blocks": int(first_growth),
            "gc_collections": int(sum(first_counts)),
        },
        "tracemalloc_growth_b": int(total),
        "tracemalloc_growth_project_b": int(proj_growth),
        "tracemalloc_top": tops,
        "naive": {
            "ticks": naive_ticks,
            "heap_growth_blocks": int(ngrowth),
            "gc_collections": int(sum(ncounts)),
            "gc_collections_by_generation": ncounts,
        },
        "state": state["state"],
        "fault": state["fault"],
    }
