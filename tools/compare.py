"""Run the three controllers on a scenario and tabulate the metrics."""

from __future__ import annotations

from typing import Callable

from firmware_py.params import MODES
from sim_bus.scenarios import Scenario, variant

from . import metrics as M
from .record import Record

Runner = Callable[[Scenario, str], Record]

COLUMNS = (
    # (metric key, header, format)
    ("velocity_rmse_mps", "v RMSE m/s", "{:.3f}"),
    ("max_velocity_drop_mps", "v drop m/s", "{:.3f}"),
    ("recovery_time_s", "recover s", "{:.2f}"),
    ("standstill_drift_m", "drift m", "{:.3f}"),
    ("steady_pitch_deg", "pitch deg", "{:.2f}"),
    ("steady_theta_ref_deg", "th_ref deg", "{:.2f}"),
    ("theta_eq_deg", "th_eq deg", "{:.2f}"),
    ("heading_drift_deg", "heading deg", "{:.2f}"),
    ("line_offset_m", "off line m", "{:.3f}"),
    ("tracking_rmse_mps", "track RMSE m/s", "{:.3f}"),
    ("peak_pitch_deg", "peak pitch deg", "{:.2f}"),
    ("peak_torque_nm", "peak T Nm", "{:.2f}"),
    ("peak_slip_mps", "slip m/s", "{:.3f}"),
    ("slip_time_s", "slipping s", "{:.2f}"),
    ("fell", "fell", "{}"),
)

#: columns shown even when every row is empty (the climb's: "-" there says the run never climbed)
ALWAYS = ("velocity_rmse_mps", "max_velocity_drop_mps", "recovery_time_s", "peak_torque_nm", "fell")


def run_modes(sc: Scenario, runner: Runner, modes=MODES, robot=None) -> tuple[dict, dict]:
    """``robot``: the RobotParams the metrics use (Eq. 3's static pitch; default Table 2)."""
    results, records = {}, {}
    for mode in modes:
        rec = runner(sc, mode)
        records[mode] = rec
        results[mode] = M.compute(rec, sc, robot)
    return results, records


def compare(sc: Scenario, runner: Runner, modes=MODES, plot_dir=None, robot=None) -> dict:
    """``{"scenario": name, "results": {mode: metrics}}``; fig3-slopes adds ``"variants"``
    (one entry per slope) and its ``results`` are those of the scenario's own slope."""
    from . import plots

    out = {
        "scenario": sc.name,
        "slope_deg": sc.slope_deg,
        "speed_mps": sc.speed_mps,
        "friction": sc.friction,
        "seed": sc.seed,
    }
    if sc.variants:
        out["variants"] = []
        for slope in sc.variants:
            v = variant(sc, slope)
            res, recs = run_modes(v, runner, modes, robot)
            out["variants"].append({"slope_deg": slope, "results": res})
            if plot_dir is not None:
                plots.scenario_figure(v, recs, plot_dir, suffix=f"-{slope:g}deg")
            if slope == sc.slope_deg:
                out["results"] = res
        if "results" not in out:
            out["results"], _ = run_modes(sc, runner, modes, robot)
    else:
        out["results"], recs = run_modes(sc, runner, modes, robot)
        if plot_dir is not None:
            out["plot"] = str(plots.scenario_figure(sc, recs, plot_dir))
    return out


def _cell(key, fmt, m):
    v = m.get(key)
    if v is None:
        if key == "recovery_time_s" and m.get("recovered") is False:
            return "never"
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return fmt.format(v)


def _rows(result: dict) -> list:
    rows = []
    if "sets" in result:
        for st in result["sets"]:
            for mode, m in st["results"].items():
                rows.append((st["label"], mode, m))
    elif "variants" in result:
        for var in result["variants"]:
            for mode, m in var["results"].items():
                rows.append((f"{var['slope_deg']:g} deg", mode, m))
    else:
        for mode, m in result["results"].items():
            rows.append(("", mode, m))
    return rows


def _columns(rows) -> list:
    # the columns with a value in some row (a flat scenario has no climb, a climb no heading)
    return [c for c in COLUMNS if c[0] in ALWAYS or any(_cell(c[0], c[2], m) != "-" for _, _, m in rows)]


def shown_headers(result: dict) -> list[str]:
    """The headers of the columns :func:`format_table` shows for ``result``."""
    return [h for _, h, _ in _columns(_rows(result))]


def shown_modes(result: dict) -> list[str]:
    return list(dict.fromkeys(mode for _, mode, _ in _rows(result)))


def format_table(result: dict, legend: bool = True) -> str:
    """The table of ``result``: a header naming the scenario and the robot, a row per (variant or
    set, controller), and with ``legend`` what each column and controller name means."""
    from .legend import controller_name
    from .legend import legend as legend_text

    rows = _rows(result)
    cols = _columns(rows)
    head = ["", "controller"] + [h for _, h, _ in cols]
    body = [[a, controller_name(mode)] + [_cell(k, f, m) for k, _, f in cols] for a, mode, m in rows]
    widths = [max(len(str(r[i])) for r in [head] + body) for i in range(len(head))]
    if not any(r[0] for r in body):
        widths[0] = 0
    if "sets" in result:
        robot = ""  # one file per row: named under the table
    elif result.get("config"):
        robot = f"; robot file {result['config']}"
    else:
        robot = "; robot: the built-in one (Table 2)"
    world = f", world {result['world']}" if result.get("world", "analytic") != "analytic" else ""
    lines = [
        f"== {result['scenario']} (slope {result['slope_deg']:g} deg, speed {result['speed_mps']:g} m/s, "
        f"friction {'on' if result['friction'] else 'off'}, seed {result['seed']}{world}{robot})"
    ]

    def fmt_row(r):
        return "  ".join(str(c).rjust(w) for c, w in zip(r, widths) if w).rstrip()

    lines.append(fmt_row(head))
    lines.append(fmt_row(["-" * w for w in widths]))
    lines.extend(fmt_row(r) for r in body)
    if "sets" in result and all(st.get("config") for st in result["sets"]):
        lines.append("robot files: " + ", ".join(f"{st['label']} = {st['config']}" for st in result["sets"]))
    if legend:
        lines.append(legend_text([h for _, h, _ in cols], shown_modes(result)))
    return "\n".join(lines)
