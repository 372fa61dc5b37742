"""Every column a table prints is explained (under the table and in docs/usage.md), and each
controller has one printed name: the tables' and the figures' are the same."""

from __future__ import annotations

from pathlib import Path

from firmware_py.params import CONTROLLER_NAMES, MODES
from tools.compare import COLUMNS, format_table
from tools.legend import COLUMN_MEANINGS

ROOT = Path(__file__).resolve().parents[1]

RESULT = {
    "scenario": "ramp-climb",
    "slope_deg": 10.0,
    "speed_mps": 1.5,
    "friction": True,
    "seed": 0,
    "results": {
        m: {"velocity_rmse_mps": 0.1, "theta_eq_deg": 10.59, "steady_pitch_deg": 11.5, "fell": False} for m in MODES
    },
}


def test_every_column_has_a_meaning_and_docs_usage_lists_it():
    usage = (ROOT / "docs" / "usage.md").read_text()
    assert "## Reading the tables" in usage
    for key, header, _ in COLUMNS:
        assert header in COLUMN_MEANINGS, header
        assert f"| `{header}` | `{key}` |" in usage, header
    for mode, name in CONTROLLER_NAMES.items():
        assert f"| {name} | `{mode}` |" in usage


def test_the_table_prints_the_figures_names_a_legend_and_the_robot():
    from tools.plots import LABELS

    text = format_table(RESULT)
    assert LABELS == CONTROLLER_NAMES
    rows = [line.strip() for line in text.splitlines()[3:6]]
    assert [r.split("  ")[0] for r in rows] == [CONTROLLER_NAMES[m] for m in MODES]
    assert "th_eq deg   the pitch at which the robot balances" in text and "(yes/no)" in text
    assert "False" not in text and " no" in text
    assert "robot: the built-in one (Table 2)" in text.splitlines()[0]
    assert "robot file examples/heavy-30kg.toml" in format_table({**RESULT, "config": "examples/heavy-30kg.toml"})
    assert "legend" not in format_table(RESULT, legend=False)
