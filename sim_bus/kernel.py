"""The plant's equations of motion and its RK4 substeps, as functions of plain floats.

This is the one place the simulator's numerics live (:class:`sim_bus.plant.Plant` holds the state,
the checks and the derived truth; ``dynamics_terms`` in ``plant.py`` is the readable M, c, G form
the tests derive and compare against). The functions use only float arithmetic and ``math``, so the
same source runs two ways:

- compiled by numba (``njit``, machine code cached next to this file), the default when numba
  imports: ``Plant.advance`` over a 2 ms control period of the 10 deg climb (four RK4 substeps at
  2 kHz) takes about 4 us, call included, against 28 to 44 us as plain Python (``twip bench``
  prints both);
- as plain Python, when numba is missing or ``TWIP_JIT=0`` is set (for a debugger or profiler),
  or for one plant with ``Plant(jit=False)`` (:func:`plain`).

Both give the same floats: no fast-math, the operations in the same order, and the same libm for
sin, cos and tanh; ``tests/test_plant_kernel.py`` holds them to equality. Where this directory is
not writable, numba keeps its cache in its user-wide cache directory (or ``NUMBA_CACHE_DIR``).

Arguments (see :func:`pack_constants`): ``k`` is the tuple of model constants in
:data:`K_NAMES` order, ``edges``/``slopes``/``width`` the terrain's blend-zone edges [m], segment slopes
[rad] and blend width [m] (arrays for the compiled form, tuples or arrays for Python).
"""

from __future__ import annotations

import math
import os
import sys
import warnings

__all__ = [
    "JIT",
    "JIT_STATUS",
    "K_NAMES",
    "plain",
    "pack_constants",
    "slope_lookup",
    "blend_slope",
    "accelerations",
    "accelerations_at",
    "rk4_substeps",
]

#: names of the entries of the constants tuple ``k``, in order
K_NAMES = (
    "m11",
    "m22",
    "dd",
    "m33_0",
    "mlc",
    "mglc",
    "mtg",
    "inv_r",
    "hd",
    "hd_r",
    "friction",
    "bv",
    "tc",
    "inv_ec",
    "inv_ev",
    "n_r0",
    "n_l0",
    "beta",
)


def _plain(*args, **_kwargs):
    """Stand-in for ``numba.njit``: returns the function unchanged."""
    if args and callable(args[0]):
        return args[0]
    return lambda f: f


def numba_cache_dir(source_dir: str, access=os.access) -> str | None:
    """Where numba should keep this module's machine code, when not beside the source.

    numba caches in ``__pycache__`` next to the source file; where that is not writable (a
    read-only root file system on a robot, a checkout shared read-only into a VM) and the file is
    not in site-packages, it finds no cache location and ``cache=True`` fails at import. Then the
    cache goes to ``$XDG_CACHE_HOME/twip/numba`` (``~/.cache``), else to the temporary directory.
    None: the default place is writable, or ``NUMBA_CACHE_DIR`` is already set.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    pyc = os.path.join(source_dir, "__pycache__")
    if access(pyc if os.path.isdir(pyc) else source_dir, os.W_OK):
        return None
    import tempfile

    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for base in (home, tempfile.gettempdir()):
        d = os.path.join(base, "twip", "numba")
        try:
            os.makedirs(d, exist_ok=True)
        except OSError:
            continue
        if access(d, os.W_OK):
            return d
    return None


def _load_njit():
    if globals().get("_PLAIN_COPY"):  # set by plain() before it runs this file
        return _plain, False, "off (the plain-Python copy)"
    flag = os.environ.get("TWIP_JIT", "1").strip().lower()
    if flag in ("0", "no", "false", "off"):
        return _plain, False, "off (TWIP_JIT=0)"
    cache_dir = numba_cache_dir(os.path.dirname(os.path.abspath(__file__)))
    if cache_dir is not None:
        os.environ["NUMBA_CACHE_DIR"] = cache_dir  # read by numba when it is first imported
    try:
        from numba import njit
    except Exception as exc:  # noqa: BLE001 - numba missing or broken (e.g. no wheel for this platform)
        warnings.warn(
            f"sim_bus.kernel: numba unavailable ({exc}); the plant runs as plain Python, about 7 to 10 times slower",
            RuntimeWarning,
            stacklevel=3,
        )
        return _plain, False, f"off (numba unavailable: {exc})"
    import numba

    return njit, True, f"numba {numba.__version__}"


#: True when the functions below are compiled; JIT_STATUS says why or why not
_njit, JIT, JIT_STATUS = _load_njit()


def _jit(signature: str):
    """Compile with this one signature when this module is imported (so no run ever pauses to
    compile; the machine code comes from numba's cache after the first time)."""
    return _njit(signature, cache=True) if JIT else _plain


_K = f"UniTuple(float64, {len(K_NAMES)})"
_F2, _F4, _F5 = (f"UniTuple(float64, {n})" for n in (2, 4, 5))
_REGION = "UniTuple(float64, 6)"
_STATE = "UniTuple(float64, 12)"
_ARR = "float64[::1]"
_plain_copy = None


def plain():
    """This module with nothing compiled: the same source run again as plain Python, once (this
    module itself when it is not compiled). Its functions call each other, not the compiled ones."""
    global _plain_copy
    if not JIT:
        return sys.modules[__name__]
    if _plain_copy is None:
        import importlib.util

        spec = importlib.util.spec_from_file_location(__name__ + "_plain", __file__)
        mod = importlib.util.module_from_spec(spec)
        mod._PLAIN_COPY = True
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        _plain_copy = mod
    return _plain_copy


def pack_constants(
    *, m11, m22, dd, m33_0, mlc, mglc, mtg, inv_r, hd, hd_r, friction, bv, tc, inv_ec, inv_ev, n_r0, n_l0, beta
) -> tuple:
    """The constants tuple ``k`` in :data:`K_NAMES` order, all floats (one compiled signature)."""
    v = locals()
    return tuple(float(v[name]) for name in K_NAMES)


@_jit(f"{_F2}(float64, float64, float64, float64)")
def blend_slope(a0, a1, width, x):
    """(slope [rad], d slope/ds [rad/m]) at ``x`` [m] into a cosine blend of ``width`` [m] from a0 to a1."""
    da = a1 - a0
    t = x / width
    return a0 + da * 0.5 * (1.0 - math.cos(math.pi * t)), da * 0.5 * math.pi * math.sin(math.pi * t) / width


@_jit(f"{_F4}({_ARR}, {_ARR}, float64, float64)")
def slope_lookup(edges, slopes, width, s):
    """(slope [rad], d slope/ds [rad/m], lo, hi) at ``s`` [m].

    ``[lo, hi)`` is the constant-slope region holding ``s``, where the slope is the same
    everywhere; inside a blend zone ``lo = hi = nan``. ``edges`` alternate blend start and end
    (``Terrain._edges``); the region is found as ``bisect.bisect_right`` would.
    """
    n = len(edges)
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if s < edges[mid]:
            hi = mid
        else:
            lo = mid + 1
    i = lo
    if i % 2 == 0:
        return (slopes[i // 2], 0.0, edges[i - 1] if i > 0 else -math.inf, edges[i] if i < n else math.inf)
    k = (i + 1) // 2
    a, da = blend_slope(slopes[k - 1], slopes[k], width, s - edges[i - 1])
    return a, da, math.nan, math.nan


@_jit(f"{_F5}({_K}, {', '.join(['float64'] * 11)})")
def accelerations(k, th, ps, v, w, q, u_r, u_l, a, sa, ca, da):
    """(x'' [m/s^2], theta'' [rad/s^2], psi'' [rad/s^2], cos psi, sin psi) at a state.

    ``th`` pitch from vertical, ``ps`` heading [rad]; ``v, w, q`` = x', theta', psi'; ``u_r, u_l``
    wheel torques [N m]; ``a, sa, ca, da`` the local slope [rad], its sine, cosine and d/ds [rad/m].
    """
    (m11, m22, dd, m33_0, mlc, mglc, mtg, inv_r, hd, hd_r, fric, bv, tc, inv_ec, inv_ev, n_r0, n_l0, beta) = k
    cps = math.cos(ps)
    sps = math.sin(ps)
    phi = th + a + beta
    sb = math.sin(phi)
    cb = math.cos(phi)
    if fric > 0.0:
        ths_d = w + da * v * cps
        v_r = v + hd * q
        v_l = v - hd * q
        w_r = v_r * inv_r - ths_d
        w_l = v_l * inv_r - ths_d
        qr = u_r - bv * w_r - tc * math.tanh(w_r * inv_ec)
        ql = u_l - bv * w_l - tc * math.tanh(w_l * inv_ec)
        f_r = ca * n_r0 * math.tanh(v_r * inv_ev)
        f_l = ca * n_l0 * math.tanh(v_l * inv_ev)
        q1 = (qr + ql) * inv_r - f_r - f_l
        q3 = hd_r * (qr - ql) + hd * (f_l - f_r)
    else:
        qr = u_r
        ql = u_l
        q1 = (qr + ql) * inv_r
        q3 = hd_r * (qr - ql)
    mlsb = mlc * sb
    dsc = dd * sb * cb
    rhs1 = q1 + mlsb * (w * w + q * q) - mtg * sa * cps
    rhs2 = -(qr + ql) - dsc * q * q + mglc * (ca * sb - sa * cps * cb)
    rhs3 = q3 - mlsb * v * q + 2.0 * dsc * w * q + mglc * sa * sps * sb
    m12 = mlc * cb
    det = m11 * m22 - m12 * m12
    return ((m22 * rhs1 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det, rhs3 / (m33_0 - dd * sb * sb), cps, sps)


@_jit(f"{_F5}({_K}, {_ARR}, {_ARR}, {', '.join(['float64'] * 9)})")
def accelerations_at(k, edges, slopes, width, th, ps, s, v, w, q, u_r, u_l):
    """(slope [rad], d slope/ds [rad/m], x'', theta'', psi'') at profile position ``s`` [m]."""
    a, da, _, _ = slope_lookup(edges, slopes, width, s)
    xdd, thdd, psdd, _, _ = accelerations(k, th, ps, v, w, q, u_r, u_l, a, math.sin(a), math.cos(a), da)
    return a, da, xdd, thdd, psdd


@_jit(f"{_REGION}({_ARR}, {_ARR}, float64, float64, {_REGION})")
def _slope_cached(edges, slopes, width, s, region):
    """``region`` = (lo, hi, a, sa, ca, da) of the last look-up; the same tuple while ``s`` stays in
    its constant-slope region, else a fresh look-up (sine and cosine computed once per region)."""
    if region[0] <= s < region[1]:
        return region
    a, da, lo, hi = slope_lookup(edges, slopes, width, s)
    return lo, hi, a, math.sin(a), math.cos(a), da


@_jit(f"{_STATE}({_K}, {_ARR}, {_ARR}, float64, {_STATE}, int64, {', '.join(['float64'] * 5)})")
def rk4_substeps(k, edges, slopes, width, state, n, h, cmd_r, cmd_l, lag_e, lag_mean):
    """``n`` RK4 substeps of ``h`` [s]; ``state`` and the result are
    ``(x, theta, psi, s, y, roll_r, roll_l, v, theta', psi', tau_r, tau_l)``.

    ``cmd_r, cmd_l`` are the saturated commanded torques [N m]; the applied torques ``tau_*`` follow
    them with the first-order lag ``tau <- cmd + (tau - cmd) lag_e`` per substep, and a substep's
    generalized force uses their exact mean over it, ``cmd + (tau - cmd) lag_mean``.
    """
    x, th, ps, sp, yp, rr, rl, v, w, q, tr, tl = state
    inv_r = k[7]
    hd = k[8]
    h2 = 0.5 * h
    h6 = h / 6.0
    reg = (math.nan, math.nan, 0.0, 0.0, 1.0, 0.0)
    for _ in range(n):
        ur = cmd_r + (tr - cmd_r) * lag_mean
        ul = cmd_l + (tl - cmd_l) * lag_mean
        reg = _slope_cached(edges, slopes, width, sp, reg)
        a1, b1, g1, c1, s1 = accelerations(k, th, ps, v, w, q, ur, ul, reg[2], reg[3], reg[4], reg[5])
        v2 = v + h2 * a1
        w2 = w + h2 * b1
        q2 = q + h2 * g1
        reg = _slope_cached(edges, slopes, width, sp + h2 * v * c1, reg)
        a2, b2, g2, c2, s2 = accelerations(
            k, th + h2 * w, ps + h2 * q, v2, w2, q2, ur, ul, reg[2], reg[3], reg[4], reg[5]
        )
        v3 = v + h2 * a2
        w3 = w + h2 * b2
        q3 = q + h2 * g2
        reg = _slope_cached(edges, slopes, width, sp + h2 * v2 * c2, reg)
        a3, b3, g3, c3, s3 = accelerations(
            k, th + h2 * w2, ps + h2 * q2, v3, w3, q3, ur, ul, reg[2], reg[3], reg[4], reg[5]
        )
        v4 = v + h * a3
        w4 = w + h * b3
        q4 = q + h * g3
        reg = _slope_cached(edges, slopes, width, sp + h * v3 * c3, reg)
        a4, b4, g4, c4, s4 = accelerations(
            k, th + h * w3, ps + h * q3, v4, w4, q4, ur, ul, reg[2], reg[3], reg[4], reg[5]
        )
        vs = v + 2.0 * (v2 + v3) + v4
        qs = q + 2.0 * (q2 + q3) + q4
        x += h6 * vs
        th += h6 * (w + 2.0 * (w2 + w3) + w4)
        ps += h6 * qs
        sp += h6 * (v * c1 + 2.0 * (v2 * c2 + v3 * c3) + v4 * c4)
        yp += h6 * (v * s1 + 2.0 * (v2 * s2 + v3 * s3) + v4 * s4)
        rr += h6 * (vs + hd * qs) * inv_r
        rl += h6 * (vs - hd * qs) * inv_r
        v += h6 * (a1 + 2.0 * (a2 + a3) + a4)
        w += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        q += h6 * (g1 + 2.0 * (g2 + g3) + g4)
        tr = cmd_r + (tr - cmd_r) * lag_e
        tl = cmd_l + (tl - cmd_l) * lag_e
    return x, th, ps, sp, yp, rr, rl, v, w, q, tr, tl
