"""``python -m tools.dev.realtime_table``: a scenario in lockstep and N times in real time, one table.

The figures of docs/realtime.md's table for one controller: v RMSE, drop, recovery, the truth velocity's
standard deviation on the ramp once settled (18-22 s of ramp-climb; for ramp-standstill the drift
while standing), the loop's lateness p99 / max and missed feedback. A benchmark: it prints figures
of this machine (never a test), so compare rows of one run with each other (docs/realtime.md).

    python -m tools.dev.realtime_table [--scenario ramp-climb] [--runs 5] [--controller ndob-pitchref]
                                   [--fixed-dt] [--lockstep-jitter SPEC] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

from sim_bus.scenarios import build

from .. import metrics
from ..busrun import RT_MAX_MISSED, RunError, run_over_bus

#: the window of the settled climb: on the ramp (it starts at 7.5 m, about 8 s) well after the entry
STD_WINDOW_S = (18.0, 22.0)


def std_window(sc) -> tuple[float, float] | None:
    """Where the truth velocity's std is taken: settled on the ramp; None for a scenario that
    stops on it (ramp-standstill comes to rest only at the end of its 3 s stop: its figure is
    the drift)."""
    return None if sc.standstill_windows() else STD_WINDOW_S


def v_std(rec, sc) -> float | None:
    win = std_window(sc)
    if win is None:
        return None
    t = rec.cols["t_s"][: rec.n]
    v = rec.cols["v_mps"][: rec.n]
    a, b = win
    w = (t >= a) & (t <= b)
    return float(np.std(v[w])) if w.any() else None


def command_latency_us(log_path) -> list[float]:
    """Per tick, from its Sync to its first MotorCmd_R at the recorder (both stamped by the
    recorder's kernel), in us: the sample-to-torque latency of the real-time loop (the simulated
    devices sample at the Sync's arrival and the torque acts at the command's)."""
    import can

    from hal.dbc import load_database

    db = load_database()
    sync, cmd = db.get_message_by_name("Sync"), db.get_message_by_name("MotorCmd_R")
    t_sync: dict[int, float] = {}
    out: list[float] = []
    seen: set[int] = set()
    with can.LogReader(str(log_path)) as reader:
        for m in reader:
            if m.arbitration_id == sync.frame_id:
                t_sync[sync.decode(m.data)["Sync_Tick"] & 0xFFFF] = m.timestamp
            elif m.arbitration_id == cmd.frame_id:
                k = cmd.decode(m.data, decode_choices=False)["MotorCmd_R_Tick"]
                if k in t_sync and k not in seen:
                    seen.add(k)
                    out.append((m.timestamp - t_sync[k]) * 1e6)
            if len(seen) > 60000:  # the tick tag is 16 bit: start over before it wraps
                seen.clear()
    return out


def one(sc, mode: str, realtime: bool, out: Path, fixed_dt: bool, jitter: str | None) -> dict:
    fw_args = ("--max-missed", str(RT_MAX_MISSED)) if realtime else ()
    try:
        rec, info = run_over_bus(
            sc, mode, bus="udp", realtime=realtime, out_dir=out, fixed_dt=fixed_dt, jitter=jitter, fw_args=fw_args
        )
    except RunError as e:
        return {"error": str(e)}
    m = metrics.compute(rec, sc)
    lat_cmd = command_latency_us(info["log"]["candump"]) if realtime and info.get("log") else []
    st = info.get("status") or {}
    lat = st.get("lateness_us") or {}
    return {
        "rmse_mps": m["velocity_rmse_mps"],
        "drop_mps": m["max_velocity_drop_mps"],
        "recovery_s": m["recovery_time_s"] if m.get("recovered") else None,
        "drift_m": m.get("standstill_drift_m"),
        "v_std_mps": v_std(rec, sc),
        "v_std_window_s": std_window(sc),
        "fell": m["fell"],
        "state": st.get("state"),
        "lateness_p99_us": lat.get("p99"),
        "lateness_max_us": lat.get("max"),
        "missed_feedback": st.get("missed_feedback"),
        "skipped_ticks": st.get("skipped_ticks"),
        "feedback_us": st.get("feedback_us"),
        "compute_us": st.get("compute_us"),
        "lateness_us": lat,
        "ticks": st.get("ticks"),
        "command_latency_us": _quantiles(lat_cmd) if lat_cmd else None,
        "errors": info.get("errors"),
    }


def _quantiles(xs) -> dict:
    a = np.asarray(xs, dtype=float)
    q = np.percentile(a, [0, 50, 90, 99, 99.9, 100])
    return dict(zip(("min", "p50", "p90", "p99", "p999", "max"), (round(float(v), 1) for v in q)))


def measured_model(rt: list[dict]) -> dict | None:
    """The jitter model's distributions as these runs measured them (medians over the runs):
    hal.jitter's defaults are these, from a run of this command (docs/realtime.md)."""
    lat = [r["lateness_us"] for r in rt if r.get("lateness_us") and "p90" in r["lateness_us"]]
    cmd = [r["command_latency_us"] for r in rt if r.get("command_latency_us")]
    if not lat or not cmd:
        return None
    med = lambda rows, k: round(statistics.median(r[k] for r in rows))  # noqa: E731
    return {
        "lateness_quantiles_us": [
            (0.0, med(lat, "p1") if all("p1" in r for r in lat) else 0),
            (0.5, med(lat, "p50")),
            (0.9, med(lat, "p90")),
            (0.99, med(lat, "p99")),
            (0.999, med(lat, "p999")),
            (1.0, med(lat, "max")),
        ],
        "latency_quantiles_us": [
            (0.0, med(cmd, "min")),
            (0.5, med(cmd, "p50")),
            (0.9, med(cmd, "p90")),
            (0.99, med(cmd, "p99")),
            (1.0, med(cmd, "max")),
        ],
        "loss_per_tick": round(statistics.median(r["missed_feedback"] / r["ticks"] for r in rt if r.get("ticks")), 4),
    }


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else (fmt.format(v) if isinstance(v, float) else str(v))


def print_table(doc: dict) -> None:
    """The markdown table of a run of this command (its --json document)."""
    rows, summary = doc["rows"], doc["summary"]
    ws = next((r["v_std_window_s"] for _, r in rows if "v_std_window_s" in r), STD_WINDOW_S)
    win = "-" if ws is None else f"{ws[0]:g}-{ws[1]:g}"
    fixed = " (--fixed-dt)" if doc.get("fixed_dt") else ""
    print(f"{doc['scenario']}, {doc['controller']}{fixed}, udp_multicast, 500 Hz; runs in {doc.get('root')}")
    print(
        f"| run | v RMSE (m/s) | v drop (m/s) | recovery (s) | truth v std {win} s (m/s) | drift (m) | "
        "lateness p99 / max (us) | missed feedback | state |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        if "error" in r:
            print(f"| {name} | error: {r['error']} |")
            continue
        lat = (
            "-"
            if name == "lockstep"
            else f"{_f(r['lateness_p99_us'], '{:.0f}')} / {_f(r['lateness_max_us'], '{:,.0f}')}"
        )
        rec_s = "never" if r["recovery_s"] is None else f"{r['recovery_s']:.2f}"
        print(
            f"| {name} | {_f(r['rmse_mps'])} | {_f(r['drop_mps'])} | {rec_s} | "
            f"{_f(r['v_std_mps'], '{:.4f}')} | {_f(r['drift_m'], '{:.4f}')} | {lat} | "
            f"{r['missed_feedback']} | {r['state']} |"
        )
    if summary:
        print(
            f"median of {summary['runs']} real-time runs: v RMSE {summary['median_rmse_mps']:.3f} m/s"
            + (f", v std {summary['median_v_std_mps']:.4f} m/s" if summary["median_v_std_mps"] is not None else "")
            + (f", drift {summary['median_drift_m']:.4f} m" if summary["median_drift_m"] is not None else "")
            + f"; recovered in {summary['recovered']} of {summary['runs']}"
        )
        mm = summary["measured_model"]
        if mm:
            print(
                "measured timing (medians over the runs; hal.jitter's defaults): lateness quantiles (p, us) "
                f"{mm['lateness_quantiles_us']}; Sync-to-command latency quantiles {mm['latency_quantiles_us']}; "
                f"feedback loss per tick {mm['loss_per_tick']}"
            )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.dev.realtime_table", description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="ramp-climb", choices=("ramp-climb", "ramp-standstill"))
    ap.add_argument("--controller", default="ndob-pitchref")
    ap.add_argument("--runs", type=int, default=5, help="real-time runs (default 5)")
    ap.add_argument("--fixed-dt", action="store_true", help="the firmware as before the fix (nominal period)")
    ap.add_argument("--no-lockstep", action="store_true", help="skip the lockstep reference run")
    ap.add_argument("--lockstep-jitter", metavar="SPEC", help="the reference run in the jitter mode instead")
    ap.add_argument("--out", help="keep the runs here (default: a temporary directory)")
    ap.add_argument("--json", action="store_true", help="print the runs as JSON (read back by --from-json)")
    ap.add_argument("--from-json", metavar="FILE", help="print the table of a saved --json output, run nothing")
    args = ap.parse_args(argv)
    if args.from_json:
        try:
            doc = json.loads(Path(args.from_json).read_text())
            print_table(doc)
        except (OSError, ValueError, KeyError) as e:
            print(f"realtime_table: cannot read {args.from_json}: {e}", file=sys.stderr)
            return 2
        return 0
    sc = build(args.scenario)
    root = Path(args.out or tempfile.mkdtemp(prefix="twip-rt-"))
    rows = []
    if not args.no_lockstep:
        rows.append(
            ("lockstep", one(sc, args.controller, False, root / "lockstep", args.fixed_dt, args.lockstep_jitter))
        )
    for i in range(args.runs):
        print(f"real-time run {i + 1} of {args.runs} ...", file=sys.stderr, flush=True)
        rows.append(
            (f"real time, run {i + 1}", one(sc, args.controller, True, root / f"rt{i + 1}", args.fixed_dt, None))
        )
    rt = [r for n, r in rows if n.startswith("real") and "error" not in r]
    summary = {}
    if rt:
        summary = {
            "median_rmse_mps": statistics.median(r["rmse_mps"] for r in rt),
            "median_v_std_mps": statistics.median(r["v_std_mps"] for r in rt if r["v_std_mps"] is not None)
            if any(r["v_std_mps"] is not None for r in rt)
            else None,
            "median_drift_m": statistics.median(r["drift_m"] for r in rt if r["drift_m"] is not None)
            if any(r["drift_m"] is not None for r in rt)
            else None,
            "recovered": sum(1 for r in rt if r["recovery_s"] is not None),
            "runs": len(rt),
            "measured_model": measured_model(rt),
        }
    doc = {
        "scenario": sc.name,
        "controller": args.controller,
        "fixed_dt": args.fixed_dt,
        "root": str(root),
        "rows": rows,
        "summary": summary,
    }
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print_table(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
