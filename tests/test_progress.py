"""Progress bars of the long commands (tools/progress.py): drawn on standard error when it is a
terminal (here a pseudo-terminal), with the count, the rate and the time left; none with --json or
when standard error is not a terminal; the command's own output unchanged on standard output."""

from __future__ import annotations

import fcntl
import io
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class Pty:
    """A pseudo-terminal: ``.slave`` a text file on it (a terminal: isatty), ``read()`` what was drawn."""

    def __init__(self) -> None:
        self.master, slave = pty.openpty()
        # a terminal 40 rows x 160 columns (a fresh pty is 0 x 0, and tqdm draws nothing in 0 columns)
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
        self.slave = os.fdopen(slave, "w", buffering=1)

    def read(self) -> str:
        chunks = []
        while select.select([self.master], [], [], 0.1)[0]:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        return ANSI.sub("", b"".join(chunks).decode(errors="replace").replace("\r", "\n"))

    def close(self) -> None:
        self.slave.close()
        os.close(self.master)


@pytest.fixture
def term(monkeypatch):
    """A pseudo-terminal; ``term.attach()`` puts standard error on it (in the test's body: pytest's
    capture sets sys.stderr again when the test starts)."""
    t = Pty()
    t.attach = lambda: monkeypatch.setattr(sys, "stderr", t.slave)
    yield t
    t.close()


def _fake_row(case, scenario, **_):
    time.sleep(0.02)
    return {
        "fault": case.fault,
        "severity": case.severity,
        "scenario": scenario,
        "detected": True if case.spec else None,
        "ticks_to_detect": 5 if case.spec else None,
        "final_state": "BALANCING",
        "fault_code": "none",
        "fell": False,
        "torque_out_of_limits": False,
        "bad_frames_used": 0,
        "record": "complete",
        "spec": case.spec,
    }


def test_faults_draws_a_bar_on_a_terminal(term, monkeypatch, capsys):
    from tools import cli
    from tools.cli import faults as cmd_faults

    term.attach()
    monkeypatch.setattr(cmd_faults, "run_case", _fake_row)
    n = len(cmd_faults.QUICK)
    assert cli.main(["faults", "--quick", "--scenarios", "climb"]) == 0
    drawn = term.read()
    assert "faults: 100%" in drawn and f"{n}/{n}" in drawn, drawn
    assert re.search(r"\d/%d \[\d\d:\d\d<\d\d:\d\d" % n, drawn), drawn  # elapsed < time left
    assert "run/s" in drawn or "s/run" in drawn  # the rate
    assert "climb: " in drawn  # the case being run
    out = capsys.readouterr().out
    assert len([x for x in out.splitlines() if x.startswith(("none", "drop", "corrupt"))]) >= 3
    assert "runs in" in out and "faults:" not in out  # the table on stdout, no bar in it


def test_no_bar_with_json_or_without_a_terminal(term, monkeypatch, capsys):
    from tools import cli
    from tools.cli import faults as cmd_faults

    term.attach()
    monkeypatch.setattr(cmd_faults, "run_case", _fake_row)
    assert cli.main(["faults", "--quick", "--scenarios", "climb", "--json"]) == 0
    assert "faults:" not in term.read()
    capsys.readouterr()
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal
    assert cli.main(["faults", "--quick", "--scenarios", "climb"]) == 0
    assert sys.stderr.getvalue() == ""


def test_compare_and_demo_count_their_runs(term, monkeypatch, capsys):
    from tools import cli
    from tools.cli import compare as cmd_compare

    term.attach()
    calls = []

    def runner(sc, mode):
        calls.append((sc.name, mode))
        time.sleep(0.01)
        return None

    def fake_compare(sc, run, modes, plot_dir=None, robot=None):
        n = cmd_compare._n_runs(sc, len(modes)) // len(modes)
        for _ in range(n):
            for m in modes:
                run(sc, m)
        return {"scenario": sc.name, "results": {}}

    from tools import compare as C  # the command imports its runs when it runs

    monkeypatch.setattr(cmd_compare, "make_runner", lambda *a, **k: runner)
    monkeypatch.setattr(C, "compare", fake_compare)
    monkeypatch.setattr(C, "format_table", lambda res, **_: f"table {res['scenario']}")
    assert cli.main(["compare", "ramp-climb", "--bus", "inprocess"]) == 0
    drawn = term.read()
    assert "compare ramp-climb: 100%" in drawn and "3/3" in drawn, drawn
    assert "ramp-climb ndob-pitchref" in drawn
    assert cli.main(["demo", "--bus", "inprocess", "--scenarios", "fig3-slopes,ramp-climb"]) == 0
    drawn = term.read()
    assert "demo: 100%" in drawn and "15/15" in drawn, drawn  # fig3-slopes: 4 slopes x 3, ramp-climb: 3
    out = capsys.readouterr().out
    assert "table fig3-slopes" in out and "table ramp-climb" in out
    assert len(calls) == 3 + 15


def test_bench_counts_its_steps(term, monkeypatch, capsys):
    from tools import cli
    from tools.cli import bench as cmd_bench

    term.attach()

    def fake_run_all(quick, rt_options, sections, progress, realtime_s):
        for i in range(cmd_bench._steps(sections, rt_options)):
            progress(f"step {i}")
            time.sleep(0.01)
        return {}

    from tools.bench import report, suite  # the command imports them when it runs

    monkeypatch.setattr(suite, "run_all", fake_run_all)
    monkeypatch.setattr(report, "format_report", lambda res: "report")
    assert cli.main(["bench", "--sections", "plant,realtime"]) == 0
    drawn = term.read()
    assert "bench: 100%" in drawn and "4/4" in drawn, drawn  # plant; sleep baseline, 500 Hz, 1 kHz
    assert "twip bench:" not in drawn  # the step's name is on the bar, not a line of its own
    assert capsys.readouterr().out.strip() == "report"


@pytest.mark.slow
@pytest.mark.bus
@pytest.mark.full  # two bus runs: make test-all (test_faults_draws_a_bar_on_a_terminal draws the bar in process)
def test_twip_faults_shows_its_progress_in_a_terminal(tmp_path):
    """The real command, its standard error on a pseudo-terminal: two lockstep runs over udp."""
    t = Pty()
    try:
        p = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "faults", "--quick", "--only", "drop", "--scenarios", "climb"]
            + ["--bus", "udp", "--out", str(tmp_path)],
            stdout=subprocess.PIPE,
            stderr=t.slave,
            cwd=REPO,
            text=True,
        )
        drawn = ""
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < 600:
            drawn += t.read()
        out = p.communicate(timeout=60)[0]
        drawn += t.read()
    finally:
        t.close()
    assert p.returncode == 0, out
    for k in ("0/2", "1/2", "2/2"):
        assert "faults:" in drawn and k in drawn, drawn
    assert re.search(r"1/2 \[\d\d:\d\d<\d\d:\d\d, +[\d.]+s/run", drawn), drawn  # elapsed, time left, rate
    assert "climb: drop 5 % feedback" in drawn
    assert "2 runs in" in out and "faults:" not in out
    print("\n" + "\n".join(x for x in drawn.splitlines() if "faults:" in x))
