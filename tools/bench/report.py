"""The text report of :func:`tools.bench.suite.run_all`'s result (:func:`format_report`)."""

from __future__ import annotations

from .lockstep import BUS_CASES, INPROCESS_CASES, LOCKSTEP_CASES


def _f(v, fmt: str = "g") -> str:
    if v is None:
        return "-"
    return format(v, fmt) if isinstance(v, (int, float)) else str(v)


def format_report(r: dict) -> str:
    m = r.get("machine", {})
    L = [
        f"machine: {m.get('cpu_model')}, {m.get('nproc')} CPUs ({m.get('cpus_allowed')} allowed), "
        f"Python {m.get('python')} ({m.get('implementation')}), {m.get('kernel')}"
        + (" [--quick]" if r.get("quick") else "")
    ]
    ov = r.get("timer_overhead_ns")
    if ov:
        L.append(f"perf_counter_ns cost: median {ov['median']:.0f} ns (subtracted from every timed sample)")
    if "step_us" in r:
        L += ["", "controller step (us)        median     p99   p99.9     max    mean  batched mean"]
        for mode, d in r["step_us"].items():
            L.append(
                f"  {mode:<24} {_f(d['median'], '7.2f')} {_f(d['p99'], '7.2f')} {_f(d['p999'], '7.2f')} "
                f"{_f(d['max'], '7.1f')} {_f(d['mean'], '7.2f')}  {_f(d['batched_mean'], '7.2f')}   (n={d['n']})"
            )
    if "tick_us" in r:
        L += [
            "",
            f"full tick compute, bus calls excluded, {r.get('mode')} (us)"
            "   median     p99   p99.9     max    mean  status tick  plain tick",
        ]
        for label, key in (
            ("fast (FirmwareLoop, compiled codecs)", "tick_us"),
            ("naive (cantools + numpy)", "naive_tick_us"),
        ):
            d = r[key]
            L.append(
                f"  {label:<38}{_f(d['median'], '8.2f')} {_f(d['p99'], '7.2f')} {_f(d['p999'], '7.2f')} "
                f"{_f(d['max'], '7.1f')} {_f(d['mean'], '7.2f')}  {_f(d['status_tick_median'], '11.2f')} "
                f"{_f(d['plain_tick_median'], '11.2f')}   (n={d['n']})"
            )
        tc = r["tick_check"]
        v, fc = tc.get("verify", {}), tc.get("fast", {})
        tr = r.get("tick_speedup_rounds") or {}
        rounds = (
            (
                f"; block by block over {tr['rounds']} alternating blocks: {_f(tr['min'])}x to {_f(tr['max'])}x, "
                f"median {_f(tr['median'])}x"
            )
            if tr
            else ""
        )
        L.append(
            f"  tick_speedup (naive/fast medians) {_f(r['tick_speedup'])}x "
            f"(means {_f(r['tick_speedup_mean'])}x{rounds})"
        )
        L.append(
            f"  replay of {_f((r.get('recording') or {}).get('ticks'))} recorded closed-loop ticks: state "
            f"{fc.get('state')}, missed feedback {fc.get('missed_feedback')}, e2e rejected "
            f"{fc.get('e2e_rejected')}; torque vs recorded: fast {_f(v.get('fast_vs_recorded_torque_nm'))}, "
            f"naive {_f(v.get('naive_vs_recorded_torque_nm'))} N m; frames sent differing fast/naive: "
            f"{v.get('frames_differing')} of {v.get('frames_fast')}"
        )
    if "alloc" in r:
        a = r["alloc"]
        fp = a.get("first_pass") or {}
        L += [
            "",
            f"allocation across {a['ticks']} full ticks (from tick {a.get('from_tick')}), gc enabled: heap growth "
            f"{a['heap_growth_blocks']} blocks, gc collections {a['gc_collections']} "
            f"{a['gc_collections_by_generation']}, tracemalloc growth {a['tracemalloc_growth_b']} B "
            f"(project lines {a['tracemalloc_growth_project_b']} B)",
            f"  first pass, ticks {fp.get('from_tick')}..{(fp.get('from_tick') or 0) + (fp.get('ticks') or 0)}: "
            f"heap growth {fp.get('heap_growth_blocks')} blocks (once: a counter passing 256 becomes a heap int), "
            f"gc collections {fp.get('gc_collections')}",
            f"  naive, {a['naive']['ticks']} ticks: heap growth {a['naive']['heap_growth_blocks']} blocks, "
            f"gc collections {a['naive']['gc_collections']} {a['naive']['gc_collections_by_generation']}",
        ]
    if "plant" in r:
        p = r["plant"]
        pp = p.get("plain_python", {})
        physics_rtf = round(p["plant_steps_per_s"] / p["substep_hz"], 1) if p["plant_steps_per_s"] else None
        L += [
            "",
            f"plant ({p.get('kernel')}): {_f(p['plant_steps_per_s'], ',')} RK4 substeps/s at {p['substep_hz']:g} Hz "
            f"({_f(p['advance_us_per_control_period'])} us per 2 ms control period; "
            f"real-time factor of physics alone {_f(physics_rtf)})",
            f"  the same kernel as plain Python: {_f(pp.get('plant_steps_per_s'), ',')} substeps/s "
            f"({_f(pp.get('advance_us_per_control_period'))} us per period); "
            f"compiled is {_f(p.get('jit_speedup'))} times faster",
        ]
    if "lockstep_rtf" in r:
        ls = r["lockstep_rtf"]
        L += ["", f"lockstep real-time factor, {ls['scenario']} {ls['duration_s']:g} s, {ls['mode']}"]
        notes = {**INPROCESS_CASES, **{t: c[2] for t, c in BUS_CASES.items()}}
        for t in LOCKSTEP_CASES:
            d = ls.get(t)
            if d is None:
                continue
            if "rtf" in d and d.get("rtf") is not None:
                bad = "" if d.get("state") in (None, "BALANCING") else f"  state {d.get('state')}!"
                if d.get("cpu_dma_latency_us") is False:
                    bad += "  (PM QoS request not permitted here)"
                if d.get("lockstep_poll_us") and d.get("cpus") is None and t.endswith("_poll"):
                    bad += "  (one CPU only: not pinned)"
                proc = f", {d['rtf_process']} with start-up" if d.get("rtf_process") else ""
                runs = d.get("rtf_runs") or []
                of = f"; best of {len(runs)}: {', '.join(_f(x) for x in runs)}" if len(runs) > 1 else ""
                L.append(
                    f"  {t:<23} rtf {d['rtf']:>7}   ({_f(d.get('sim_s'))} s simulated in "
                    f"{_f(d.get('wall_s'))} s{proc}; {notes.get(t, '')}{of}){bad}"
                )
            else:
                why = d.get("skipped") and "skipped: " + d["skipped"] or "error: " + str(d.get("error") or d)
                L.append(f"  {t:<23} {why}")
    if "realtime" in r:
        rt = r["realtime"]
        b = rt["baseline_sleep_1ms_us"]
        L += [
            "",
            f"real time over {rt['transport']}, {rt['duration_s']:g} s per case (us: p50/p99/p99.9/max)",
            f"  baseline time.sleep(0.001) lateness   {_f(b['median'], '.0f')}/{_f(b['p99'], '.0f')}/"
            f"{_f(b['p999'], '.0f')}/{_f(b['max'], '.0f')}   (> 1 ms: {b['over_1ms']}, > 10 ms: {b['over_10ms']}"
            f" of {b['n']})",
        ]
        for c in rt["cases"]:
            lat = c.get("lateness_us") or {}
            jit = c.get("period_jitter_us") or {}
            sp = c.get("sync_period_us") or {}
            opt = f" [{c['options']}]" if c.get("options") else ""
            fo = c.get("fault_onset") or {}
            onset = (
                f" (FAULT '{fo.get('fault')}' from tick {fo['fault_at_tick']}, after {fo.get('missed_feedback_before')}"
                f" missed)"
                if fo.get("fault_at_tick") is not None
                else ""
            )
            L.append(
                f"  {c['rate_hz']:g} Hz{opt}: state {c.get('state')}{onset}, ticks {c.get('ticks')}, overruns "
                f"{c.get('overruns')}, skipped {c.get('skipped_ticks')}, missed feedback {c.get('missed_feedback')}"
            )
            L.append(
                f"    lateness {_f(lat.get('p50'))}/{_f(lat.get('p99'))}/{_f(lat.get('p999'))}/{_f(lat.get('max'))}"
                f"   period jitter {_f(jit.get('p50'))}/{_f(jit.get('p99'))}/{_f(jit.get('p999'))}/{_f(jit.get('max'))}"
                f"   Sync period at the logger {_f(sp.get('p50'))}/{_f(sp.get('p99'))}/{_f(sp.get('p999'))}/"
                f"{_f(sp.get('max'))}"
            )
            if c.get("rt_applied"):
                L.append(f"    rt options applied: {c['rt_applied']}")
            for e in (c.get("errors") or [])[:2]:
                L.append(f"    error: {e}")
            if c.get("error") and not c.get("errors"):
                L.append(f"    error: {c['error']}")
    L.append("")
    L.append(
        f"bench wall time {r.get('wall_s')} s; load average at start {m.get('loadavg')}, at end "
        f"{r.get('loadavg_end')} (other processes share these CPUs)"
    )
    return "\n".join(L)
