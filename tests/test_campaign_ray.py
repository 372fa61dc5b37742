"""twip campaign --backend ray (tools/campaign.py run_ray): the same spec and seed give the same rows,
bit for bit, on a local Ray cluster as on the local process pool. Skipped where Ray is not installed
(the plain install); the ``test`` extra has it, so CI runs it.

The 50-run campaign is campaigns/smoke.toml (150 tasks: three controllers) with its runs cut to 2 s of
simulated time to keep the cost small; the spec's distributions, seed and tasks are the shipped ones."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="Ray is not installed (the ray extra: pip install 'twip[ray]')")

from tools import campaign as C  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


# a Ray cluster started and 50 runs: make test-all (make test: the local pool, campaigns of a few runs)
@pytest.mark.full
def test_ray_local_cluster_gives_the_local_pools_rows_on_50_runs(tmp_path):
    spec = replace(C.load_spec(REPO / "campaigns" / "smoke.toml"), duration_s=2.0)
    assert spec.runs == 50 and len(spec.controllers) == 3
    local = C.run_campaign(spec, tmp_path / "local", backend="local", workers=2)
    ray = C.run_campaign(spec, tmp_path / "ray", backend="ray", workers=2)
    assert local["ran"] == ray["ran"] == 150
    a = (tmp_path / "local" / "runs.json").read_text()
    b = (tmp_path / "ray" / "runs.json").read_text()
    assert a == b, "the rows differ between the local pool and Ray"
    # and both are the rows of the tasks run alone in this process
    rows = sorted(ray["rows"], key=C._row_order)
    for r in rows[:: len(rows) // 5]:
        assert C.run_task(spec, r["index"], r["controller"]) == r
    # the campaign did vary: not every task gave the same outcome
    assert len({(r["fell"], r["success"]) for r in rows}) > 1
