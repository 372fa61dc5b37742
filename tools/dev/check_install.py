"""``python -m tools.dev.check_install``: the robot's install (no extras), checked as a robot would get it.

1. a fresh venv, ``pip install <this repository>`` with no extras;
2. ``pip list`` holds none of the simulator's and tools' packages (numba, llvmlite, matplotlib,
   python-control, scipy);
3. ``twip-fw --config examples/table2-odrive-0.6.toml --help`` works, and the installed package
   reads its DBC from inside itself (``hal/dbc_files``, importlib.resources), not from a checkout;
4. the robot's ``twip`` commands there: ``twip --help``, ``twip check`` of every example robot file
   (those with ``design = "lqr"``: exit 2 with the one line naming the tools extra, as python-control
   is not there), ``twip doctor --help``, ``twip bringup --help``, and ``twip gains`` naming its
   extra; the ``twip --help`` wall time there and in this (full) install;
5. that ``twip doctor``, from the plain venv, against a twip-sim of this (full) install started from
   the same example file, both told one udp_multicast group and port on loopback (no robot file
   written for it): every device found, exit 0;
6. that ``twip tune`` of the plain venv reads every parameter of the plain venv's twip-fw (lockstep
   against twip-sim of this install, udp_multicast on loopback) and saves them into a copy of the
   robot file that ``twip check`` accepts (tomlkit is a base dependency);
7. that twip-fw balances ``ramp-climb`` against the simulator of this (full) install, lockstep over
   udp_multicast on loopback (``twip run --fw-command``).

Each command it ran is printed with ok or FAIL. Needs the package index (pip) and about a minute or
two; runs as root with no standard input (CI). Exit 0 when all hold, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
NOT_ON_THE_ROBOT = ("numba", "llvmlite", "matplotlib", "control", "scipy")
#: runs of ``twip --help`` whose median is reported
HELP_RUNS = 5


def _run(argv, **kw) -> subprocess.CompletedProcess:
    kw.setdefault("stdin", subprocess.DEVNULL)
    kw.setdefault("timeout", 300)
    return subprocess.run(argv, capture_output=True, text=True, **kw)


def _show(argv) -> str:
    """``argv`` as the user types it: the program's name, paths under the repository relative."""
    out = [Path(argv[0]).name]
    for a in argv[1:]:
        a = str(a)
        out.append(os.path.relpath(a, ROOT) if a.startswith(str(ROOT)) else a)
    return " ".join(out)


def _first_line(text: str) -> str:
    return next((ln for ln in text.splitlines() if ln.strip()), "")


def help_time(twip: Path, cwd: str) -> float | None:
    """Median wall time of ``twip --help`` over HELP_RUNS runs, in s (None: it failed)."""
    times = []
    for _ in range(HELP_RUNS):
        t0 = time.perf_counter()
        r = _run([str(twip), "--help"], cwd=cwd)
        times.append(time.perf_counter() - t0)
        if r.returncode:
            return None
    return statistics.median(times)


def _lqr(path: Path) -> bool:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return tomllib.loads(path.read_text()).get("controller", {}).get("design") == "lqr"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.dev.check_install", description=__doc__.split("\n")[0])
    ap.add_argument("--venv", help="where to create the venv (default: a temporary directory)")
    ap.add_argument("--config", default=str(ROOT / "examples" / "table2-odrive-0.6.toml"), help="robot file")
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="twip-fw-install-")
    venv = Path(args.venv or Path(tmp) / "venv")
    ok = True

    def report(good: bool, text: str) -> None:
        nonlocal ok
        ok = ok and good
        print(f"{'ok  ' if good else 'FAIL'} {text}", flush=True)

    print(f"check-install: a fresh venv at {venv}, pip install {ROOT} (no extras)", flush=True)
    r = _run([sys.executable, "-m", "venv", str(venv)])
    if r.returncode:
        report(False, f"venv: {r.stderr.strip()}")
        return 1
    py = venv / "bin" / "python"
    r = _run([str(py), "-m", "pip", "install", "--quiet", str(ROOT)])
    report(r.returncode == 0, "pip install ." + ("" if r.returncode == 0 else f": {r.stderr.strip()[-400:]}"))
    if r.returncode:
        return 1
    r = _run([str(py), "-m", "pip", "list", "--format", "json"])
    pkgs = {p["name"].lower(): p["version"] for p in json.loads(r.stdout)}
    extra = sorted(set(NOT_ON_THE_ROBOT) & set(pkgs))
    report(
        not extra,
        f"pip list: {len(pkgs)} packages, none of {', '.join(NOT_ON_THE_ROBOT)}"
        + (f" (found {extra})" if extra else ""),
    )
    print("     " + ", ".join(f"{k} {v}" for k, v in sorted(pkgs.items())))
    fw = venv / "bin" / "twip-fw"
    r = _run([str(fw), "--config", args.config, "--help"], cwd=tmp)
    report(r.returncode == 0 and "--config" in r.stdout, f"twip-fw --config {Path(args.config).name} --help")
    r = _run([str(py), "-c", "from hal.dbc import DBC_PATH; print(DBC_PATH)"], cwd=tmp)
    path = r.stdout.strip()
    report(
        r.returncode == 0 and "site-packages" in path and Path(path).is_file(),
        f"the installed firmware reads its DBC from the package: {path or r.stderr.strip()}",
    )
    twip = venv / "bin" / "twip"
    robot_commands(twip, args.config, tmp, report)
    doctor_against_the_simulator(twip, args.config, tmp, report)
    tune_against_the_simulator(twip, fw, args.config, tmp, report)
    env = dict(os.environ)
    r = _run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "ramp-climb",
            "--controller",
            "ndob-pitchref",
            "--bus",
            "udp",
            "--config",
            args.config,
            "--fw-command",
            str(fw),
            "--out",
            str(Path(tmp) / "run"),
            "--json",
        ],
        cwd=ROOT,
        env=env,
        timeout=900,
    )
    res = {}
    try:
        res = json.loads(r.stdout)
    except json.JSONDecodeError:
        pass
    st = res.get("status") or {}
    good = r.returncode == 0 and st.get("state") == "BALANCING" and not res.get("fell", True)
    report(
        good,
        f"that twip-fw against twip-sim (lockstep, udp_multicast): ramp-climb state {st.get('state')}, "
        f"v RMSE {res.get('velocity_rmse_mps')} m/s, fell {res.get('fell')}, record "
        f"{(res.get('record') or {}).get('message', '?')}" + ("" if good else f"\n{r.stderr[-800:]}"),
    )
    print("check-install: " + ("all hold" if ok else "FAILED"))
    return 0 if ok else 1


def robot_commands(twip: Path, config: str, cwd: str, report) -> None:
    """The robot's ``twip`` commands on the plain install, and ``twip --help``'s wall time there and
    in this (full) install."""
    r = _run([str(twip), "--help"], cwd=cwd)
    report(
        r.returncode == 0 and "doctor" in r.stdout and "bringup" in r.stdout,
        "twip --help" + ("" if r.returncode == 0 else f": exit {r.returncode}: {r.stderr.strip()[-600:]}"),
    )
    for example in sorted((ROOT / "examples").glob("*.toml")):
        argv = [str(twip), "check", str(example)]
        r = _run(argv, cwd=cwd)
        one_line = len(r.stderr.splitlines()) == 1
        if _lqr(example):
            good = r.returncode == 2 and r.stdout == "" and "twip[tools]" in r.stderr and one_line
            what = f'exit {r.returncode}, {_first_line(r.stderr) or "(no message)"} (design = "lqr")'
        else:
            good = r.returncode == 0 and r.stdout.startswith(f"{example}: ok") and r.stderr == ""
            what = f"exit {r.returncode}" + ("" if good else f": {(r.stderr or r.stdout).strip()[-600:]}")
        report(good, f"{_show(argv)}: {what}")
    for cmd in ("doctor", "bringup"):
        argv = [str(twip), cmd, "--help"]
        r = _run(argv, cwd=cwd)
        good = r.returncode == 0 and all(o in r.stdout for o in ("--interface", "--channel", "--port", "--bitrate"))
        report(good, f"{_show(argv)}: the bus options" + ("" if good else f": {r.stderr.strip()[-600:]}"))
    argv = [str(twip), "gains"]
    r = _run(argv, cwd=cwd)
    good = r.returncode == 2 and "twip[tools]" in r.stderr and len(r.stderr.splitlines()) == 1
    report(good, f"{_show(argv)}: exit {r.returncode}, {_first_line(r.stderr) or '(no message)'}")
    plain_s = help_time(twip, cwd)
    full_s = help_time(Path(sys.executable).parent / "twip", cwd)
    fmt = lambda t: "failed" if t is None else f"{t:.3f} s"  # noqa: E731
    report(
        plain_s is not None and full_s is not None,
        f"twip --help wall time, median of {HELP_RUNS} runs: {fmt(plain_s)} on this plain install, "
        f"{fmt(full_s)} on the full install ({Path(sys.executable).parents[1]})",
    )


def doctor_against_the_simulator(twip: Path, config: str, cwd: str, report) -> None:
    """``twip doctor`` of the plain venv against twip-sim of this (full) install, both started from
    the same robot file (its [bus]: socketcan can0) with one udp_multicast group and port."""
    from hal.bus import unique_udp_channel

    from ..busrun import bus_args
    from ..procs import ProcessGroup

    cfg = unique_udp_channel()
    bus = bus_args(cfg)
    sim_argv = [sys.executable, "-m", "sim_bus.main", "ramp-standstill", "--config", config, *bus]
    argv = [str(twip), "doctor", "--config", config, *bus, "--listen", "2", "--json"]
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start("sim", sim_argv + ["--idle-timeout", "30", "--max-wall", "300"], cwd=str(ROOT))
        if not pg.wait_line("sim", '{"ready"', 300):
            report(False, f"twip-sim for twip doctor did not start: {sim.stderr[-600:]}")
            return
        r = _run(argv, cwd=cwd)
    try:
        rep = json.loads(r.stdout)
    except json.JSONDecodeError:
        rep = {}
    found = [d for d in rep.get("devices", []) if d.get("expected")]
    healthy = [d["name"] for d in found if d.get("verdict") == "healthy"]
    good = r.returncode == 0 and rep.get("exit") == 0 and len(healthy) == len(found) > 0
    report(
        good,
        f"{_show(argv).replace(str(cfg.channel), 'GROUP')} against twip-sim (full install, same file): exit "
        f"{r.returncode}, healthy: {', '.join(healthy) or '-'}"
        + ("" if good else f"; problems {rep.get('problems')}; {r.stderr.strip()[-600:]}"),
    )


def tune_against_the_simulator(twip: Path, fw: Path, config: str, cwd: str, report) -> None:
    """``twip tune list`` and ``save`` of the plain venv against its own twip-fw, in lockstep with
    twip-sim of this (full) install (its host enables the robot), the same robot file with
    ``realtime = false``; ``twip check`` of the saved copy."""
    from hal.bus import unique_udp_channel

    from ..busrun import bus_args
    from ..procs import ProcessGroup

    cfg = unique_udp_channel()
    bus = bus_args(cfg)
    robot = Path(cwd) / "tune-robot.toml"
    robot.write_text(Path(config).read_text().replace("realtime = true ", "realtime = false"))
    plan = Path(cwd) / "tune-plan.toml"
    plan.write_text("[plan]\nduration_s = 600.0\n[[step]]\nt_s = 0.0\nspeed_mps = 0.0\n")
    sim_argv = [sys.executable, "-m", "sim_bus.main", "ramp-standstill", "--config", str(robot), *bus]
    sim_argv += ["--plan", str(plan), "--idle-timeout", "30", "--max-wall", "300"]
    fw_argv = [str(fw), "--config", str(robot), *bus, "--no-realtime", "--ticks", "1000000"]
    saved = Path(cwd) / "tune-saved.toml"
    tune = [str(twip), "tune", "--config", str(robot), *bus]
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start("sim", sim_argv, cwd=str(ROOT))
        if not pg.wait_line("sim", '{"ready"', 300):
            report(False, f"twip-sim for twip tune did not start: {sim.stderr[-600:]}")
            return
        pg.start("fw", fw_argv, cwd=cwd)
        for _ in range(60):  # the firmware's start-up (imports, its devices): exit 3 until it answers
            listed = _run([*tune, "list"], cwd=cwd)
            if listed.returncode != 3:
                break
            time.sleep(1.0)
        save = _run([*tune, "save", str(saved)], cwd=cwd)
    check = _run([str(twip), "check", str(saved)], cwd=cwd)
    n = len(listed.stdout.splitlines())
    good = listed.returncode == 0 and n > 0 and save.returncode == 0 and check.returncode == 0
    report(
        good,
        f"twip tune --config {robot.name} GROUP list / save FILE (plain venv, against its twip-fw in lockstep): "
        f"exit {listed.returncode}, {n} parameters; save exit {save.returncode}; twip check of the saved file exit "
        f"{check.returncode}" + ("" if good else f": {(listed.stderr + save.stderr + check.stderr).strip()[-600:]}"),
    )


if __name__ == "__main__":
    sys.exit(main())
