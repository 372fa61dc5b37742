"""``twip doctor``'s report in text (the JSON report is the dict :func:`tools.doctor.diagnose` returns)."""

from __future__ import annotations

from .doctor_judge import fmt_hz as _fmt_hz

__all__ = ["format_text"]


def format_text(rep: dict) -> str:
    lines = []
    b = rep["bus"]
    where = ", ".join(f"{k} {b[k]}" for k in ("interface", "channel", "port", "bitrate") if b.get(k) is not None)
    lines.append(
        f"twip doctor: {rep['file']}: listened {rep['wall_s']:.1f} s on {where or 'the default bus'}, "
        f"{rep['frames']} frames"
    )
    s = rep["sync"]
    if s:
        txt = f"firmware clock: {s['frames']} Sync frames, period {s['period_us']} us"
        if s.get("bus_s"):
            txt += f", {s['bus_s']:.2f} s of bus time in {s['wall_s']:.2f} s of wall time"
            ratio = s.get("bus_per_wall")
            if ratio and abs(ratio - 1.0) > 0.1:
                txt += f" ({ratio:.2f}x: a lockstep simulation)"
        if s.get("restarts"):
            txt += f"; the tick went back {s['restarts']} times (the firmware restarted)"
        lines.append(txt)
    else:
        lines.append(
            "firmware clock: no Sync on the bus (no firmware running): messages that answer Sync are not expected"
        )
    if rep.get("simulator"):
        lines.append("simulator (SIM) on the bus: this is a simulation, not a robot")
    lines.append("")
    for d in rep["devices"]:
        head = f"{d['name']}  [{d['what']}]"
        exp = "expected" if d["expected"] else "not in the robot file's devices"
        st = ", ".join(f"{k} {v}" for k, v in d["state"].items())
        lines.append(f"{head}: {d['verdict'].upper() if d['verdict'] == 'problem' else d['verdict']} ({exp})")
        if st:
            lines.append(f"    state: {st}")
        for r in d["messages"]:
            rate = _fmt_hz(r.get("rate_hz"))
            clock = r.get("clock", "")
            want = ""
            if r.get("expected"):
                want = f"expected {_fmt_hz(r.get('expected_hz'))} ({r['expected']})"
            verdict = r.get("verdict", "")
            ident = f"0x{r['id']:03X}" if r.get("id") is not None else "serial"
            lines.append(
                f"    {ident} {r['name']:<34} {r.get('count', 0):>6} frames  {rate:>9} {clock:<5} "
                f"{want:<52} {verdict}".rstrip()
            )
        for p in d["problems"]:
            lines.append(f"    PROBLEM: {p}")
        for n in d["notes"]:
            lines.append(f"    note: {n}")
    for u in rep["unknown"]:
        ident = f"0x{u['id']:08X} (extended)" if u["extended"] else f"0x{u['id']:03X}"
        lines.append(f"unknown {ident}: {u['count']} frames, {_fmt_hz(u['wall_hz'])} wall, length {u['lengths']}")
        if u.get("hint"):
            lines.append(f"    note: {u['hint']}")
    lines.append("")
    lines.append(f"bus: state {b.get('state', '-')}")
    for p in b["problems"]:
        lines.append(f"    PROBLEM: {p}")
    for n in b["notes"]:
        lines.append(f"    note: {n}")
    lines.append("")
    if rep["problems"]:
        lines.append(f"{len(rep['problems'])} problem(s):")
        lines += [f"  {p}" for p in rep["problems"]]
    else:
        lines.append("every expected device present and healthy")
    return "\n".join(lines)
