"""Lockstep speed options (--lockstep-poll-us, --cpu, --cpu-dma-latency-us) change how the processes
wait and where they run, never what they compute: a run with all of them over udp_multicast
records the same run as one with none."""

from __future__ import annotations

import struct
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from firmware_py import rt
from sim_bus.scenarios import build
from tools.busrun import run_over_bus, speed_args

pytestmark = pytest.mark.bus


@pytest.mark.full  # three bus runs: make test-all (the options' argv and the PM QoS request are checked below)
def test_polling_and_blocking_runs_record_the_same_run(tmp_path):
    sc = replace(build("ramp-climb"), duration_s=2.0)
    sim_fast, fw_fast = speed_args(500, "0,0", 0)  # one CPU: runs on any machine
    rec_b, info_b = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "block")
    rec_p, info_p = run_over_bus(
        sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "poll", fw_args=fw_fast, sim_args=sim_fast
    )
    for info in (info_b, info_p):
        assert not info["errors"], info["errors"]
        st = info["status"]
        assert st["state"] == "BALANCING" and st["missed_feedback"] == 0
        assert st["kernel_filter"].startswith("bpf")
    assert "--lockstep-poll-us" in info_p["argv"]["fw"] and "--lockstep-poll-us" in info_p["argv"]["sim"]
    applied = info_p["status"]["rt"]
    assert applied["cpu"] == 0
    # 0 where /dev/cpu_dma_latency is writable (root), False (with a warning) elsewhere
    assert applied["cpu_dma_latency_us"] in (0, False)
    if applied["cpu_dma_latency_us"] is False:
        assert "cpu-dma-latency-us" in (info_p["stderr_tail"]["fw"] or "")
    assert rec_b.n == rec_p.n == 1000
    for col in ("v_mps", "theta_rad", "x_m", "tau_r_nm", "tau_l_nm", "theta_ref_rad"):
        np.testing.assert_array_equal(rec_b[col], rec_p[col], err_msg=col)


@pytest.mark.parametrize("module", ["firmware_py.main", "sim_bus.main"])
def test_bad_poll_budget_is_refused(module):
    args = [sys.executable, "-m", module]
    if module == "sim_bus.main":
        args.append("ramp-climb")
    p = subprocess.run(args + ["--lockstep-poll-us", "-5"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "lockstep-poll-us" in p.stderr and "-5" in p.stderr


def test_sim_refuses_a_bad_cpu():
    p = subprocess.run(
        [sys.executable, "-m", "sim_bus.main", "ramp-climb", "--cpu", "-1"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2 and "--cpu" in p.stderr


def test_speed_args_map_and_refuse():
    assert speed_args() == ((), ())
    sim, fw = speed_args(1000, "0,1", 0)
    assert sim == ("--lockstep-poll-us", "1000", "--cpu", "0")
    assert fw == ("--lockstep-poll-us", "1000", "--cpu", "1", "--cpu-dma-latency-us", "0")
    for bad in (
        {"poll_us": -1.0},
        {"poll_us": float("nan")},
        {"cpus": "0"},
        {"cpus": "a,b"},
        {"cpus": "0,-1"},
        {"qos_us": -1},
    ):
        with pytest.raises(ValueError):
            speed_args(**bad)


def test_cpu_dma_latency_request_is_written_and_released(tmp_path, monkeypatch):
    f = tmp_path / "qos"
    f.write_bytes(b"")
    assert rt.request_cpu_dma_latency(7, str(f)) == 7
    try:
        assert f.read_bytes() == struct.pack("i", 7)  # the kernel's format: a native s32
        assert rt._qos_fd is not None
    finally:
        rt.release_cpu_dma_latency()
    assert rt._qos_fd is None
    warnings = []
    done = rt.apply(rt.RtOptions(cpu_dma_latency_us=0), warnings.append)
    if done["cpu_dma_latency_us"] is False:  # not root, or no such device
        assert warnings and "--cpu-dma-latency-us 0" in warnings[0]
    else:
        assert done["cpu_dma_latency_us"] == 0
    rt.release_cpu_dma_latency()
    with pytest.raises(ValueError):
        rt.RtOptions(cpu_dma_latency_us=-2)
