"""What the printed tables' columns and names mean: one legend under each table (docs/usage.md,
"Reading the tables", has the same words)."""

from __future__ import annotations

from firmware_py.params import CONTROLLER_NAMES, MODES

#: header -> meaning, in the order of tools.compare.COLUMNS (the column's metric: tools/metrics.py)
COLUMN_MEANINGS = {
    "v RMSE m/s": "speed error, RMS over the climb (ramp entry to 0.5 m before its end)",
    "v drop m/s": "worst speed drop below the command on the climb",
    "recover s": "from the ramp entry until the speed stays within 5 % of the command (never: it did not)",
    "drift m": "how far the robot rolled while commanded to stand still",
    "pitch deg": "mean body pitch over the climb's last 1 s (+: top leaning forward, into the slope)",
    "th_ref deg": "the controller's pitch reference then (the lean it commands; 0 without one)",
    "th_eq deg": "the pitch at which the robot balances standing on this slope (Eq. 3, docs/model.md)",
    "heading deg": "heading change after the sideways weight was put on",
    "off line m": "how far the robot ended off its straight line after the sideways weight",
    "track RMSE m/s": "speed error, RMS over the whole run (velocity steps on flat ground)",
    "peak pitch deg": "largest |pitch| (what the speed tracking costs)",
    "peak T Nm": "largest commanded wheel torque",
    "slip m/s": "largest wheel slip (contact world only)",
    "slipping s": "time either wheel slipped faster than 0.05 m/s",
    "fell": "the pitch passed the tip-over limit (yes/no)",
}


def controller_name(mode: str) -> str:
    return CONTROLLER_NAMES.get(mode, mode)


def controllers_line(modes=MODES) -> str:
    """How the printed names map to the keys --controllers and the JSON take."""
    return "controllers: " + ", ".join(f"{controller_name(m)} = {m}" for m in modes) + " (--controllers, JSON)"


def legend(headers, modes=MODES) -> str:
    """The legend of a table with these column ``headers``: one line per column, then the names."""
    rows = [(h, COLUMN_MEANINGS[h]) for h in headers if h in COLUMN_MEANINGS]
    rows.append(("-", "not measured in this scenario (no climb, no weight, no contact)"))
    w = max(len(h) for h, _ in rows)
    lines = ['legend (docs/usage.md, "Reading the tables"):']
    lines += [f"  {h:<{w}}  {m}" for h, m in rows]
    lines.append("  " + controllers_line(modes))
    return "\n".join(lines)
