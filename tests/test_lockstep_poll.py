"""--lockstep-poll-us: busy-polling instead of blocking changes how the processes wait, never what
they compute. A polling run over udp_multicast gives the same recorded run as a blocking one."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from sim_bus.scenarios import build
from tools.cmd_run import run_over_bus

pytestmark = pytest.mark.bus


def test_polling_and_blocking_runs_record_the_same_run(tmp_path):
    sc = replace(build("ramp-climb"), duration_s=2.0)
    poll = ("--lockstep-poll-us", "500")
    rec_b, info_b = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "block")
    rec_p, info_p = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / "poll",
                                 fw_args=poll, sim_args=poll)
    for info in (info_b, info_p):
        assert not info["errors"], info["errors"]
        st = info["status"]
        assert st["state"] == "BALANCING" and st["missed_feedback"] == 0
        assert st["kernel_filter"].startswith("bpf")
    assert "--lockstep-poll-us" in info_p["argv"]["fw"] and "--lockstep-poll-us" in info_p["argv"]["sim"]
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
