"""The controller step is allocation-free: nothing it creates outlives it."""

import gc
import math
import sys
import tracemalloc

import pytest

from firmware_py.controller import Controller
from firmware_py.params import ControllerParams


def drive(c, k0, n):
    for k in range(k0, k0 + n):
        t = k * 0.002
        c.step(0.05 * math.sin(t), 0.05 * math.cos(t), 0.01, 3.0 * t, 3.0 * t + 0.001, 0.5, 0.1)


@pytest.mark.parametrize("mode", ["pid", "ndob", "ndob-pitchref"])
@pytest.mark.parametrize("observer", ["aux", "filtered"])
def test_step_allocation_free(mode, observer):
    c = Controller(ControllerParams(mode=mode, observer=observer))
    drive(c, 0, 2000)  # warm-up
    gc.collect()
    gc.disable()
    try:
        drive(c, 2000, 10_000)  # refill the interpreter's free lists that gc.collect() emptied
        # Heap blocks: a leak of one object per step would show as >= 10,000 blocks.
        # (the int that holds a block count is itself a block: measure that overhead)
        b0 = sys.getallocatedblocks()
        b1 = sys.getallocatedblocks()
        before = sys.getallocatedblocks()
        drive(c, 12_000, 10_000)
        after = sys.getallocatedblocks()
        overhead = b1 - b0
        # Traced memory of firmware_py's lines: a handful of floats parked in CPython's float
        # free list can show (24 B each); one leaked float per step would be 240 kB.
        tracemalloc.start()
        drive(c, 22_000, 1000)
        snap0 = tracemalloc.take_snapshot()
        drive(c, 23_000, 10_000)
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
    finally:
        gc.enable()
    assert after - before - overhead <= 0, f"allocated blocks grew by {after - before - overhead}"
    filt = [tracemalloc.Filter(True, "*firmware_py*")]
    diff = snap1.filter_traces(filt).compare_to(snap0.filter_traces(filt), "filename")
    growth = sum(s.size_diff for s in diff)
    assert growth <= 10 * 24, f"traced growth in firmware_py: {growth} B"


def _live_blocks() -> int:
    gc.collect()  # empties the interpreter's free lists: what remains is alive
    return sys.getallocatedblocks()


def test_rate_limiter_holds_as_many_objects_limiting_or_tracking():
    """A run's heap count must not depend on the state it ends in: a rate limiter whose output
    were the caller's own float while tracking, and a new one while limiting, would hold one
    object more when it ends limiting (the allocation bench read 1 block of 'growth' so)."""
    from firmware_py.filters import RateLimiter

    lim = RateLimiter(1.0, 0.01)  # at most 0.01 per step

    class Caller:  # keeps its target alive between steps, as the controller's attributes do
        target = 0.0

    c = Caller()
    scale = float(len("abc"))  # targets computed at run time, not shared code constants

    def step(u):
        c.target = u
        lim.update(c.target)

    step(0.001 * scale)
    step(0.002 * scale)  # within one step of the output: tracks
    assert lim.y == c.target
    tracking = _live_blocks()
    same = _live_blocks() - tracking  # a held count is itself an object: measure that
    step(0.5 * scale)  # far away: limits
    assert lim.y < c.target
    limiting = _live_blocks()
    assert limiting - tracking == same
    lim.reset(0.0)
    assert math.copysign(1.0, lim.update(-0.0)) == -1.0  # u * 1.0 keeps the sign of zero
