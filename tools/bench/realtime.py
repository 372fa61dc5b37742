"""``realtime``: the wall-clock loop at 500 Hz and 1 kHz over udp_multicast across processes
(lateness, period jitter, overruns, missed feedback from twip-fw's status; the Sync period as the bus
logger saw it), with a baseline of the machine itself: ``time.sleep(0.001)`` wake-up lateness over
the same duration."""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any, Sequence

import can
import numpy as np

from firmware_py import safety as S
from hal.codec import CodecSet

from .common import MODE, _dist_us, _pc, _samples, _scenario


def sleep_baseline(duration_s: float, sleep_s: float = 0.001) -> dict:
    """``time.sleep(sleep_s)`` wake-up lateness (us) over ``duration_s``: what the OS gives a
    process here, without any bus or loop."""
    cap = int(duration_s / sleep_s) + 10
    out = _samples(cap)
    pc = _pc
    want = int(sleep_s * 1e9)
    end = pc() + int(duration_s * 1e9)
    n = 0
    sleep = time.sleep
    while n < cap:
        t0 = pc()
        if t0 >= end:
            break
        sleep(sleep_s)
        out[n] = pc() - t0 - want
        n += 1
    a = np.frombuffer(out, dtype=np.int64)[:n]
    d = _dist_us(a)
    d.update(
        {
            "sleep_us": sleep_s * 1e6,
            "duration_s": duration_s,
            "over_1ms": int((a > 1_000_000).sum()),
            "over_10ms": int((a > 10_000_000).sum()),
        }
    )
    return d


def _sync_periods(log_path: str) -> dict:
    """Sync-to-Sync intervals (us) as the bus logger received them."""
    ts = []
    try:
        for m in can.LogReader(log_path):
            if m.arbitration_id == 0x010 and not m.is_extended_id:
                ts.append(m.timestamp)
    except Exception as e:  # noqa: BLE001
        return {"error": str(e)}
    if len(ts) < 2:
        return {"n": 0}
    d = np.diff(np.asarray(ts)) * 1e6
    p50, p99, p999 = np.percentile(d, [50, 99, 99.9])
    return {
        "n": int(d.size),
        "min": round(float(d.min()), 1),
        "p50": round(float(p50), 1),
        "p99": round(float(p99), 1),
        "p999": round(float(p999), 1),
        "max": round(float(d.max()), 1),
    }


def _fault_onset(log_path: str) -> dict:
    """From the firmware's FwStatus frames in the log: the first status tick in FAULT, its fault
    code and the missed-feedback count then (what led to it, before the robot fell)."""
    codecs = CodecSet.from_dbc()
    st = codecs["FwStatus"]
    names = st.signal_names
    i_state, i_fault, i_tick, i_missed = (names.index(f"FwStatus_{n}") for n in ("State", "Fault", "Tick", "MissedFb"))
    last = None
    try:
        for m in can.LogReader(log_path):
            if m.arbitration_id != st.frame_id or m.is_extended_id or len(m.data) != 8:
                continue
            v = st.decode(m.data)
            if v[i_state] == S.FAULT:
                code = int(v[i_fault])
                return {
                    "fault_at_tick": int(v[i_tick]),
                    "fault": S.FAULT_NAMES.get(code, code),
                    "missed_feedback_before": int(v[i_missed]),
                }
            last = v
    except Exception as e:  # noqa: BLE001
        return {"error": str(e)}
    return {"fault_at_tick": None, "missed_feedback_before": None if last is None else int(last[i_missed])}


def bench_realtime(
    rate_hz: float, duration_s: float, fw_args: Sequence[str] = (), mode: str = MODE, max_missed: int = 25
) -> dict:
    """One wall-clock run over udp_multicast across processes at ``rate_hz`` for ``duration_s``."""
    from ..busrun import RunError, run_over_bus

    sc = _scenario(duration_s)
    # 1 kHz does not fit a 1 Mbit/s CAN bus (twip busload); over udp_multicast it is measured anyway
    budget = ("--bus-limit", "0") if rate_hz > 500.0 else ()
    args = ("--max-missed", str(max_missed), *budget, *fw_args)
    res: dict[str, Any] = {"rate_hz": rate_hz, "duration_s": duration_s, "fw_args": list(args)}
    with tempfile.TemporaryDirectory(prefix="twip-bench-rt-") as tmp:
        try:
            _, info = run_over_bus(sc, mode, bus="udp", realtime=True, rate_hz=rate_hz, out_dir=tmp, fw_args=args)
        except RunError as e:
            info = e.info
            res["error"] = str(e)
        st = info.get("status") or {}
        log = (info.get("log") or {}).get("candump")
        res["sync_period_us"] = _sync_periods(log) if log and os.path.exists(log) else {"n": 0}
        res["fault_onset"] = _fault_onset(log) if log and os.path.exists(log) else {}
    res.update(
        {
            "ticks": st.get("ticks"),
            "state": st.get("state"),
            "fault": st.get("fault"),
            "lateness_us": st.get("lateness_us"),
            "period_jitter_us": st.get("period_jitter_us"),
            "compute_us": st.get("compute_us"),
            "feedback_us": st.get("feedback_us"),
            "overruns": st.get("overruns"),
            "skipped_ticks": st.get("skipped_ticks"),
            "missed_feedback": st.get("missed_feedback"),
            "rtf": info.get("rtf") if st else None,
            "rt_applied": st.get("rt"),
            "errors": info.get("errors") or [],
            "missing": info.get("missing"),
        }
    )
    if not st:
        tail = (info.get("stderr_tail") or {}).get("fw")
        if tail:
            res["fw_stderr"] = tail
    return res
