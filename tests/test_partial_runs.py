"""An interrupted twip compare keeps the rows that finished and marks the run it stopped in
(PARTIAL in its folder, removed when a run writes its info.json); twip export refuses a partial
run without --partial."""

from __future__ import annotations

import pytest

from tools import busrun
from tools.export import ExportError, export_mcap


def test_the_marker_goes_when_the_run_writes_its_info(tmp_path):
    busrun._start_partial(tmp_path)
    assert "interrupted" in busrun.partial_reason(tmp_path)
    busrun._write_info(tmp_path, {"scenario": "x"})
    assert busrun.partial_reason(tmp_path) is None and (tmp_path / "info.json").is_file()


def test_export_refuses_a_partial_run(tmp_path, capsys):
    (tmp_path / "bus.log").write_text("")
    busrun._start_partial(tmp_path)
    with pytest.raises(ExportError, match="is a partial run .*give --partial"):
        export_mcap(tmp_path)
    from tools import cli

    assert cli.main(["export", str(tmp_path), "--mcap"]) == 2
    assert "partial run" in capsys.readouterr().err


def test_ctrl_c_of_compare_prints_the_finished_rows(monkeypatch, capsys):
    from tools import cli, inprocess
    from tools.cli import compare as cmd_compare

    calls = []

    def runner(sc, mode):
        calls.append(mode)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return inprocess.run(sc, mode)

    monkeypatch.setattr(cmd_compare, "make_runner", lambda *a, **k: runner)
    assert cli.main(["compare", "ramp-climb", "--bus", "inprocess"]) == 130
    out, err = capsys.readouterr()
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("PID", "conventional", "proposed"))]
    assert [r[0] for r in rows] == ["PID"]
    assert "interrupted: 1 of 3 runs finished, their rows above" in out
    assert err.strip().endswith("twip compare: interrupted")
