"""The firmware with a serial IMU (``--imu witmotion`` / ``--imu bno08x-rvc``) against the simulator's
emulated sensor writing its bytes to a pseudo-terminal, over udp_multicast in lockstep: the proposed
controller on the climb and the standstill, against the twip CAN IMU in process (same seed).

Tolerances (docs/devices/serial-imu.md): WitMotion at 200 Hz carries angle and rate; a sample is
held for 2.5 ticks on average: within 10 % of the CAN IMU's figures (measured: 1-3 %). The BNO08x
in UART-RVC mode gives 100 Hz angles only; the rate is differenced (5 ms late, 0.0175 rad/s per
0.01 deg step): it does not hold the CAN IMU's figures (measured: velocity RMSE about twice,
recovery after the ramp entry about 13 s instead of 0.7 s on the climb); the test holds it to
balancing, not falling, and to the bounds below, which the docs give with the numbers."""

from __future__ import annotations

import pytest
from conftest import scenario_of

from sim_bus.scenarios import build
from tools import metrics
from tools.busrun import run_over_bus
from tools.inprocess import run as run_inprocess

pytestmark = [pytest.mark.bus, pytest.mark.slow]

#: (imu, scenario) -> {metric: allowed ratio to the CAN IMU's value}
BOUNDS = {
    "witmotion": {"velocity_rmse_mps": 1.10, "max_velocity_drop_mps": 1.10, "standstill_drift_m": 1.5},
    "bno08x-rvc": {"velocity_rmse_mps": 3.0, "max_velocity_drop_mps": 1.5, "standstill_drift_m": 20.0},
}


# make test: each profile on the first 12 s of the climb (the run-up and 5 s of the ramp); make
# test-all: the whole scenarios
@pytest.mark.parametrize(
    "scenario",
    [
        pytest.param("ramp-climb", marks=pytest.mark.full),
        pytest.param("ramp-standstill", marks=pytest.mark.full),
        pytest.param("ramp-climb:12", id="ramp-climb-12s"),
    ],
)
@pytest.mark.parametrize("imu", ["witmotion", "bno08x-rvc"])
def test_serial_imu_closed_loop(tmp_path, imu, scenario):
    sc = scenario_of(scenario)
    rec, info = run_over_bus(sc, "ndob-pitchref", bus="udp", imu=imu, out_dir=tmp_path)
    assert not info["errors"], info["errors"]
    st = info["status"]
    assert st["state"] == "BALANCING" and st["unknown_frames"] == 0, st
    ref = metrics.compute(run_inprocess(sc, "ndob-pitchref"), sc)
    got = metrics.compute(rec, sc)
    print(f"\n{scenario}: {imu} over udp vs the CAN IMU in process; missed feedback {st['missed_feedback']}")
    for k in ("velocity_rmse_mps", "max_velocity_drop_mps", "recovery_time_s", "standstill_drift_m", "fell"):
        print(f"  {k:24s} {got.get(k)!s:>10} {ref.get(k)!s:>10}")
    assert not got["fell"]
    for k, ratio in BOUNDS[imu].items():
        if ref.get(k) is not None:
            assert got[k] <= ratio * ref[k] + 1e-3, (k, got[k], ref[k])


@pytest.mark.full  # two closed-loop runs: make test-all (tests/test_serial_imu.py checks the mountings frame by frame)
def test_the_mounting_is_configuration_and_a_wrong_one_is_a_fault(tmp_path):
    """A sensor turned 90 deg about z (``--imu-mount y+,x-``: its y forward) on both sides balances
    as the default mounting does; the firmware told the default while the sensor is turned reads
    the body's roll as pitch and never holds the robot."""
    sc = build("ramp-climb")
    turned = ["--imu-mount", "y+,x-"]
    rec, info = run_over_bus(
        sc, "ndob-pitchref", bus="udp", imu="witmotion", out_dir=tmp_path / "ok", fw_args=turned, sim_args=turned
    )
    assert not info["errors"] and info["status"]["state"] == "BALANCING", info["errors"]
    got, ref = metrics.compute(rec, sc), metrics.compute(run_inprocess(sc, "ndob-pitchref"), sc)
    print(f"\nturned sensor, both sides told: RMSE {got['velocity_rmse_mps']} (CAN IMU {ref['velocity_rmse_mps']})")
    assert not got["fell"] and got["velocity_rmse_mps"] <= 1.10 * ref["velocity_rmse_mps"]
    try:
        rec, info = run_over_bus(
            sc, "ndob-pitchref", bus="udp", imu="witmotion", out_dir=tmp_path / "bad", sim_args=turned
        )
        bad = metrics.compute(rec, sc)
        st = info["status"]
    except Exception as e:  # noqa: BLE001 - a run that ends in FAULT may also fail the record checks
        print(f"turned sensor, firmware not told: the run failed: {e}")
        return
    print(f"turned sensor, firmware not told: {st['state']} ({st['fault']}), fell {bad['fell']}")
    assert st["state"] != "BALANCING" or bad["fell"]
