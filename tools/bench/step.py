"""``step``: :meth:`Controller.step` per mode, each call timed with ``time.perf_counter_ns``; the
clock's own cost (median of back-to-back reads, ``timer_overhead_ns``) is subtracted from every
sample; a batched run (one clock read around the whole loop, minus the empty loop) gives the mean
without any per-call timer. Inputs: those of the recorded closed loop (:mod:`tools.bench.replay`)."""

from __future__ import annotations

import math
from typing import Any, Sequence

from firmware_py.controller import Controller
from firmware_py.params import MODES, ControllerParams

from .common import _dist_us, _pc, _samples, timer_overhead_ns
from .replay import Recording


def _step_inputs(n: int, dt: float = 0.002) -> list:
    """Smooth sensor inputs (pitch, rates, wheel angles, references) for ``n`` steps."""
    out = []
    for k in range(n):
        t = k * dt
        out.append(
            (
                0.05 * math.sin(t),
                0.05 * math.cos(t),
                0.01 * math.sin(0.3 * t),
                3.0 * t + 0.2 * math.sin(2.0 * t),
                3.0 * t + 0.001,
                0.5,
                0.1,
            )
        )
    return out


def bench_step(
    steps: int = 100_000,
    modes: Sequence[str] = MODES,
    overhead_ns: float | None = None,
    warmup: int = 2000,
    recording: "Recording | None" = None,
) -> dict:
    """Per mode: per-call distribution (us, clock cost subtracted) and the batched mean (us).

    Inputs: the controller inputs of a :class:`Recording` (a closed loop of its mode: the other
    modes see that loop's motion, not their own) or, without one, smooth synthetic ones."""
    if overhead_ns is None:
        overhead_ns = timer_overhead_ns(min(steps, 100_000))["median"]
    inputs = recording.step_inputs(steps + warmup) if recording is not None else _step_inputs(steps + warmup)
    warm, timed = inputs[:warmup], inputs[warmup:]
    res: dict[str, Any] = {}
    pc = _pc
    for mode in modes:
        c = Controller(ControllerParams(mode=mode))
        step = c.step
        for a in warm:
            step(*a)
        out = _samples(len(timed))
        i = 0
        for a in timed:
            t0 = pc()
            step(*a)
            t1 = pc()
            out[i] = t1 - t0
            i += 1
        d = _dist_us(out, overhead_ns)
        # batched: one clock read around the loop, minus the same loop with a no-op body
        c.reset()
        for a in warm:
            step(*a)
        t0 = pc()
        for a in timed:
            step(*a)
        t1 = pc()
        for _a in timed:
            pass
        t2 = pc()
        d["batched_mean"] = round(max(0.0, (t1 - t0) - (t2 - t1)) / len(timed) / 1000.0, 3)
        d["tipped"] = c.tipped
        d["inputs"] = f"recorded closed loop ({recording.mode})" if recording is not None else "synthetic"
        res[mode] = d
    return res
