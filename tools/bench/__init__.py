"""Performance figures of the firmware, the simulator and the bus runs (``twip bench``).

Nothing here asserts a speed: every function measures and returns plain dicts (JSON-ready).
Sections (each a function, run in this order by :func:`run_all`):

* ``step``: :meth:`Controller.step` per mode, each call timed with ``time.perf_counter_ns``; the
  clock's own cost (median of back-to-back reads, ``timer_overhead_ns``) is subtracted from every
  sample; a batched run (one clock read around the whole loop, minus the empty loop) gives the
  mean without any per-call timer. Inputs: those of the recorded closed loop (below).
* ``tick``: the firmware's full tick compute, bus system calls excluded: :meth:`FirmwareLoop.step`
  with the tick's frames given (``Sync`` encode, DriveCmd, MotorFb_R, MotorFb_L, ImuMotion taken:
  decode from bytes, E2E check; supervision: watchdogs, plausibility, safety; state estimate,
  control step, two E2E-protected commands, every ``status_every`` ticks six status frames) on a
  bus whose ``send`` does nothing (:class:`FastTick`). The
  frames are pre-encoded (DriveCmd in every tick: the worst case; on the bus it comes at 50 Hz and
  on change): :func:`record_feedback` runs the closed loop (plant, the simulator's own
  node encoders, this firmware) in lockstep without a bus and keeps the bytes, so the alive
  counters advance as on the bus and a replay from tick 0 reproduces the recorded torques exactly
  (checked). Then the same tick done the obvious way (:class:`NaiveTick`: the same FirmwareLoop
  code with every compiled codec swapped for cantools ``decode_message`` / ``encode_message`` and
  a new ``can.Message`` per sent frame, and numpy arrays for M, C, G, B and B~ built every tick with
  ``np.linalg.solve`` / ``inv`` / ``pinv``), in the same run; it sends byte-identical frames
  (checked); the ratio of the medians is ``tick_speedup``, both timed in alternating blocks.
* ``alloc``: ``sys.getallocatedblocks()`` and tracemalloc across the full ticks, gc enabled, gc
  collections counted with ``gc.callbacks``.
* ``plant``: :meth:`Plant.advance` (RK4 substeps at 2 kHz) inside a closed loop, substeps per s,
  compiled and as plain Python.
* ``lockstep``: real-time factor of ``ramp-climb`` (simulated s per wall s) per transport: direct
  calls in one process, python-can ``virtual`` (FirmwareLoop and SimServer threads; also with the
  process pinned to one CPU),
  ``udp_multicast`` across processes (``tools.busrun.run_over_bus`` without its logger) with
  the programs' defaults (blocking waits), with the PM QoS request (``--cpu-dma-latency-us 0``),
  with every lockstep speed option (that, ``--lockstep-poll-us`` and a CPU each), and with
  ``twip run``'s bus logger as a third process; socketcan ``vcan0`` where it is up. The bus cases'
  ``rtf`` is over the firmware loop's own wall time (as for ``virtual``); ``rtf_process`` also
  counts the programs' start-up.
* ``realtime``: the wall-clock loop at 500 Hz and 1 kHz over udp_multicast across processes
  (lateness, period jitter, overruns, missed feedback from twip-fw's status; the Sync period as
  the bus logger saw it), with a baseline of the machine itself: ``time.sleep(0.001)`` wake-up
  lateness over the same duration. Extra twip-fw options (``rt_options``) run each case again.

The package, one job per module: :mod:`~tools.bench.common` (machine, clock cost, distributions,
the scenario and mode benchmarked), :mod:`~tools.bench.replay` (the recorded closed-loop feedback
and :class:`FastTick`), :mod:`~tools.bench.naive` (:class:`NaiveTick`, the naive reference tick),
one module per section (:mod:`~tools.bench.step`, :mod:`~tools.bench.tick`,
:mod:`~tools.bench.alloc`, :mod:`~tools.bench.plant`, :mod:`~tools.bench.lockstep`,
:mod:`~tools.bench.realtime`), :mod:`~tools.bench.suite` (:func:`run_all`) and
:mod:`~tools.bench.report` (:func:`format_report`). This ``__init__`` only re-exports them; none of
them imports it back.
"""

from __future__ import annotations

# re-exports (listed in ``__all__`` below): ``tools.bench.X`` as before the split into modules, each
# imported when first used (PEP 562), so that ``from tools.bench.common import SECTIONS`` (twip's parser)
# does not load every section's imports
import importlib

_WHERE = {
    "ALLOC_START_TICK": "alloc",
    "_blocks_across": "alloc",
    "alloc_ticks_needed": "alloc",
    "bench_alloc": "alloc",
    "MODE": "common",
    "SCENARIO": "common",
    "SECTIONS": "sections",
    "machine": "common",
    "timer_overhead_ns": "common",
    "BUS_CASES": "lockstep",
    "BUS_REPEATS": "lockstep",
    "INPROCESS_CASES": "lockstep",
    "LOCKSTEP_CASES": "lockstep",
    "LOCKSTEP_REPEATS": "lockstep",
    "POLL_US": "lockstep",
    "bench_lockstep": "lockstep",
    "rtf_bus": "lockstep",
    "rtf_inprocess": "lockstep",
    "rtf_virtual": "lockstep",
    "split_cpus": "lockstep",
    "CantoolsCodec": "naive",
    "NaiveTick": "naive",
    "bench_plant": "plant",
    "bench_realtime": "realtime",
    "sleep_baseline": "realtime",
    "FastTick": "replay",
    "NullBus": "replay",
    "Recording": "replay",
    "RecordingBus": "replay",
    "bench_scenario": "replay",
    "heartbeat_frames": "replay",
    "record_feedback": "replay",
    "replay_torque_error": "replay",
    "format_report": "report",
    "bench_step": "step",
    "run_all": "suite",
    "bench_tick": "tick",
    "verify_naive": "tick",
}


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))


__all__ = [
    "SECTIONS",
    "machine",
    "timer_overhead_ns",
    "bench_step",
    "NullBus",
    "Recording",
    "record_feedback",
    "FastTick",
    "NaiveTick",
    "CantoolsCodec",
    "verify_naive",
    "bench_tick",
    "bench_alloc",
    "bench_plant",
    "bench_lockstep",
    "sleep_baseline",
    "bench_realtime",
    "run_all",
    "format_report",
]
# also re-exported: what tests/test_bench.py and other callers use as ``tools.bench.X``
__all__ += [
    "ALLOC_START_TICK",
    "_blocks_across",
    "alloc_ticks_needed",
    "MODE",
    "SCENARIO",
    "BUS_CASES",
    "BUS_REPEATS",
    "INPROCESS_CASES",
    "LOCKSTEP_CASES",
    "LOCKSTEP_REPEATS",
    "POLL_US",
    "rtf_bus",
    "rtf_inprocess",
    "rtf_virtual",
    "split_cpus",
    "RecordingBus",
    "bench_scenario",
    "heartbeat_frames",
    "replay_torque_error",
]
