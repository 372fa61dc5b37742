"""What every benchmark shares: the machine's description, the clock and its cost, sample
distributions, the benchmarked scenario and controller mode (the section names: tools/bench/sections.py)."""

from __future__ import annotations

import gc
import os
import platform
import time
from array import array
from dataclasses import replace
from typing import Any

import can
import numpy as np

from .sections import SECTIONS  # noqa: F401 - re-exported: tools.bench.common.SECTIONS as before

SCENARIO = "ramp-climb"
MODE = "ndob-pitchref"
_pc = time.perf_counter_ns


def _read_cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    """What the figures were measured on."""
    import cantools

    try:
        allowed = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = None
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "nproc": os.cpu_count(),
        "cpus_allowed": allowed,
        "cpu_model": _read_cpu_model(),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "kernel": platform.release(),
        "numpy": np.__version__,
        "cantools": cantools.__version__,
        "python_can": can.__version__,
        "gc_threshold": list(gc.get_threshold()),
        "loadavg": load,
    }


def _dist_us(ns: Any, overhead_ns: float = 0.0) -> dict:
    """median / p99 / p99.9 / max / mean in us of samples in ns, ``overhead_ns`` subtracted."""
    a = np.frombuffer(ns, dtype=np.int64).astype(np.float64) if isinstance(ns, array) else np.asarray(ns, float)
    if a.size == 0:
        return {"n": 0, "median": None, "p99": None, "p999": None, "max": None, "mean": None}
    a = np.maximum(a - overhead_ns, 0.0) / 1000.0
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {
        "n": int(a.size),
        "median": round(float(p50), 3),
        "p99": round(float(p99), 3),
        "p999": round(float(p999), 3),
        "max": round(float(a.max()), 3),
        "mean": round(float(a.mean()), 3),
    }


def _samples(n: int) -> array:
    return array("q", bytes(8 * n))


def timer_overhead_ns(n: int = 200_000) -> dict:
    """Cost of one ``perf_counter_ns`` reading: back-to-back pairs (median, min, p99) in ns."""
    out = _samples(n)
    pc = _pc
    for i in range(n):
        t0 = pc()
        t1 = pc()
        out[i] = t1 - t0
    a = np.frombuffer(out, dtype=np.int64)
    return {"median": float(np.median(a)), "min": int(a.min()), "p99": float(np.percentile(a, 99)), "n": n}


def _scenario(duration_s: float | None):
    from sim_bus.scenarios import build

    sc = build(SCENARIO)
    return sc if duration_s is None else replace(sc, duration_s=float(duration_s))
