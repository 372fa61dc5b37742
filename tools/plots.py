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


def scenario_figure(sc, records: dict, out_dir, suffix: str = "") -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    deg = 180.0 / math.pi
    sets: list[str] = []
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
        ax[0, 1].plot(t, rec["theta_rad"] * deg, color=c, ls=ls, label=f"{lab}: pitch")
        if np.any(rec["theta_ref_rad"] != 0.0):
            ax[0, 1].plot(t, rec["theta_ref_rad"] * deg, color=c, ls=":", label=f"{lab}: theta_ref")
        ax[1, 0].plot(t, rec["d1_n"], color=c, ls=ls, label=lab)
        ax[1, 1].plot(t, rec["d2_nm"], color=c, ls=ls, label=lab)
        ax[2, 0].plot(t, rec["d3_nm"], color=c, ls=ls, label=lab)
        ax[2, 1].plot(t, rec["tau_r_nm"], color=c, ls=ls, label=f"{lab}: T_R")
        ax[2, 1].plot(t, rec["tau_l_nm"], color=c, ls=":", label=f"{lab}: T_L")
    first = next(iter(records.values()))
    ax[0, 0].plot(first["t_s"], first["v_cmd_mps"], color="k", ls="--", lw=0.8, label="v command")
    ax[0, 0].set_ylabel("forward velocity (m/s)")
    ax[0, 1].set_ylabel("pitch (deg)")
    ax[1, 0].set_ylabel("d^1 wheel disturbance (N)")
    ax[1, 1].set_ylabel("d^2 body disturbance (N m)")
    ax[2, 0].set_ylabel("d^3 yaw disturbance (N m)")
    ax[2, 1].set_ylabel("wheel torque (N m)")
    for a in ax.flat:
        a.grid(True, alpha=0.3)
    for a in ax[2]:
        a.set_xlabel("time (s)")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].legend(fontsize=6)
    ax[2, 1].legend(fontsize=6, ncol=2)
    fig.suptitle(
        f"{sc.name} ({sc.figure}): {sc.description}\n"
        f"slope {sc.slope_deg:g} deg, friction {'on' if sc.friction else 'off'}"
    )
    fig.tight_layout()
    path = out_dir / f"{sc.name}{suffix}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
