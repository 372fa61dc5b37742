"""Sensors: ideal values against independent geometry, quantization, determinism, noise statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bus.plant import Plant, PlantParams
from sim_bus.sensors import SensorParams, Sensors, pitch_from_vertical
from sim_bus.terrain import Terrain

IDEAL = SensorParams(enabled=False)
FIELDS = (
    "imu_pitch_rad",
    "imu_pitch_rate_rps",
    "imu_yaw_rate_rps",
    "imu_acc_x_mps2",
    "imu_acc_z_mps2",
    "enc_r_counts",
    "enc_l_counts",
    "enc_r_rad",
    "enc_l_rad",
    "wheel_vel_r_rps",
    "wheel_vel_l_rps",
)


def _moving_plant(slope_deg=0.0, psi=0.0):
    plant = Plant(PlantParams(), Terrain.from_segments([(0.0, slope_deg)]))
    plant.reset(v_mps=0.7, theta_rad=0.1, psi_rad=psi, theta_rate_rps=-0.4, yaw_rate_rps=0.8)
    plant.command_torque(1.5, -0.5)
    return plant


def _trajectory(sensors, plant, n=200):
    rows = []
    for _ in range(n):
        plant.advance(0.002)
        r = sensors.sample(plant)
        rows.append(tuple(getattr(r, f) for f in FIELDS))
    return rows


# -- ideal sensors ------------------------------------------------------------------------------------
def test_ideal_sensors_report_truth():
    plant = _moving_plant()
    sensors = Sensors(IDEAL)
    for _ in range(50):
        plant.advance(0.002)
        r = sensors.sample(plant)
        assert r is sensors.reading  # one preallocated object
        assert r.imu_pitch_rad == plant.theta_rad
        assert r.imu_pitch_rate_rps == plant.theta_rate_rps
        assert r.imu_yaw_rate_rps == plant.yaw_rate_rps
        assert r.wheel_vel_r_rps == plant.wheel_rate_rel_r_rps
        assert r.wheel_vel_l_rps == plant.wheel_rate_rel_l_rps
        assert r.t_s == plant.t_s


def test_accelerometer_at_rest_reads_gravity_in_body_frame():
    plant = Plant(PlantParams(friction_enabled=False, motor_lag_s=0.0), Terrain.from_segments([(0.0, 10.0)]))
    plant.reset()  # Eq. 3 pitch
    p = plant.params
    u = p.r_wheel_m * (p.m_body_kg + 2 * p.m_wheel_kg) * p.g_mps2 * math.sin(math.radians(10.0))
    plant.command_torque(u / 2, u / 2)
    plant.advance(1e-7)
    r = Sensors(IDEAL).sample(plant)
    assert r.imu_acc_x_mps2 == pytest.approx(-9.81 * math.sin(plant.theta_rad), abs=1e-9)
    assert r.imu_acc_z_mps2 == pytest.approx(9.81 * math.cos(plant.theta_rad), abs=1e-9)
    assert r.imu_pitch_rad == pytest.approx(math.radians(10.590), abs=1e-5)


@pytest.mark.parametrize("slope_deg, psi", [(0.0, 0.0), (10.0, 0.7), (-8.0, 2.5)])
def test_accelerometer_matches_finite_differences_of_imu_position(slope_deg, psi):
    """Specific force = second time-difference of the IMU's 3D position in the slope frame minus
    gravity, projected on the body's forward axis and body axis."""
    sp = SensorParams(enabled=False, imu_height_m=0.25)
    sensors = Sensors(sp)
    plant = _moving_plant(slope_deg, psi)
    alpha = math.radians(slope_deg)
    gravity = np.array([-math.sin(alpha), 0.0, -math.cos(alpha)]) * plant.params.g_mps2
    r_w = plant.params.r_wheel_m

    def frame(pl):
        ths = pl.theta_rad + alpha
        h_dir = np.array([math.cos(pl.psi_rad), math.sin(pl.psi_rad), 0.0])
        n = np.array([0.0, 0.0, 1.0])
        b = math.cos(ths) * n + math.sin(ths) * h_dir
        f = math.cos(ths) * h_dir - math.sin(ths) * n
        pos = np.array([pl.s_m, pl.y_m, r_w]) + sp.imu_height_m * b
        return pos, f, b

    dt = 1e-3
    dyn = 0.0
    for _ in range(3):
        plant.advance(0.05)
        p0, _, _ = frame(plant)
        plant.advance(dt)
        p1, f, b = frame(plant)
        reading = sensors.sample(plant)
        ax, az = reading.imu_acc_x_mps2, reading.imu_acc_z_mps2
        plant.advance(dt)
        p2, _, _ = frame(plant)
        sf = (p2 - 2 * p1 + p0) / dt**2 - gravity
        assert ax == pytest.approx(float(sf @ f), abs=2e-3)
        assert az == pytest.approx(float(sf @ b), abs=2e-3)
        dyn = max(dyn, float(np.linalg.norm((p2 - 2 * p1 + p0) / dt**2)))
    assert dyn > 0.5  # the IMU really accelerates: the case is not trivial


@pytest.mark.parametrize("slope_deg, psi", [(10.0, 0.0), (10.0, math.pi / 2), (10.0, math.pi), (-15.0, 2.0)])
def test_imu_pitch_is_angle_from_projected_vertical(slope_deg, psi):
    alpha = math.radians(slope_deg)
    ths = 0.3
    up = np.array([math.sin(alpha), 0.0, math.cos(alpha)])  # slope frame: x uphill, z normal
    h_dir = np.array([math.cos(psi), math.sin(psi), 0.0])
    n = np.array([0.0, 0.0, 1.0])
    b = math.cos(ths) * n + math.sin(ths) * h_dir
    # vertical projected on the pitch plane, angle to the body axis measured toward forward
    vp = (up @ h_dir) * h_dir + (up @ n) * n
    ang = math.atan2(b @ h_dir, b @ n) - math.atan2(vp @ h_dir, vp @ n)
    assert pitch_from_vertical(ths, alpha, psi) == pytest.approx(ang, abs=1e-12)
    if psi == 0.0:
        assert pitch_from_vertical(ths, alpha, psi) == pytest.approx(ths - alpha, abs=1e-15)
    plant = Plant(PlantParams(), Terrain.from_segments([(0.0, slope_deg)]))
    plant.reset(theta_rad=ths - alpha, psi_rad=psi)
    assert Sensors(IDEAL).sample(plant).imu_pitch_rad == pytest.approx(ang, abs=1e-12)


# -- encoders ---------------------------------------------------------------------------------------------
def test_encoders_are_floor_quantized():
    cpr = 4096
    sensors = Sensors(SensorParams(encoder_counts_per_rev=cpr))  # noisy sensors: encoders are exact
    plant = Plant()
    step = 2 * math.pi / cpr
    cases = {
        0.0: 0,
        0.4 * step: 0,
        1.001 * step: 1,
        2.7 * step: 2,
        -0.2 * step: -1,
        -0.999 * step: -1,
        -3.5 * step: -4,
        123.456: 80480,
        -77.7: -50653,
    }
    for phi, counts in cases.items():
        plant.phi_rel_r_rad = phi
        plant.phi_rel_l_rad = -phi
        r = sensors.sample(plant)
        assert isinstance(r.enc_r_counts, int) and isinstance(r.enc_l_counts, int)
        assert r.enc_r_counts == counts, phi
        assert r.enc_r_rad == r.enc_r_counts * step
        assert r.enc_r_rad <= phi + 1e-12 and phi - r.enc_r_rad < step
        assert r.enc_l_rad <= -phi + 1e-12 and -phi - r.enc_l_rad < step
    # driving: the counts follow the plant's relative wheel angles
    plant = _moving_plant()
    for _ in range(100):
        plant.advance(0.002)
        r = sensors.sample(plant)
        assert 0 <= plant.phi_rel_r_rad - r.enc_r_rad < 2 * math.pi / cpr
    assert r.enc_r_counts > 100


def test_encoder_stuck_hook_holds_the_count():
    plant = _moving_plant()
    sensors = Sensors(IDEAL)
    plant.advance(0.1)
    held = sensors.sample(plant).enc_r_counts
    sensors.encoder_stuck_r = True
    plant.advance(0.1)
    r = sensors.sample(plant)
    assert r.enc_r_counts == held and r.enc_l_counts != 0
    assert math.floor(plant.phi_rel_r_rad * 16384 / (2 * math.pi)) != held


def test_imu_bias_extra_hook():
    plant = Plant()
    sensors = Sensors(IDEAL)
    sensors.imu_bias_extra_rad = 0.05
    assert sensors.sample(plant).imu_pitch_rad == pytest.approx(plant.theta_rad + 0.05)


# -- randomness ---------------------------------------------------------------------------------------------
def test_same_seed_same_sequence_other_seed_differs():
    a = _trajectory(Sensors(SensorParams(), seed=42), _moving_plant())
    b = _trajectory(Sensors(SensorParams(), seed=42), _moving_plant())
    c = _trajectory(Sensors(SensorParams(), seed=43), _moving_plant())
    assert a == b
    assert a != c
    # the noise-free channels agree across seeds, the noisy ones differ sample by sample
    for ra, rc in zip(a, c):
        assert ra[5:9] == rc[5:9]
        assert ra[0] != rc[0] and ra[9] != rc[9]


def test_biases_have_the_configured_size_and_both_signs_occur():
    sp = SensorParams()
    signs = set()
    for seed in range(20):
        s = Sensors(sp, seed=seed)
        assert abs(s.pitch_bias_rad) == sp.imu_pitch_bias_rad
        assert abs(s.gyro_pitch_bias_rps) == sp.gyro_bias_rps
        assert abs(s.gyro_yaw_bias_rps) == sp.gyro_bias_rps
        signs.add(math.copysign(1, s.pitch_bias_rad))
    assert signs == {-1.0, 1.0}
    assert Sensors(IDEAL).pitch_bias_rad == 0.0


def test_noise_statistics_as_configured():
    """N samples at a fixed state: mean error = bias within 4 sigma/sqrt(N); sample std within
    4 x its standard error sigma/sqrt(2N) (~2.8 % at N = 10000)."""
    sp = SensorParams()
    sensors = Sensors(sp, seed=5)
    plant = _moving_plant()
    plant.advance(0.05)
    n = 10_000
    ideal = Sensors(IDEAL).sample(plant)
    truth = {f: getattr(ideal, f) for f in FIELDS}
    samples = {f: np.empty(n) for f in FIELDS}
    for k in range(n):
        r = sensors.sample(plant)
        for f in FIELDS:
            samples[f][k] = getattr(r, f)
    expect = {
        "imu_pitch_rad": (sensors.pitch_bias_rad, sp.imu_pitch_noise_rad),
        "imu_pitch_rate_rps": (sensors.gyro_pitch_bias_rps, sp.gyro_noise_rps),
        "imu_yaw_rate_rps": (sensors.gyro_yaw_bias_rps, sp.gyro_noise_rps),
        "imu_acc_x_mps2": (0.0, sp.acc_noise_mps2),
        "imu_acc_z_mps2": (0.0, sp.acc_noise_mps2),
        "wheel_vel_r_rps": (0.0, sp.wheel_vel_noise_rps),
        "wheel_vel_l_rps": (0.0, sp.wheel_vel_noise_rps),
    }
    for f, (bias, sigma) in expect.items():
        err = samples[f] - truth[f]
        assert abs(err.mean() - bias) < 4 * sigma / math.sqrt(n), f
        assert abs(err.std(ddof=1) / sigma - 1) < 4 / math.sqrt(2 * n), f
    # channels are independent of each other (|corr| ~ 1/sqrt(N))
    corr = np.corrcoef(samples["imu_pitch_rad"], samples["imu_pitch_rate_rps"])[0, 1]
    assert abs(corr) < 4 / math.sqrt(n)
    for f in ("enc_r_counts", "enc_l_counts"):
        assert np.all(samples[f] == truth[f])


# -- validation -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("imu_pitch_noise_rad", -0.1),
        ("gyro_bias_rps", float("nan")),
        ("acc_noise_mps2", "0.1"),
        ("encoder_counts_per_rev", 0),
        ("encoder_counts_per_rev", 100.5),
        ("imu_height_m", float("inf")),
        ("wheel_vel_noise_rps", -1e-3),
        ("enabled", 0),
    ],
)
def test_sensor_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"SensorParams\.{field}: must be"):
        SensorParams(**{field: value})
