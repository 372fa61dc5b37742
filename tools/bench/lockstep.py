"""``lockstep``: real-time factor of ``ramp-climb`` (simulated s per wall s) per transport: direct
calls in one process, python-can ``virtual`` (FirmwareLoop and SimServer threads; also with the
process pinned to one CPU), ``udp_multicast`` across processes (``tools.busrun.run_over_bus``
without its logger) with the programs' defaults, with the PM QoS request, with every lockstep speed
option and with ``twip run``'s bus logger as a third process; socketcan ``vcan0`` where it is up."""

from __future__ import annotations

import os
import tempfile
import threading
import time
import uuid
from typing import Any, Callable, Sequence

import can

from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams

from .common import MODE, _scenario


def rtf_inprocess(sc, mode: str = MODE) -> dict:
    from .. import inprocess

    t0 = time.perf_counter()
    rec = inprocess.run(sc, mode)
    wall = time.perf_counter() - t0
    sim_s = rec.n * ControllerParams().dt_s
    return {"rtf": round(sim_s / wall, 2), "sim_s": sim_s, "wall_s": round(wall, 3), "fell": bool(rec.fell)}


def rtf_virtual(sc, mode: str = MODE, cpu: int | None = None) -> dict:
    """python-can's virtual bus, the simulator in a thread of this process. ``cpu``: pin this
    thread, and so the simulator's thread it starts, to that CPU for the run (restored after)."""
    old_affinity = None
    if cpu is not None:
        old_affinity = os.sched_getaffinity(0)  # on Linux: this thread's; new threads inherit it
        os.sched_setaffinity(0, {cpu})
    try:
        r = _rtf_virtual(sc, mode)
    finally:
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
    r["cpu"] = cpu
    return r


def _rtf_virtual(sc, mode: str) -> dict:
    from hal.bus import NodeBus
    from sim_bus.server import SimServer

    ch = f"twip-bench-{uuid.uuid4().hex}"
    sim_bus_ = NodeBus(can.Bus(interface="virtual", channel=ch))
    fw_bus = NodeBus(can.Bus(interface="virtual", channel=ch))
    server = SimServer(sc, sim_bus_, idle_timeout_s=2.0)
    th = threading.Thread(target=server.run, daemon=True, name="twip-bench-sim")
    th.start()
    try:
        params = ControllerParams(mode=mode)
        loop = FirmwareLoop(fw_bus, Controller(params), lockstep_timeout_s=2.0)
        if not loop.wait_devices(5.0):
            return {"error": "no heartbeats from the simulator thread"}
        ticks = int(round(sc.duration_s * params.rate_hz))
        st = loop.run(ticks)
        th.join(10)
    finally:
        server.request_stop("bench done")
        th.join(5)
        sim_bus_.shutdown()
        fw_bus.shutdown()
    return {
        "rtf": st["rtf"],
        "sim_s": st["ticks"] * loop.period,
        "wall_s": st["wall_s"],
        "state": st["state"],
        "missed_feedback": st["missed_feedback"],
    }


#: busy-poll budget of the ``_poll`` lockstep cases (twip-fw and twip-sim ``--lockstep-poll-us``)
POLL_US = 1000


def rtf_bus(
    sc,
    bus: str,
    mode: str = MODE,
    out_dir: str | None = None,
    record: bool = False,
    poll_us: float = 0.0,
    cpus: tuple[int, int] | None = None,
    qos_us: int | None = None,
) -> dict:
    """twip-sim and twip-fw as processes on ``bus``. ``record``: with the bus logger of ``twip run``
    as a third process; ``poll_us``: both busy-poll that long before blocking; ``cpus``: (the
    simulator's CPU, the firmware's CPU), each pinned with ``--cpu``; ``qos_us``: twip-fw holds
    ``--cpu-dma-latency-us qos_us``. ``rtf`` is None unless both processes ended cleanly."""
    from ..busrun import RunError, run_over_bus, speed_args

    sim_extra, fw_extra = speed_args(poll_us, None if cpus is None else f"{cpus[0]},{cpus[1]}", qos_us)
    with tempfile.TemporaryDirectory(prefix="twip-bench-") as tmp:
        try:
            _, info = run_over_bus(
                sc, mode, bus=bus, out_dir=out_dir or tmp, record=record, fw_args=fw_extra, sim_args=sim_extra
            )
        except RunError as e:
            return {"error": str(e)}
    st = info.get("status") or {}
    errors = info.get("errors") or []
    rt = st.get("rt") or {}
    # rtf as for the virtual bus: simulated time over the firmware loop's own wall time (its
    # status), from the first Sync to the last tick; rtf_process adds the programs' start-up
    # (interpreter, imports, DBC, waiting for the heartbeats), a fixed cost of about half a second
    out = {
        "rtf": None if errors else st.get("rtf"),
        "sim_s": info.get("sim_s"),
        "wall_s": st.get("wall_s"),
        "rtf_process": None if errors else info.get("rtf"),
        "process_wall_s": info.get("fw_wall_s"),
        "state": st.get("state"),
        "missed_feedback": st.get("missed_feedback"),
        "recorder": bool(record),
        "lockstep_poll_us": poll_us,
        "cpus": list(cpus) if cpus else None,
        "cpu_dma_latency_us": rt.get("cpu_dma_latency_us") if qos_us is not None else None,
        "kernel_filter": st.get("kernel_filter"),
        "errors": errors,
    }
    if errors:
        out["error"] = "; ".join(errors)
    if record:
        out["frames"] = info.get("frames")
    return out


def split_cpus() -> tuple[int, int] | None:
    """Two different CPUs this process may use (the simulator's, the firmware's), or None."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else None


#: lockstep over a bus, each case: (transport, keyword arguments of rtf_bus, what it is)
BUS_CASES = {
    "udp_multicast": ("udp", {}, "twip-sim + twip-fw processes, defaults (blocking waits)"),
    "udp_multicast_one_cpu": ("udp", {"cpus": "same"}, "blocking, both pinned to one CPU (no root needed)"),
    "udp_multicast_qos": ("udp", {"qos_us": 0}, "blocking, twip-fw --cpu-dma-latency-us 0 (idle CPUs poll)"),
    "udp_multicast_poll": (
        "udp",
        {"poll_us": POLL_US, "cpus": "split", "qos_us": 0},
        f"both --lockstep-poll-us {POLL_US}, pinned to two CPUs (--cpu), --cpu-dma-latency-us 0",
    ),
    "udp_multicast_recorded": ("udp", {"record": True}, "defaults, with twip run's bus logger (3 processes)"),
    "socketcan": ("socketcan", {}, "vcan0, defaults (blocking waits)"),
    "socketcan_poll": ("socketcan", {"poll_us": POLL_US, "cpus": "split", "qos_us": 0}, "vcan0, as udp_multicast_poll"),
}
#: the in-process cases: direct calls; python-can's virtual bus with the simulator in a thread, on
#: whatever CPUs the scheduler picks and with the process pinned to one CPU
INPROCESS_CASES = {
    "inprocess": "direct calls, one process",
    "virtual": "python-can virtual bus, sim in a thread",
    "virtual_one_cpu": "the same, pinned to one CPU (the GIL runs one thread at a time: a second CPU "
    "only adds a cross-CPU wake-up to every handoff)",
}
LOCKSTEP_CASES = (*INPROCESS_CASES, *BUS_CASES)


#: runs per lockstep case; the best is reported (as timeit does: a shared machine's noise only
#: ever slows a run down), every run's rtf in ``rtf_runs``. ``virtual`` (slow, no claim) runs once
LOCKSTEP_REPEATS = {"inprocess": 5, "virtual": 1, "virtual_one_cpu": 1}
BUS_REPEATS = 3


def _best_of(n: int, run: Callable[[], dict]) -> dict:
    """``run()`` ``n`` times; the result with the highest rtf, with ``rtf_runs`` (every rtf)."""
    results = [run() for _ in range(max(1, n))]
    ok = [r for r in results if r.get("rtf") is not None]
    best = dict(max(ok, key=lambda r: r["rtf"]) if ok else results[-1])
    best["rtf_runs"] = [r.get("rtf") for r in results]
    return best


def bench_lockstep(
    duration_s: float | None = None,
    transports: Sequence[str] = LOCKSTEP_CASES,
    mode: str = MODE,
    progress: Callable[[str], None] | None = None,
    repeats: int | None = None,
    bus_repeats: int = BUS_REPEATS,
) -> dict:
    """Lockstep real-time factor of ``ramp-climb`` (``duration_s``: its first seconds; None: all).

    ``inprocess``: direct calls, one process. ``virtual``: python-can's virtual bus, simulator in a
    thread; ``virtual_one_cpu`` the same pinned to one CPU. The bus cases (:data:`BUS_CASES`) run
    twip-sim and twip-fw as processes: with their defaults, with the PM QoS request, with every
    lockstep speed option, with the bus logger; the socketcan ones on vcan0 where it exists. Each
    case runs :data:`LOCKSTEP_REPEATS` times, a bus case ``bus_repeats`` times (``repeats``: that
    many for every case), and reports its best run."""
    from hal.bus import vcan_available

    sc = _scenario(duration_s)
    out: dict[str, Any] = {"scenario": sc.name, "duration_s": sc.duration_s, "mode": mode}
    for t in transports:
        if progress:
            progress(f"lockstep {t}")
        n = repeats if repeats is not None else LOCKSTEP_REPEATS.get(t, bus_repeats)
        try:
            if t == "inprocess":
                out[t] = _best_of(n, lambda: rtf_inprocess(sc, mode))
            elif t == "virtual":
                out[t] = _best_of(n, lambda: rtf_virtual(sc, mode))
            elif t == "virtual_one_cpu":
                c = split_cpus()
                out[t] = _best_of(n, lambda c=c: rtf_virtual(sc, mode, cpu=c[1] if c else None))
            elif t in BUS_CASES:
                bus, kw, _ = BUS_CASES[t]
                if bus == "socketcan":
                    ok, why = vcan_available("vcan0")
                    if not ok:
                        out[t] = {"skipped": why}
                        continue
                kw = dict(kw)
                if kw.get("cpus") == "split":
                    kw["cpus"] = split_cpus()
                elif kw.get("cpus") == "same":
                    c = split_cpus()
                    kw["cpus"] = (c[1], c[1]) if c else None
                out[t] = _best_of(n, lambda bus=bus, kw=kw: rtf_bus(sc, bus, mode, **kw))
            else:
                raise ValueError(f"unknown transport {t!r}")
        except Exception as e:  # noqa: BLE001 - one failed transport must not lose the others
            out[t] = {"error": f"{type(e).__name__}: {e}"}
    return out
