"""twip-fw's end-of-run summary for a person: the final status (``FirmwareLoop.status``) in a few
lines, each counter named for what it means. ``twip-fw --json`` prints the status as one JSON line
instead (what twip run, twip compare and twip soak read; ``--report-file`` writes it always)."""

from __future__ import annotations


def _n(x) -> str:
    return "n/a" if x is None else f"{x:,}"


def _us(d: dict | None, *keys: str) -> str:
    d = d or {}
    return "/".join("-" if d.get(k) is None else f"{d[k]:g}" for k in keys)


def kernel_dropped_text(st: dict) -> str:
    """What the kernel's drop counter of the firmware's socket holds, in words."""
    n = st.get("rx_dropped_in_kernel")
    if n is None:
        return "frames dropped in the kernel: not counted on this transport"
    if st.get("rx_dropped_in_kernel_counts") == "filtered+overflow":
        return (
            f"{n:,} frames dropped in the kernel: the filter's IDs (the firmware's own frames and those "
            "it never reads: by design), and any receive-queue overflow"
        )
    return f"{n:,} frames dropped in the kernel: receive-queue overflows" + (
        " (none: nothing lost)" if n == 0 else " (frames lost: the firmware read too slowly)"
    )


def one_line(st: dict) -> str:
    """The summary's first line: ticks, final state, fault, controller."""
    fault = st.get("fault")
    fault_text = "no fault" if fault in (None, "none") else f"fault {fault}"
    rate = st.get("rate_hz") or 0
    secs = f" = {st.get('ticks', 0) / rate:.1f} s at {rate:g} Hz" if rate else ""
    return (
        f"twip-fw: {st.get('ticks', 0):,} ticks{secs} ({st.get('clock', '?')}), ended in {st.get('state', '?')}, "
        f"{fault_text}, controller {st.get('mode', '?')}"
    )


def format_summary(st: dict, channel: str | None = None) -> str:
    """The final status as a few lines for a person."""
    lines = [one_line(st)]
    if st.get("error"):
        lines.append(f"  error: {st['error']}")
    if st.get("refusal"):
        lines.append(f"  would not arm: {st['refusal']}")
    lines.append(
        f"  timing: overruns {_n(st.get('overruns'))} (ticks past their period), skipped ticks "
        f"{_n(st.get('skipped_ticks'))}, missed feedback {_n(st.get('missed_feedback'))} (ticks without a "
        "device's answer: last torques held)"
    )
    lines.append(
        f"          lateness p50/p99/max {_us(st.get('lateness_us'), 'p50', 'p99', 'max')} us, compute p50/p99 "
        f"{_us(st.get('compute_us'), 'p50', 'p99')} us" + (f", {st['rtf']:g}x real time" if st.get("rtf") else "")
    )
    sent = sum((st.get("tx_frames") or {}).values())
    e2e = st.get("e2e") or {}
    updates = sum(v.get("updates", 0) for v in e2e.values())
    rejected = sum(v.get("rejected", 0) for v in e2e.values())
    lines.append(
        f"  bus{' ' + channel if channel else ''}: {sent:,} frames sent, {updates:,} device updates read "
        f"({rejected:,} rejected by the E2E check)"
    )
    lines.append(
        f"       unknown IDs {_n(st.get('unknown_frames'))}, bad length {_n(st.get('bad_length'))}, out of "
        f"range {sum((st.get('out_of_range') or {}).values()):,}, error frames {_n(st.get('error_frames'))}"
    )
    lines.append(f"  kernel filter: {st.get('kernel_filter', 'none')}")
    lines.append(f"       {kernel_dropped_text(st)}")
    pl = st.get("plausibility") or {}
    rt = st.get("ride_through") or {}
    lines.append(
        f"  supervision: host timeouts {_n(st.get('host_timeouts'))}, heartbeat timeouts "
        f"{_n(st.get('heartbeat_timeouts'))}, plausibility trips {sum(pl.values()):,}, feedback gaps ridden "
        f"through {_n(rt.get('gaps'))}"
    )
    lines.append(
        "  the scenario's result (speed error, recovery) is not the firmware's to see: twip run SCENARIO "
        "records the bus and prints it; every counter: twip-fw --json (or --report-file PATH)"
    )
    return "\n".join(lines)
