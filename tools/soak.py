"""``twip soak``'s library: one firmware for hours against the simulator's soak (sim_bus/soak.py), in
lockstep over the bus, recorded; the figures a long run is judged by.

The firmware (``twip-fw --ticks N --mem-report-ticks M``) runs once for the whole soak, so its memory
over time is one process's: resident set (kB) and Python heap blocks, printed between ticks every M
ticks. The simulator (``twip-sim --soak-s S``) runs the climb and the standstill back to back with one
random fault each, injected and cleared, and resets the firmware (FaultReset) after each FAULT. The
recorder (tools/capture.py) takes every frame; at the end the log is checked frame for frame against
both nodes' transmit counters (docs/record.md: per ID, the kernel's drop counter; the per-tick check
is left out, as with every run with faults).

Report (:func:`run_soak`'s dict): ``ticks``, ``sim_s``, ``wall_s``, ``rtf``, the soak's segments,
``faults_injected`` / ``faults_detected`` / ``resets`` (and which injected faults were not detected),
``frames_logged`` / ``frames_sent`` / ``frames_lost`` (the record), and ``memory``: the samples and
the first and last RSS and heap blocks, with the growth over the second half of the run (the first
minutes fill caches and free lists; a leak grows all along).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from .buslog import BusLogger
from .busrun import bus_args, bus_info, check_record, parse_sim_report, parse_status, resolve_bus
from .procs import ProcessGroup, ProcTimeout

RATE_HZ = 500.0
SIM_IDLE_S = 5.0


def parse_lines(text: str, key: str) -> list:
    """Every ``{key: ...}`` JSON line of a program's stdout, in order."""
    out = []
    for line in text.splitlines():
        if line.startswith('{"' + key + '"'):
            try:
                out.append(json.loads(line)[key])
            except (json.JSONDecodeError, KeyError):
                pass
    return out


def memory_summary(samples: list) -> dict:
    """First / last / growth of RSS and heap blocks; the growth over the second half."""
    s = [m for m in samples if m.get("rss_kb") is not None]
    if len(s) < 2:
        return {"samples": len(s)}
    half = s[len(s) // 2]
    first, last = s[0], s[-1]
    return {
        "samples": len(s),
        "rss_kb": {"first": first["rss_kb"], "last": last["rss_kb"], "max": max(m["rss_kb"] for m in s)},
        "heap_blocks": {
            "first": first["heap_blocks"],
            "last": last["heap_blocks"],
            "max": max(m["heap_blocks"] for m in s),
            "min": min(m["heap_blocks"] for m in s),
        },
        "second_half_growth": {
            "from_tick": half["tick"],
            "rss_kb": last["rss_kb"] - half["rss_kb"],
            "heap_blocks": last["heap_blocks"] - half["heap_blocks"],
        },
    }


def run_soak(
    sim_s: float,
    out_dir: str | Path,
    seed: int = 0,
    bus: str = "udp",
    mem_every_ticks: int = 50_000,
    progress=None,
    timeout_s: float | None = None,
) -> dict:
    """Soak for ``sim_s`` simulated seconds (see the module doc); returns the report. ``progress``:
    a :class:`tools.progress.Progress` over ticks (updated from the firmware's memory lines)."""
    if not sim_s > 0.0:
        raise ValueError(f"sim_s: must be > 0 s, got {sim_s!r}")
    if not mem_every_ticks > 0:
        raise ValueError(f"mem_every_ticks: must be > 0, got {mem_every_ticks!r}")
    cfg = resolve_bus(bus)
    ticks = int(round(sim_s * RATE_HZ))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    bargs = bus_args(cfg)
    # one scenario name for the argument parser; the soak runs its own sequence (sim_bus/soak.py)
    sim_argv = [py, "-m", "sim_bus.main", "ramp-climb", *bargs, "--soak-s", f"{sim_s:g}", "--soak-seed", str(seed)]
    sim_argv += ["--idle-timeout", f"{SIM_IDLE_S:g}"]
    fw_argv = [py, "-m", "firmware_py.main", "--json", "--controller", "ndob-pitchref", "--ticks", str(ticks)]
    fw_argv += ["--rate", f"{RATE_HZ:g}", *bargs, "--mem-report-ticks", str(int(mem_every_ticks))]
    timeout = timeout_s if timeout_s is not None else max(300.0, 2.0 * sim_s)  # lockstep runs ~5x real time
    report: dict[str, Any] = {"sim_s_planned": sim_s, "ticks_planned": ticks, "seed": seed, "bus": bus_info(cfg)}
    errors: list[str] = []
    t0 = time.monotonic()
    logger = BusLogger(cfg, out)
    procs: dict = {}
    with logger:
        with ProcessGroup(grace_s=5.0) as pg:
            procs["sim"] = pg.start("sim", sim_argv)
            if pg.wait_line("sim", '{"ready"', 300.0) is None:
                raise RuntimeError("twip-sim --soak-s was not ready: " + procs["sim"].stderr[-500:])
            procs["fw"] = fw = pg.start("fw", fw_argv)
            done = 0
            while fw.running():
                if time.monotonic() - t0 > timeout:
                    errors.append(f"twip-fw did not finish within {timeout:g} s (stopped)")
                    break
                time.sleep(0.5)
                if progress is not None:
                    lines = [ln for ln in fw.stdout_lines[-3:] if ln.startswith('{"mem"')]
                    if lines:
                        k = json.loads(lines[-1])["mem"]["tick"]
                        if k > done:
                            progress.update(k - done)
                            done = k
            try:
                pg.wait("fw", 10.0)
            except ProcTimeout:
                errors.append("twip-fw did not exit (stopped)")
            if not pg.wait("sim", SIM_IDLE_S + 10.0, raise_on_timeout=False):
                errors.append("twip-sim did not exit after the firmware ended (stopped)")
        time.sleep(0.05)
    wall = time.monotonic() - t0
    for n, p in procs.items():
        (out / f"{n}.stderr.log").write_text(p.stderr)
        (out / f"{n}.stdout.log").write_text(p.stdout)
    status = parse_status(procs["fw"].stdout) or {}
    soak = (parse_lines(procs["sim"].stdout, "soak") or [{}])[-1]
    sim_rep = parse_sim_report(procs["sim"].stdout) or {}
    comp = check_record(logger, procs, None, faults=True)
    rec = comp.as_dict()
    n_ticks = status.get("ticks", 0)
    report.update(
        {
            "ticks": n_ticks,
            "sim_s": n_ticks / RATE_HZ,
            "wall_s": round(wall, 1),
            "rtf": round(n_ticks / RATE_HZ / wall, 2) if wall > 0 else None,
            "fw_state": status.get("state"),
            "segments": soak.get("segments"),
            "faults_injected": soak.get("faults_injected"),
            "faults_detected": soak.get("faults_detected"),
            "fw_faults": soak.get("fw_faults"),
            "resets": soak.get("resets"),
            "resets_after_fault": soak.get("resets_after_fault"),
            "undetected": soak.get("undetected"),
            "by_fault": soak.get("by_fault"),
            "ride_through": status.get("ride_through"),
            "frames_logged": logger.frames,
            "frames_sent": sum((status.get("tx_frames") or {}).values())
            + sum((sim_rep.get("tx_frames") or {}).values()),
            "frames_lost": rec.get("lost_frames"),
            "kernel_drops": rec.get("kernel_drops"),
            "record_complete": rec.get("complete"),
            "record_message": comp.message(),
            "memory": memory_summary(parse_lines(procs["fw"].stdout, "mem")),
            "memory_samples": parse_lines(procs["fw"].stdout, "mem"),
            "errors": errors + ([] if rec.get("complete") else [comp.message()]),
        }
    )
    (out / "soak.json").write_text(json.dumps({**report, "segments_list": soak.get("segments_list")}, indent=2))
    return report


def format_report(r: dict) -> str:
    m = r.get("memory") or {}
    rss, heap, g = m.get("rss_kb") or {}, m.get("heap_blocks") or {}, m.get("second_half_growth") or {}
    rt = r.get("ride_through") or {}
    lines = [
        f"soak: {r['ticks']} ticks = {r['sim_s'] / 3600:.3f} simulated h in {r['wall_s'] / 60:.1f} min "
        f"(rtf {r['rtf']}), {r['segments']} segments (climb and standstill in turn), firmware {r['fw_state']}",
        f"faults: {r['faults_injected']} injected and cleared, {r['faults_detected']} detected; "
        f"{r['fw_faults']} FAULTs, {r['resets']} host resets ({r['resets_after_fault']} after a FAULT)",
        f"ride-through: {rt.get('gaps')} gaps, {rt.get('predicted_ticks')} predicted ticks, longest "
        f"{rt.get('longest_ticks')} ticks",
        f"record: {r['frames_logged']} frames logged, {r['frames_sent']} sent, lost {r['frames_lost']}, "
        f"kernel drops {r['kernel_drops']}: {'complete' if r['record_complete'] else 'INCOMPLETE'}",
        f"firmware memory ({m.get('samples', 0)} samples): RSS {rss.get('first')} -> {rss.get('last')} kB "
        f"(max {rss.get('max')}); heap blocks {heap.get('first')} -> {heap.get('last')} (range {heap.get('min')}.."
        f"{heap.get('max')}); over the second half (from tick {g.get('from_tick')}): RSS {g.get('rss_kb'):+} kB, "
        f"heap blocks {g.get('heap_blocks'):+}"
        if rss
        else "firmware memory: no samples",
    ]
    if r.get("undetected"):
        lines.append("injected, not detected: " + "; ".join(r["undetected"][:20]))
    for e in r.get("errors") or ():
        lines.append(f"error: {e}")
    return "\n".join(lines)
