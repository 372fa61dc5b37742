"""``twip run`` over a bus (twip-sim + logger + twip-fw) against the one-process reference run,
and tools.procs.ProcessGroup leaving nothing running on any way out.

Tolerances of the bus run versus tools.inprocess.run (same scenario, controller, seed), and why:
the bus carries quantised signals (pitch 1e-4 rad, encoder counts 2*pi/16384, rates 2e-3 rad/s,
torques 1e-3 N m) into the controller and the metrics come from quantised truth frames (v 1e-3
m/s), so the closed loops are not bit-identical but differ by noise of that size. Accepted:
velocity RMSE and velocity drop within 10 % + 0.005 m/s, steady pitch and theta_ref within
0.2 deg, peak torque within 10 % + 0.05 N m, same fell. The log of the lockstep run must hold
every tick (no row missing; a udp datagram lost to the logger is held and counted, <= 0.5 %).
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from tools.procs import ProcessGroup, ProcTimeout

REPO = Path(__file__).resolve().parent.parent


def _missing_modules() -> str | None:
    for mod in ("firmware_py.main", "sim_bus.main"):
        try:
            if importlib.util.find_spec(mod) is None:
                return f"{mod} is not available yet"
        except ImportError as e:
            return f"{mod} cannot be imported: {e}"
    return None


MISSING = _missing_modules()
needs_nodes = pytest.mark.skipif(MISSING is not None, reason=MISSING or "")


# --------------------------------------------------------------------------------------------------
# ProcessGroup


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is not running
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_dead(pids, timeout=5.0) -> list:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        left = [p for p in pids if _alive(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


# a child that ignores SIGTERM and starts a grandchild; prints both pids
STUBBORN = textwrap.dedent("""
    import signal, subprocess, sys, time
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ignore_term = "import signal,time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)"
    g = subprocess.Popen([sys.executable, "-c", ignore_term])
    print(g.pid, flush=True)
    print("ready", file=sys.stderr, flush=True)
    time.sleep(600)
""")


def _start_two(pg):
    a = pg.start("sleeper", [sys.executable, "-c", "import time; time.sleep(600)"])
    b = pg.start("stubborn", [sys.executable, "-c", STUBBORN])
    t0 = time.monotonic()
    while not b.stdout_lines and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    return [a.pid, b.pid, int(b.stdout_lines[0])]


def test_procs_normal_exit_collects_output():
    with ProcessGroup() as pg:
        p = pg.start("echo", [sys.executable, "-c", "import sys; print('out'); print('err', file=sys.stderr)"])
        assert pg.wait(timeout=30)
    assert p.returncode == 0 and p.stdout == "out\n" and p.stderr == "err\n"
    assert not p.stopped_by_us and p.wall_s is not None


def test_procs_stopped_on_exception():
    with pytest.raises(RuntimeError):
        with ProcessGroup(grace_s=0.5) as pg:
            pids = _start_two(pg)
            raise RuntimeError("boom")
    assert _wait_dead(pids) == []
    assert pg.procs["stubborn"].killed


def test_procs_stopped_on_keyboard_interrupt():
    with pytest.raises(KeyboardInterrupt):
        with ProcessGroup(grace_s=0.5) as pg:
            pids = _start_two(pg)
            raise KeyboardInterrupt
    assert _wait_dead(pids) == []


def test_procs_wall_timeout():
    with ProcessGroup(grace_s=0.5) as pg:
        pids = _start_two(pg)
        with pytest.raises(ProcTimeout) as ei:
            pg.wait(timeout=0.3)
        assert set(ei.value.names) == {"sleeper", "stubborn"}
        assert _wait_dead(pids) == []
    assert pg.procs["sleeper"].stopped_by_us and not pg.procs["sleeper"].killed


def test_procs_orchestrator_sigint_and_sigterm(tmp_path):
    """A real orchestrator process interrupted by SIGINT (Ctrl-C) or SIGTERM stops its children."""
    # SIGINT as a terminal's Ctrl-C delivers it: a process started from a background job (make test &,
    # a CI runner) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    script = textwrap.dedent(f"""
        import signal, sys, time
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.path.insert(0, {str(REPO)!r})
        from tools.procs import ProcessGroup
        with ProcessGroup(grace_s=0.5) as pg:
            a = pg.start("sleeper", [sys.executable, "-c", "import time; time.sleep(600)"])
            print(a.pid, flush=True)
            pg.wait(timeout=600)
    """)
    for sig in (signal.SIGINT, signal.SIGTERM):
        orch = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        try:
            child = int(orch.stdout.readline())
            assert _alive(child)
            orch.send_signal(sig)
            orch.wait(timeout=20)
            assert _wait_dead([child]) == [], sig
        finally:
            if orch.poll() is None:
                orch.kill()
                orch.wait()


# --------------------------------------------------------------------------------------------------
# twip run over the bus


def _twip_run(*args, timeout=900):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        env=env,
    )


@pytest.fixture(scope="module")
def reference():
    from sim_bus.scenarios import build
    from tools import inprocess, metrics

    sc = build("ramp-climb")
    return metrics.compute(inprocess.run(sc, "ndob-pitchref"), sc)


def _close(a, b, rel, abs_):
    return a is not None and b is not None and abs(a - b) <= rel * abs(b) + abs_


@pytest.mark.bus
@pytest.mark.slow
@needs_nodes
# (over socketcan the same claim is tests/test_bus_claims.py's [socketcan] climb, for all three
# controllers: not repeated here, where a run costs minutes in the emulated machine)
@pytest.mark.parametrize("transport", ["udp"])
def test_run_matches_inprocess(tmp_path, reference, transport):
    out = tmp_path / "run"
    r = _twip_run("ramp-climb", "--controller", "ndob-pitchref", "--bus", transport, "--out", str(out), "--json")
    assert r.returncode == 0, f"rc {r.returncode}\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    res = json.loads(r.stdout)
    assert res["scenario"] == "ramp-climb" and res["controller"] == "ndob-pitchref"
    expect_iface = "udp_multicast" if transport == "udp" else "socketcan"
    assert res["bus"]["interface"] == expect_iface
    if transport == "udp":
        assert res["bus"]["port"]
    ref = reference
    assert res["fell"] is ref["fell"] is False
    for key in ("velocity_rmse_mps", "max_velocity_drop_mps"):
        assert _close(res[key], ref[key], 0.10, 0.005), (key, res[key], ref[key])
    for key in ("steady_pitch_deg", "steady_theta_ref_deg"):
        assert _close(res[key], ref[key], 0.0, 0.2), (key, res[key], ref[key])
    assert _close(res["peak_torque_nm"], ref["peak_torque_nm"], 0.10, 0.05)
    assert res["theta_eq_deg"] == ref["theta_eq_deg"]
    st = res["status"]
    assert st["ticks"] == 11000 and st["state"] != "FAULT" and st["missed_feedback"] == 0
    assert res["rtf"] and res["rtf"] > 0
    # the log: both files exist and python-can reads them
    assert "ticks" not in res["missing"]
    assert sum(v for k, v in res["missing"].items()) <= 0.005 * 11000 * 4
    for kind in ("candump", "blf"):
        p = Path(res["log"][kind])
        assert p.is_file() and p.parent == out
        with can.LogReader(str(p)) as reader:
            n = sum(1 for _ in reader)
        assert n >= 11000 * 10, (kind, n)


# --- start-up that does not assume speed ---------------------------------------------------------


@pytest.mark.bus
def test_the_firmware_starts_when_the_simulator_is_ready(tmp_path, monkeypatch):
    """twip-sim takes 3 s to be ready (a slow start: a first numba compile on an emulated CPU),
    the firmware's own device wait is 1 s: the run still goes through, because twip-fw is started
    on twip-sim's ready line, not on a fixed clock."""
    from dataclasses import replace

    from sim_bus.scenarios import build
    from tools.busrun import run_over_bus

    monkeypatch.setenv("TWIP_SIM_START_DELAY_S", "3")
    sc = replace(build("ramp-climb"), duration_s=1.0)
    rec, info = run_over_bus(sc, "pid", bus="udp", out_dir=tmp_path / "slow", fw_args=("--device-timeout", "1"))
    assert not info["errors"], info["errors"]
    assert info["sim_ready_s"] >= 3.0 and info["status"]["ticks"] == 500 and rec.n == 500


@pytest.mark.bus
def test_a_simulator_that_is_never_ready_fails_the_run_naming_it(tmp_path, monkeypatch):
    from dataclasses import replace

    from sim_bus.scenarios import build
    from tools.busrun import RunError, run_over_bus

    sc = replace(build("ramp-climb"), duration_s=1.0)
    monkeypatch.setenv("TWIP_SIM_START_DELAY_S", "30")
    with pytest.raises(RunError, match="twip-sim was not ready within 2 s"):
        run_over_bus(sc, "pid", bus="udp", out_dir=tmp_path / "never", start_timeout=2.0)
    monkeypatch.delenv("TWIP_SIM_START_DELAY_S")
    with pytest.raises(RunError, match="twip-sim exited with code 2 before it was ready"):
        run_over_bus(sc, "pid", bus="udp", out_dir=tmp_path / "bad", sim_args=("--physics-rate", "-1"))
