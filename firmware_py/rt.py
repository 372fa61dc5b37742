"""Real-time options for deployment: each one applied where the machine permits it, otherwise a
clear warning and the loop runs without it. What was applied is reported in the status.

- ``rt_priority``: SCHED_FIFO at that priority (needs root or CAP_SYS_NICE / an rtprio limit);
- ``cpu``: pin the process to one CPU (isolate it with isolcpus= on the robot);
- ``gc_freeze``: ``gc.collect(); gc.freeze()`` after start-up: the start-up objects (DBC, codecs)
  leave the collector's generations, so a collection never walks them;
- ``gc_disable``: no automatic collection at all (the tick creates no cycles);
- ``mlock``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page faults in the loop (needs CAP_IPC_LOCK or
  a memlock limit);
- ``spin_us``: sleep until that long before the tick's deadline, then spin: wake-up jitter of the
  OS sleep traded for one core's time;
- ``cpu_dma_latency_us``: a PM QoS request on ``/dev/cpu_dma_latency`` (what cyclictest and tuned's
  latency profiles do), held until the process exits: idle CPUs use no sleep state whose exit
  latency exceeds it. 0 keeps them polling, so a frame wakes its receiver in microseconds instead
  of the tens a halted CPU (or a virtual machine's halted vCPU) takes; the price is idle CPUs that
  stay busy for as long as the process runs. Needs write access to the device (root).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
#: the open PM QoS request: the kernel keeps it while the file stays open (until the process exits)
_qos_fd: int | None = None


@dataclass(frozen=True)
class RtOptions:
    rt_priority: int = 0  # SCHED_FIFO priority 1..99; 0: leave the scheduler alone
    cpu: int = -1  # CPU to pin to; -1: no affinity
    gc_freeze: bool = False
    gc_disable: bool = False
    mlock: bool = False
    spin_us: float = 0.0  # sleep-then-spin margin before each deadline, in us
    cpu_dma_latency_us: int = -1  # PM QoS CPU wake-up latency limit, in us; -1: no request

    def __post_init__(self) -> None:
        if not 0 <= self.rt_priority <= 99:
            raise ValueError(f"--rt-priority: must be in [0, 99], got {self.rt_priority}")
        if self.cpu < -1:
            raise ValueError(f"--cpu: must be a CPU number >= 0, got {self.cpu}")
        if not 0.0 <= self.spin_us <= 10000.0:
            raise ValueError(f"--spin-us: must be in [0, 10000] us, got {self.spin_us}")
        if not -1 <= self.cpu_dma_latency_us <= 10_000_000:
            raise ValueError(f"--cpu-dma-latency-us: must be in [0, 10000000] us, got {self.cpu_dma_latency_us}")


def request_cpu_dma_latency(us: int, path: str = CPU_DMA_LATENCY) -> int:
    """Hold a PM QoS CPU latency request of ``us`` microseconds until the process exits (or
    :func:`release_cpu_dma_latency`). Returns the value the kernel then reports. Raises OSError
    where the device is missing or not writable."""
    global _qos_fd
    fd = os.open(path, os.O_RDWR)
    try:
        os.write(fd, struct.pack("i", int(us)))
        got = os.read(fd, 4)  # the device reports the limit now in force; a plain file: nothing
    except OSError:
        os.close(fd)
        raise
    release_cpu_dma_latency()
    _qos_fd = fd
    return struct.unpack("i", got)[0] if len(got) == 4 else int(us)


def release_cpu_dma_latency() -> None:
    """Drop the request held by :func:`request_cpu_dma_latency` (closing the file drops it)."""
    global _qos_fd
    if _qos_fd is not None:
        os.close(_qos_fd)
        _qos_fd = None


def apply(opts: RtOptions, warn) -> dict:
    """Apply what the machine permits; ``warn(str)`` for each option that could not be applied.
    Returns {option: applied value or False}."""
    done: dict = {}
    if opts.cpu >= 0:
        try:
            os.sched_setaffinity(0, {opts.cpu})
            done["cpu"] = opts.cpu
        except (OSError, ValueError, AttributeError) as e:
            warn(f"--cpu {opts.cpu}: not applied ({e})")
            done["cpu"] = False
    if opts.rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.rt_priority))
            done["rt_priority"] = opts.rt_priority
        except (OSError, AttributeError) as e:
            warn(f"--rt-priority {opts.rt_priority}: SCHED_FIFO not permitted here ({e}); running SCHED_OTHER")
            done["rt_priority"] = False
    if opts.mlock:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            done["mlock"] = True
        except (OSError, AttributeError) as e:
            warn(f"--mlock: not permitted here ({e})")
            done["mlock"] = False
    if opts.gc_freeze:
        gc.collect()
        gc.freeze()
        done["gc_freeze"] = gc.get_freeze_count()
    if opts.gc_disable:
        gc.disable()
        done["gc_disable"] = True
    if opts.spin_us:
        done["spin_us"] = opts.spin_us
    if opts.cpu_dma_latency_us >= 0:
        try:
            done["cpu_dma_latency_us"] = request_cpu_dma_latency(opts.cpu_dma_latency_us)
        except OSError as e:
            warn(
                f"--cpu-dma-latency-us {opts.cpu_dma_latency_us}: not permitted here ({e}); "
                "idle CPUs keep their sleep states"
            )
            done["cpu_dma_latency_us"] = False
    return done
