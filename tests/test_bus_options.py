"""``twip doctor`` and ``twip bringup`` take the bus options of twip-fw and twip-sim (tools/busopts.py):
the example robot files (socketcan can0) serve against the simulator with ``--interface
udp_multicast --channel GROUP --port PORT``, and a bus that cannot be opened is one line, exit 2,
before any device is listed."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import bus_config, run_twip

from hal.robotfile import load
from tools.busopts import with_bus_options
from tools.busrun import bus_args
from tools.errors import UsageError
from tools.procs import ProcessGroup

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "table2-odrive-0.6.toml"
#: where this kernel has a can0 (a real controller, or a vcan named so), it may open: the no-CAN
#: case needs a can0 that does not exist
HAS_CAN0 = Path("/sys/class/net/can0").exists()


def _opts(**kw):
    return SimpleNamespace(**{k: kw.get(k) for k in ("interface", "channel", "port", "bitrate")})


def test_the_options_override_the_files_bus():
    rf = load(EXAMPLE)
    assert (rf.bus.interface, rf.bus.channel, rf.bus.bitrate) == ("socketcan", "can0", 1_000_000)
    assert with_bus_options(rf, _opts()) is rf
    udp = with_bus_options(rf, _opts(interface="udp_multicast", channel="239.255.1.2", port=23456))
    want = {"interface": "udp_multicast", "channel": "239.255.1.2", "port": 23456, "bitrate": 1_000_000}
    assert udp.bus.kwargs() == want
    # another interface: the file's channel (can0) is its own interface's, not carried over
    assert with_bus_options(rf, _opts(interface="virtual")).bus.channel is None
    assert with_bus_options(rf, _opts(channel="can1")).bus.kwargs()["channel"] == "can1"
    assert udp.drives == rf.drives and udp.path == rf.path
    with pytest.raises(UsageError, match="--port: a udp_multicast option, the interface is socketcan"):
        with_bus_options(rf, _opts(port=23456))


@pytest.mark.bus
def test_doctor_finds_the_simulators_drives_from_the_example_file(capsys):
    """twip-sim and twip doctor both read examples/table2-odrive-0.6.toml (socketcan can0), both
    told the same udp_multicast group and port on the command line: no robot file written here."""
    cfg = bus_config("udp")
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start(
            "sim",
            [PY, "-m", "sim_bus.main", "ramp-standstill", "--config", str(EXAMPLE), *bus_args(cfg)]
            + ["--idle-timeout", "30", "--max-wall", "120"],
        )
        assert pg.wait_line("sim", '{"ready"', 300), sim.stderr
        rc, out = run_twip(
            ["doctor", "--config", str(EXAMPLE), *bus_args(cfg), "--listen", "1.5", "--json"],
            capsys,
        )
    rep = json.loads(out)
    assert rep["bus"]["interface"] == "udp_multicast" and str(rep["bus"]["channel"]) == str(cfg.channel)
    devices = {d["name"]: d for d in rep["devices"]}
    drives = [d for d in rep["devices"] if d["name"].startswith("ODrive node")]
    assert sorted(d["name"] for d in drives) == ["ODrive node 3", "ODrive node 5"], list(devices)
    for d in drives:
        assert d["expected"] and d["verdict"] == "healthy", d
        assert d["state"]["axis_state"] == "IDLE", d
    assert "SIM" in devices
    # the rates the doctor judges on the wall clock (the heartbeats) depend on the machine's load: a
    # stalled simulator catches up in a burst (12.9 Hz against 10 seen once); printed, not asserted
    print("\ndoctor's problems:", rep["problems"])
    assert not [p for p in rep["problems"] if "wrong rate" not in p], rep["problems"]
    assert rc == rep["exit"] and (rc == 0) == (not rep["problems"]), (rc, rep["problems"])


@pytest.mark.bus
@pytest.mark.slow
def test_bringup_on_the_simulators_stand_from_the_example_file(tmp_path):
    """twip-sim --wheels-up and twip bringup both from examples/table2-odrive-0.6.toml (its true
    configuration), on one udp_multicast group and port given on the command line."""
    cfg = bus_config("udp")
    with ProcessGroup(grace_s=2.0) as pg:
        sim = pg.start(
            "sim",
            [PY, "-m", "sim_bus.main", "ramp-climb", "--wheels-up", "--config", str(EXAMPLE), *bus_args(cfg)]
            + ["--idle-timeout", "5", "--max-wall", "240"],
        )
        assert pg.wait_line("sim", '{"ready"', 300.0), sim.stderr
        bu = pg.start("bringup", [PY, "-m", "tools.cli", "bringup", "--config", str(EXAMPLE), *bus_args(cfg), "--yes"])
        pg.wait("bringup", 200.0)
    print(f"\n$ twip bringup --config {EXAMPLE.name} {' '.join(bus_args(cfg))} --yes\n{bu.stdout}")
    assert bu.returncode == 0, bu.stdout + bu.stderr
    assert "drives odrive-0.6" in bu.stdout, bu.stdout
    assert "ok    devices:" in bu.stdout and "FAIL" not in bu.stdout, bu.stdout


@pytest.mark.skipif(HAS_CAN0, reason="this machine has a can0: the bus may open")
@pytest.mark.parametrize(
    "flags", [[], ["--interface", "socketcan", "--channel", "can0"]], ids=["the-files-can0", "given-can0"]
)
@pytest.mark.parametrize("command", [["doctor", "--listen", "5"], ["bringup", "--yes"]], ids=["doctor", "bringup"])
def test_no_can_bus_is_one_line_and_exit_2_before_any_device(command, flags, capsys):
    """The example file's bus is socketcan can0; this machine has none (no CAN in the kernel, or no
    can0): the one line of twip-fw, not a list of missing devices."""
    from tools import cli

    rc = cli.main([command[0], "--config", str(EXAMPLE), *flags, *command[1:]])
    out, err = capsys.readouterr()
    assert out == "", out  # no device list, no progress
    assert rc == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"twip {command[0]}: error: cannot open CAN bus interface=socketcan channel=can0: ")
