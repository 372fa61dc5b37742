"""Simulated sensors: a CAN IMU (own attitude fusion + gyros + accelerometer) and the motor drivers'
wheel encoders and velocity estimates, sampled from the plant's truth.

Randomness comes only from ``numpy.random.default_rng(seed)``: the biases are drawn first, once,
then Gaussian noise in a fixed order per sample, so a seed fixes the whole sequence.

Bias model: each of the three biases (IMU pitch, pitch gyro, yaw gyro) has the configured
magnitude and a random sign drawn once per ``Sensors`` (so the size of the bias a scenario sees is
the configured one; only its direction depends on the seed). The drawn values are readable as
``pitch_bias_rad``, ``gyro_pitch_bias_rps``, ``gyro_yaw_bias_rps``.

Signals (SI units, body frame: x forward, z along the body axis, up):

- ``imu_pitch_rad``: the pitch of the body from the gravity vertical, as an IMU's own fusion
  reports it (+ = top forward) + bias + noise: the angle, about the axle, from the vertical
  projected on the body's pitch plane to the body axis, ``ths - atan2(sin alpha cos psi, cos alpha)``.
  On flat ground and when heading along the fall line (psi = 0) this is exactly the plant's
  ``theta``; heading across a slope it differs from the plant's ``theta = ths - alpha`` label
  (at psi = pi/2 it is ``ths``), as a real IMU would. Continuous (no wrap) for a fallen robot.
- ``imu_pitch_rate_rps``: body pitch rate ``theta'`` + bias + noise; ``imu_yaw_rate_rps``: yaw rate
  about the slope normal ``psi'`` + bias + noise.
- ``imu_acc_x_mps2``, ``imu_acc_z_mps2``: specific force (acceleration minus gravity) at the IMU,
  ``imu_height_m`` above the axle on the body axis, from the plant's last accelerations (at rest
  upright: x = 0, z = +g).
- ``enc_r/l_counts``: floor of the relative wheel angle (wheel vs body, + = forward) in counts;
  ``enc_r/l_rad`` = counts * 2 pi / cpr. ``wheel_vel_r/l_rps``: the drive's own velocity estimate,
  true relative wheel rate + noise.

``enabled=False`` gives ideal sensors (no bias, no noise); the encoders are still quantized.
Fault hooks: ``imu_bias_extra_rad`` (added to the pitch), ``encoder_stuck_r`` / ``encoder_stuck_l``
(the count holds its last value).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["SensorParams", "SensorReading", "Sensors", "pitch_from_vertical"]

_TWO_PI = 2.0 * math.pi
_NOISE_BLOCK = 4096  # normals drawn per refill (one numpy call per ~585 samples)


@dataclass(frozen=True)
class SensorParams:
    """Sensor error model."""

    imu_pitch_noise_rad: float = 0.002  # std of the IMU pitch output noise [rad]
    imu_pitch_bias_rad: float = 0.003  # magnitude of the IMU pitch bias, random sign [rad]
    gyro_noise_rps: float = 0.005  # std of each gyro's noise [rad/s]
    gyro_bias_rps: float = 0.002  # magnitude of each gyro's bias (pitch, yaw), random sign [rad/s]
    acc_noise_mps2: float = 0.05  # std of each accelerometer axis' noise [m/s^2]
    imu_height_m: float = 0.10  # IMU above the axle along the body axis [m]
    encoder_counts_per_rev: int = 16384  # encoder resolution [counts/rev]
    wheel_vel_noise_rps: float = 0.01  # std of the drive's wheel velocity estimate noise [rad/s]
    enabled: bool = True  # False: ideal sensors (encoders still quantized)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "enabled":
                if not isinstance(v, bool):
                    raise ValueError(f"SensorParams.enabled: must be True or False, got {v!r}")
            elif f.name == "encoder_counts_per_rev":
                if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1 << 24:
                    raise ValueError(f"SensorParams.encoder_counts_per_rev: must be an int in [1, 2^24], got {v!r}")
            elif f.name == "imu_height_m":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > 2.0:
                    raise ValueError(f"SensorParams.imu_height_m: must be a finite number within +-2 m, got {v!r}")
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise ValueError(f"SensorParams.{f.name}: must be a finite number >= 0, got {v!r}")


class SensorReading:
    """One sample of every sensor (preallocated by ``Sensors``, overwritten on each ``sample``)."""

    __slots__ = (
        "t_s",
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

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0 if name.endswith("_counts") else 0.0)

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__)
        return f"SensorReading({body})"


def pitch_from_vertical(ths: float, alpha: float, psi: float) -> float:
    """Pitch of the body from the gravity vertical (+ = top forward), about the axle, for pitch
    ``ths`` from the slope normal, slope ``alpha`` and heading ``psi`` [rad].

    The vertical projected on the pitch plane (heading, normal) leans toward the heading by
    ``atan2(sin alpha cos psi, cos alpha)`` from the normal; the body axis leans by ``ths``.
    """
    return ths - math.atan2(math.sin(alpha) * math.cos(psi), math.cos(alpha))


class Sensors:
    """Samples a ``Plant`` into one reused ``SensorReading``."""

    __slots__ = (
        "params",
        "reading",
        "_rng",
        "_buf",
        "_i",
        "pitch_bias_rad",
        "gyro_pitch_bias_rps",
        "gyro_yaw_bias_rps",
        "imu_bias_extra_rad",
        "encoder_stuck_r",
        "encoder_stuck_l",
        "_cpr_per_rad",
        "_rad_per_count",
    )

    def __init__(self, params: SensorParams = SensorParams(), seed: int = 0) -> None:
        if not isinstance(params, SensorParams):
            raise TypeError(f"Sensors.params: must be a SensorParams, got {type(params).__name__}")
        self.params = params
        self.reading = SensorReading()
        self._rng = np.random.default_rng(seed)
        signs = self._rng.choice((-1.0, 1.0), size=3)
        on = params.enabled
        self.pitch_bias_rad = float(signs[0]) * params.imu_pitch_bias_rad if on else 0.0
        self.gyro_pitch_bias_rps = float(signs[1]) * params.gyro_bias_rps if on else 0.0
        self.gyro_yaw_bias_rps = float(signs[2]) * params.gyro_bias_rps if on else 0.0
        self._buf: list = []
        self._i = 0
        self.imu_bias_extra_rad = 0.0
        self.encoder_stuck_r = False
        self.encoder_stuck_l = False
        cpr = params.encoder_counts_per_rev
        self._cpr_per_rad = cpr / _TWO_PI
        self._rad_per_count = _TWO_PI / cpr

    def _normal(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]

    def sample(self, plant) -> SensorReading:
        """Fill and return the one ``SensorReading`` from the plant's current truth."""
        p = self.params
        out = self.reading
        th = plant.theta_rad
        a = plant.alpha_rad
        ps = plant.psi_rad
        ths = th + a
        w = plant.theta_rate_rps
        q = plant.yaw_rate_rps
        # specific force at the IMU (see module doc); accelerations of the quasi-static model, the
        # axle's along the heading (sim_bus.plant.Plant.axle_xdd_mps2: on a slope blend it is not xdd)
        h = p.imu_height_m
        xdd, thdd = plant.axle_xdd_mps2, plant.thetadd_rps2
        s, c = math.sin(ths), math.cos(ths)
        sa, ca, cp = math.sin(a), math.cos(a), math.cos(ps)
        g = plant.params.g_mps2
        acc_x = xdd * c + h * (thdd - s * c * q * q) + g * (sa * cp * c - ca * s)
        acc_z = xdd * s - h * (w * w + s * s * q * q) + g * (sa * cp * s + ca * c)
        pitch = th if sa == 0.0 else ths - math.atan2(sa * cp, ca)
        if p.enabled:
            i = self._i
            buf = self._buf
            if i + 7 <= len(buf):  # the seven draws from the block at once (the same numbers as seven calls)
                n0, n1, n2, n3, n4, n5, n6 = buf[i : i + 7]
                self._i = i + 7
            else:
                n = self._normal
                n0, n1, n2, n3, n4, n5, n6 = n(), n(), n(), n(), n(), n(), n()
            pitch += self.pitch_bias_rad + p.imu_pitch_noise_rad * n0
            w += self.gyro_pitch_bias_rps + p.gyro_noise_rps * n1
            q += self.gyro_yaw_bias_rps + p.gyro_noise_rps * n2
            acc_x += p.acc_noise_mps2 * n3
            acc_z += p.acc_noise_mps2 * n4
            vr = plant.wheel_rate_rel_r_rps + p.wheel_vel_noise_rps * n5
            vl = plant.wheel_rate_rel_l_rps + p.wheel_vel_noise_rps * n6
        else:
            vr = plant.wheel_rate_rel_r_rps
            vl = plant.wheel_rate_rel_l_rps
        out.t_s = plant.t_s
        out.imu_pitch_rad = pitch + self.imu_bias_extra_rad
        out.imu_pitch_rate_rps = w
        out.imu_yaw_rate_rps = q
        out.imu_acc_x_mps2 = acc_x
        out.imu_acc_z_mps2 = acc_z
        if not self.encoder_stuck_r:
            out.enc_r_counts = math.floor(plant.phi_rel_r_rad * self._cpr_per_rad)
            out.enc_r_rad = out.enc_r_counts * self._rad_per_count
        if not self.encoder_stuck_l:
            out.enc_l_counts = math.floor(plant.phi_rel_l_rad * self._cpr_per_rad)
            out.enc_l_rad = out.enc_l_counts * self._rad_per_count
        out.wheel_vel_r_rps = vr
        out.wheel_vel_l_rps = vl
        return out
