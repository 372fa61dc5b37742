"""Offline gain design: LQR on the flat-ground linearisation, mapped to the nominal PID gains.

The firmware never imports this (numpy, design-time only). States [x, x', theta, theta'], input
u = T_R + T_L; u = -K x maps to ki_vel = -K[0], kp_vel = -K[1], kp_pitch = -K[2],
kd_pitch = -K[3] (the velocity integrator is the position state).
"""

from __future__ import annotations

import numpy as np

from firmware_py.params import RobotParams


def linearise(p: RobotParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A, B of the upright flat-ground model: x'' = a1 theta + b1 u, theta'' = a2 theta + b2 u."""
    p = p or RobotParams()
    mB, mw, l, r, g = p.m_body_kg, p.m_wheel_kg, p.l_com_m, p.r_wheel_m, p.g_mps2
    m11 = mB + 2 * mw + 2 * p.j_wheel_kgm2 / r**2
    m12 = mB * l
    m22 = mB * l * l + p.i2_kgm2
    Minv = np.linalg.inv(np.array([[m11, m12], [m12, m22]]))
    # M q'' = B u - G, G linearised: [0, -mB g l theta]
    acc_theta = Minv @ np.array([0.0, mB * g * l])
    acc_u = Minv @ np.array([1.0 / r, -1.0])
    A = np.array([[0, 1, 0, 0], [0, 0, acc_theta[0], 0], [0, 0, 0, 1], [0, 0, acc_theta[1], 0]], float)
    B = np.array([[0.0], [acc_u[0]], [0.0], [acc_u[1]]])
    return A, B


def care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution of the continuous algebraic Riccati equation (Hamiltonian method)."""
    n = A.shape[0]
    Ri = np.linalg.inv(R)
    H = np.block([[A, -B @ Ri @ B.T], [-Q, -A.T]])
    w, V = np.linalg.eig(H)
    stable = V[:, w.real < 0]
    X = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    return 0.5 * (X + X.T)


def lqr(q_diag=(10.0, 1.0, 100.0, 1.0), r_weight: float = 1.0, p: RobotParams | None = None):
    """K (u = -K x) and the closed-loop poles."""
    A, B = linearise(p)
    Q = np.diag(q_diag)
    R = np.array([[r_weight]])
    X = care(A, B, Q, R)
    K = np.linalg.inv(R) @ B.T @ X
    poles = np.linalg.eigvals(A - B @ K)
    return K.ravel(), poles


def pid_gains(K) -> dict:
    return {
        "ki_vel_nm_per_m": -K[0],
        "kp_vel_nms_per_m": -K[1],
        "kp_pitch_nm_per_rad": -K[2],
        "kd_pitch_nms_per_rad": -K[3],
    }
