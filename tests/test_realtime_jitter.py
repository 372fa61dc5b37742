"""The lockstep jitter mode (hal.jitter, docs/realtime.md): real time's timing, drawn and seeded,
so its effect on the climb is deterministic here, and the firmware's fix (differencing the wheel
angles over the samples' own spacing) can be shown to work. Over udp_multicast, lockstep."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bus.scenarios import build
from tools import metrics
from tools.busrun import run_over_bus

#: four whole climbs: make test-all; the fix itself (the estimator over the samples' own spacing)
#: and the draws are tested in short form in tests/test_jitter.py
pytestmark = [pytest.mark.bus, pytest.mark.slow, pytest.mark.full]


def _climb(tmp_path, name, **kw):
    sc = build("ramp-climb")
    rec, info = run_over_bus(sc, "ndob-pitchref", bus="udp", out_dir=tmp_path / name, **kw)
    assert not info["errors"], info["errors"]
    m = metrics.compute(rec, sc)
    t = rec.cols["t_s"][: rec.n]
    v = rec.cols["v_mps"][: rec.n]
    w = (t >= 18.0) & (t <= 22.0)  # on the ramp, settled: the wobble
    return m, float(np.std(v[w])), rec, info


def test_real_time_timing_wobbles_the_climb_and_the_fix_removes_it(tmp_path):
    lock, lock_std, _, _ = _climb(tmp_path, "lockstep")
    before, before_std, _, info = _climb(tmp_path, "before", jitter="1", fixed_dt=True)
    after, after_std, rec, _ = _climb(tmp_path, "after", jitter="1")
    again, _, rec2, _ = _climb(tmp_path, "again", jitter="1")
    print(
        f"\nlockstep RMSE {lock['velocity_rmse_mps']:.4f} std {lock_std:.4f}; jitter before the fix "
        f"{before['velocity_rmse_mps']:.4f} std {before_std:.4f} recovery {before['recovery_time_s']}; "
        f"after {after['velocity_rmse_mps']:.4f} std {after_std:.4f} recovery {after['recovery_time_s']}"
    )
    assert info["status"]["lockstep_jitter"] and info["status"]["sample_times"] is False
    # deterministic: the same seed, the same run, frame for frame in the truth
    for col in ("v_mps", "theta_rad", "tau_r_nm"):
        assert np.array_equal(rec.cols[col][: rec.n], rec2.cols[col][: rec2.n]), col
    # the timing alone, with the firmware as it was: the wobble is several times lockstep's
    assert before_std > 3 * lock_std
    # the fix: the wobble back to within 1.5 x lockstep's and the climb's figures with it
    assert after_std < 1.5 * lock_std, (after_std, lock_std)
    assert after["velocity_rmse_mps"] < 1.1 * lock["velocity_rmse_mps"]
    assert after["recovered"] and after["recovery_time_s"] < 2 * lock["recovery_time_s"]
