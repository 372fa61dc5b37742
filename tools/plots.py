"""Figures in the manner of the seed's: the three controllers overlaid, one figure per scenario."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from firmware_py.params import CONTROLLER_NAMES  # noqa: E402

COLORS = {"pid": "tab:blue", "ndob": "tab:orange", "ndob-pitchref": "tab:green"}
SET_STYLES = ("-", "--", "-.")
LABELS = CONTROLLER_NAMES  # the printed names, the same as the tables'


def _lateral_weight(sc):
    """The first sideways weight put on (payload-lateral, Fig. 13), or None."""
    lateral = [ev for ev in sc.payload_events if ev.lateral_m != 0.0 and ev.mass_kg > 0]
    return lateral[0] if lateral else None


def scenario_figure(sc, records: dict, out_dir, suffix: str = "") -> Path:
    """The scenario's figure: velocity, pitch, the three disturbance estimates, the wheel torques;
    with a sideways weight (Fig. 13) also the heading and the distance off the line after it. One
    legend for the whole figure, under the panels (the controllers' colours, the robot files' line
    styles); what the line styles mean inside a panel is in the panel's title."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    side = _lateral_weight(sc)
    nrows = 4 if side is not None else 3
    fig, ax = plt.subplots(nrows, 2, figsize=(12, 3.1 * nrows + 1.0), sharex=True)
    deg = 180.0 / math.pi
    sets: list[str] = []
    any_ref = False
    for key, rec in records.items():
        # "SET: mode" (twip compare with several robot files): the mode's colour, a line style per set
        set_name, _, mode = key.rpartition(": ")
        if set_name and set_name not in sets:
            sets.append(set_name)
        c = COLORS.get(mode, None)
        lab = f"{set_name}: {LABELS.get(mode, mode)}" if set_name else LABELS.get(mode, mode)
        ls = SET_STYLES[sets.index(set_name) % len(SET_STYLES)] if set_name else "-"
        t = rec["t_s"]
        ax[0, 0].plot(t, rec["v_mps"], color=c, ls=ls, label=lab)
        ax[0, 1].plot(t, rec["theta_rad"] * deg, color=c, ls=ls)
        if np.any(rec["theta_ref_rad"] != 0.0) and not set_name:
            any_ref = True
            ax[0, 1].plot(t, rec["theta_ref_rad"] * deg, color=c, ls=":")
        ax[1, 0].plot(t, rec["d1_n"], color=c, ls=ls)
        ax[1, 1].plot(t, rec["d2_nm"], color=c, ls=ls)
        ax[2, 0].plot(t, rec["d3_nm"], color=c, ls=ls)
        ax[2, 1].plot(t, rec["tau_r_nm"], color=c, ls=ls)
        if not set_name:  # with several files the line styles are the files': the right wheel only
            ax[2, 1].plot(t, rec["tau_l_nm"], color=c, ls=":")
        if side is not None:
            a = int(np.searchsorted(t, side.t_s))
            psi = rec["psi_rad"]
            dpsi = np.zeros_like(psi)
            y = np.zeros_like(psi)
            if a < rec.n:
                dpsi[a:] = (psi[a:] - psi[a]) * deg
                dt = float(t[1] - t[0]) if rec.n > 1 else 0.0
                y[a:] = np.cumsum(rec["v_mps"][a:] * np.sin(psi[a:] - psi[a])) * dt
            ax[3, 0].plot(t, dpsi, color=c, ls=ls)
            ax[3, 1].plot(t, y, color=c, ls=ls)
    first = next(iter(records.values()))
    ax[0, 0].plot(first["t_s"], first["v_cmd_mps"], color="k", ls="--", lw=0.8, label="v command")
    ax[0, 0].set_ylabel("forward velocity (m/s)")
    ax[0, 1].set_ylabel("pitch (deg)")
    if any_ref:
        ax[0, 1].set_title("pitch (solid), pitch reference theta_ref (dotted)", fontsize=9)
    ax[1, 0].set_ylabel("d^1 wheel disturbance (N)")
    ax[1, 1].set_ylabel("d^2 body disturbance (N m)")
    ax[2, 0].set_ylabel("d^3 yaw disturbance (N m)")
    ax[2, 1].set_ylabel("wheel torque (N m)")
    ax[2, 1].set_title(
        "right wheel T_R" if sets else "right wheel T_R (solid), left wheel T_L (dotted)",
        fontsize=9,
    )
    if side is not None:
        ax[3, 0].set_ylabel("heading change (deg)")
        ax[3, 0].set_title(f"heading since the weight went on at {side.t_s:g} s (+: left)", fontsize=9)
        ax[3, 1].set_ylabel("off the line (m)")
        ax[3, 1].set_title("sideways distance from the line it drove (+: left)", fontsize=9)
    for a in ax.flat:
        a.grid(True, alpha=0.3)
    for a in ax[-1]:
        a.set_xlabel("time (s)")
    handles, labels = ax[0, 0].get_legend_handles_labels()
    fig.suptitle(
        f"{sc.name} ({sc.figure}): {sc.description}\n"
        f"slope {sc.slope_deg:g} deg, friction {'on' if sc.friction else 'off'}"
    )
    ncol = 4 if len(labels) <= 4 else (len(labels) + 1) // 2
    fig.legend(handles, labels, loc="lower center", ncol=min(ncol, 4), fontsize=8, frameon=False)
    legend_rows = math.ceil(len(labels) / min(ncol, 4))
    fig.tight_layout(rect=(0, 0.018 * legend_rows + 0.01, 1, 1))
    path = out_dir / f"{sc.name}{suffix}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
