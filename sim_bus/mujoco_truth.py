"""The MuJoCo world's per-tick Python (``sim_bus.mujoco_world.MujocoWorld``) as functions of MuJoCo's data.

:func:`truth` turns MuJoCo's state (``qpos``, ``qvel``, ``qacc``, the contact list) into the plant's truth
attributes and each tyre's slip; :func:`friction_forces` writes the explicit friction of each MuJoCo step;
:func:`saturated` tests whether that friction can be held over an advance. Each is the arithmetic of the
Python it replaces (``MujocoWorld._update_outputs_py``, ``_slip``, ``_saturated`` and the friction loop
of ``advance``) operation for operation, so the compiled and the plain forms give the same floats (no
fast-math, the same libm; ``tests/test_mujoco_world.py`` holds whole runs to equality with the Python
path). Compiled by numba as the plant's kernel is (``sim_bus.kernel``: cached machine code, compiled when
this module is imported; plain Python where numba is missing or ``TWIP_JIT=0``).

The slot order of :func:`truth`'s output array is :data:`OUT_NAMES`. Never imports ``firmware_py`` or
``mujoco``.
"""

from __future__ import annotations

import math

from .kernel import JIT, _njit, _plain

__all__ = ["OUT_NAMES", "JIT", "truth", "friction_forces", "saturated"]

#: the slots of :func:`truth`'s output array, in order
OUT_NAMES = (
    "s_m",
    "alpha_rad",
    "psi_rad",
    "theta_rad",
    "v_mps",
    "theta_rate_rps",
    "yaw_rate_rps",
    "y_m",
    "phi_rel_r_rad",
    "phi_rel_l_rad",
    "wheel_rate_rel_r_rps",
    "wheel_rate_rel_l_rps",
    "slip_r_mps",
    "slip_l_mps",
    "xdd_mps2",
    "thetadd_rps2",
    "psidd_rps2",
    "hx0",
    "hx1",
    "hx2",
)
N_OUT = len(OUT_NAMES)
_TWO_PI = 2.0 * math.pi

_SIG = (
    "void(float64[::1], float64[::1], float64[::1], float64[::1], int32[:, :], float64[:, :], int64, "
    "float64[::1], float64[::1], float64[::1], float64[::1], float64, "
    "float64, float64, float64, float64, float64, float64, "
    "int64, int64, int64, int64, int64, int64)"
)


def _compile_as(sig):
    return (lambda f: _njit(sig, cache=True)(f)) if JIT else _plain


@_compile_as(_SIG)
def truth(
    out,
    qp,
    qv,
    qa,
    cgeom,
    cframe,
    ncon,
    xl,
    sl,
    edges,
    slopes,
    width,
    r,
    hd,
    alpha_prev,
    psi_prev,
    theta_prev,
    y0,
    qr,
    ql,
    dof_r,
    dof_l,
    gid_r,
    gid_l,
):
    """Fill ``out`` (:data:`OUT_NAMES`) from MuJoCo's state. ``qp``, ``qv``, ``qa``: qpos, qvel, qacc;
    ``cgeom``, ``cframe``: the contact list's geom pairs and frames, its first ``ncon`` entries; ``xl``,
    ``sl``: the profile's X(s) table; ``edges``, ``slopes``, ``width``: the terrain (``sim_bus.kernel``);
    ``r``, ``hd``: wheel radius and half track; ``alpha_prev``, ``psi_prev``, ``theta_prev``: the truth of
    the last call (the slope look-up's start, the angles' continuity); ``y0``: world Y at the reset; the
    indices of the hinges' qpos and dofs and of the tyre geoms."""
    px = qp[0]
    py = qp[1]
    qw = qp[3]
    qx = qp[4]
    qy = qp[5]
    qz = qp[6]
    bx0, bx1, bx2 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz), 2.0 * (qx * qz - qw * qy)
    by0, by1, by2 = 2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz + qw * qx)
    bz0, bz1, bz2 = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    # profile position under the axle (bisection on the X(s) table, as _Profile.s_of)
    x = px + r * math.sin(alpha_prev)
    n = len(xl)
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < xl[mid]:
            hi = mid
        else:
            lo = mid + 1
    j = lo - 1
    if j < 0:
        s = sl[0]
    elif j >= n - 1:
        s = sl[n - 1]
    else:
        s = (sl[j + 1] - sl[j]) / (xl[j + 1] - xl[j]) * (x - xl[j]) + sl[j]
    # the slope at s (Terrain.slope_rad; sim_bus.kernel.slope_lookup's arithmetic)
    ne = len(edges)
    lo = 0
    hi = ne
    while lo < hi:
        mid = (lo + hi) // 2
        if s < edges[mid]:
            hi = mid
        else:
            lo = mid + 1
    i = lo
    if i % 2 == 0:
        a = slopes[i // 2]
    else:
        k = (i + 1) // 2
        a0 = slopes[k - 1]
        da = slopes[k] - a0
        t = (s - edges[i - 1]) / width
        a = a0 + da * 0.5 * (1.0 - math.cos(math.pi * t))
    sa, ca = math.sin(a), math.cos(a)
    kk = -by0 * sa + by2 * ca
    hy0, hy1, hy2 = by0 + kk * sa, by1, by2 - kk * ca
    nh = math.sqrt(hy0 * hy0 + hy1 * hy1 + hy2 * hy2)
    if nh == 0.0:
        nh = 1.0
    hy0, hy1, hy2 = hy0 / nh, hy1 / nh, hy2 / nh
    hx0, hx1, hx2 = hy1 * ca, -hy2 * sa - hy0 * ca, hy1 * sa
    psi = math.atan2(hx1, hx0 * ca + hx2 * sa)
    d = psi_prev - psi
    if d > math.pi or d < -math.pi:
        psi += _TWO_PI * round(d / _TWO_PI)
    ths = math.atan2(bz0 * hx0 + bz1 * hx1 + bz2 * hx2, -bz0 * sa + bz2 * ca)
    d = theta_prev + a - ths
    if d > math.pi or d < -math.pi:
        ths += _TWO_PI * round(d / _TWO_PI)
    wlx, wly, wlz = qv[3], qv[4], qv[5]
    w0 = bx0 * wlx + by0 * wly + bz0 * wlz
    w1 = bx1 * wlx + by1 * wly + bz1 * wlz
    w2 = bx2 * wlx + by2 * wly + bz2 * wlz
    vx, vy, vz = qv[0], qv[1], qv[2]
    wr = qv[dof_r]
    wl = qv[dof_l]
    # slip (MujocoWorld._slip): each tyre's material point at its contact, along the heading in the
    # contact's tangent plane; the last contact MuJoCo lists for a tyre
    slip_r = 0.0
    slip_l = 0.0
    for c in range(ncon):
        g1 = cgeom[c, 0]
        g2 = cgeom[c, 1]
        if g1 == gid_r or g2 == gid_r:
            side, sd, rate = 0, -hd, wr
        elif g1 == gid_l or g2 == gid_l:
            side, sd, rate = 1, hd, wl
        else:
            continue
        if g1 == gid_r or g1 == gid_l:
            n0, n1, n2 = -cframe[c, 0], -cframe[c, 1], -cframe[c, 2]
        else:
            n0, n1, n2 = cframe[c, 0], cframe[c, 1], cframe[c, 2]
        o0, o1, o2 = sd * by0, sd * by1, sd * by2
        ww0, ww1, ww2 = w0 + rate * by0, w1 + rate * by1, w2 + rate * by2
        q0, q1, q2 = -r * n0, -r * n1, -r * n2
        c0 = vx + w1 * o2 - w2 * o1 + ww1 * q2 - ww2 * q1
        c1 = vy + w2 * o0 - w0 * o2 + ww2 * q0 - ww0 * q2
        c2 = vz + w0 * o1 - w1 * o0 + ww0 * q1 - ww1 * q0
        cn = c0 * n0 + c1 * n1 + c2 * n2
        sl_ = (c0 - cn * n0) * hx0 + (c1 - cn * n1) * hx1 + (c2 - cn * n2) * hx2
        if side == 0:
            slip_r = sl_
        else:
            slip_l = sl_
    a3, a4, a5 = qa[3], qa[4], qa[5]
    al0 = bx0 * a3 + by0 * a4 + bz0 * a5
    al1 = bx1 * a3 + by1 * a4 + bz1 * a5
    al2 = bx2 * a3 + by2 * a4 + bz2 * a5
    out[0] = s
    out[1] = a
    out[2] = psi
    out[3] = ths - a
    out[4] = vx * hx0 + vy * hx1 + vz * hx2
    out[5] = w0 * hy0 + w1 * hy1 + w2 * hy2
    out[6] = -w0 * sa + w2 * ca
    out[7] = py - y0
    out[8] = qp[qr]
    out[9] = qp[ql]
    out[10] = wr
    out[11] = wl
    out[12] = slip_r
    out[13] = slip_l
    out[14] = qa[0] * hx0 + qa[1] * hx1 + qa[2] * hx2
    out[15] = al0 * hy0 + al1 * hy1 + al2 * hy2
    out[16] = -al0 * sa + al2 * ca
    out[17] = hx0
    out[18] = hx1
    out[19] = hx2


_SIG_F = (
    "void(float64[::1], float64[::1], float64[:, :], int64, int64, float64, float64, float64, "
    "float64, float64, float64, float64, float64, float64)"
)
_SIG_S = "boolean(float64, float64, float64, float64, float64, float64, float64, float64, float64, float64, float64)"


@_compile_as(_SIG_F)
def friction_forces(qv, qfa, xf, dr, dl, hx0, hx1, hx2, nr, nl, dq, tc, ie, iv):
    """Write the explicit friction for the next MuJoCo step (``MujocoWorld.advance``): axle Coulomb
    ``-Tc tanh(w/eps)`` into ``qfa`` (the axles' qfrc_applied) and rolling resistance ``-Crr N tanh(v/eps_v)``
    along the heading ``hx`` into ``xf`` (the wheels' xfrc_applied forces), from ``qv`` (qvel) now."""
    v = qv[0] * hx0 + qv[1] * hx1 + qv[2] * hx2
    fr = -nr * math.tanh((v + dq) * iv)
    fl = -nl * math.tanh((v - dq) * iv)
    qfa[0] = -tc * math.tanh(qv[dr] * ie)
    qfa[1] = -tc * math.tanh(qv[dl] * ie)
    xf[0, 0] = fr * hx0
    xf[0, 1] = fr * hx1
    xf[0, 2] = fr * hx2
    xf[1, 0] = fl * hx0
    xf[1, 1] = fl * hx1
    xf[1, 2] = fl * hx2


@_compile_as(_SIG_S)
def saturated(x, wr, wl, ar, al, v, xdd, ie, iv, dq, dt_s):
    """``MujocoWorld._saturated``: whether every friction tanh's argument is beyond ``x`` now (wheel rates
    ``wr``, ``wl``, speed ``v``) and, extrapolated over ``dt_s`` with the accelerations ``ar``, ``al``, ``xdd``,
    at the advance's end, on the same side."""
    ur, ul = wr * ie, wl * ie
    er, el = ur + ar * ie * dt_s, ul + al * ie * dt_s
    if not ((ur >= x and er >= x) or (ur <= -x and er <= -x)):
        return False
    if not ((ul >= x and el >= x) or (ul <= -x and el <= -x)):
        return False
    dv = xdd * dt_s
    u, e = (v + dq) * iv, (v + dv + dq) * iv
    if not ((u >= x and e >= x) or (u <= -x and e <= -x)):
        return False
    u, e = (v - dq) * iv, (v + dv - dq) * iv
    if not ((u >= x and e >= x) or (u <= -x and e <= -x)):
        return False
    return True
