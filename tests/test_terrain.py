"""Terrain profile: C1 blends, height integral, validation; the kernel's slope look-up agrees."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bus import kernel
from sim_bus.terrain import Terrain

PROFILE = [(-5.0, 0.0), (1.0, 10.0), (3.0, -6.0), (3.5, 25.0), (6.0, 25.0), (8.0, 0.0)]


def test_flat_is_level_everywhere():
    t = Terrain.flat()
    for s in (-100.0, 0.0, 3.3, 1e6):
        assert t.slope_rad(s) == 0.0 and t.height_m(s) == 0.0
    assert t.is_uniform


def test_constant_segments_and_blend_midpoints():
    t = Terrain.from_segments(PROFILE, transition_m=0.3)
    for s, deg in (
        (-100.0, 0.0),
        (0.849, 0.0),
        (1.0, 5.0),
        (1.151, 10.0),
        (2.0, 10.0),
        (3.0, 2.0),
        (3.25, -6.0),
        (3.5, 9.5),
        (4.0, 25.0),
        (7.0, 25.0),
        (8.0, 12.5),
        (100.0, 0.0),
    ):
        assert math.degrees(t.slope_rad(s)) == pytest.approx(deg, abs=1e-9), s


def test_blend_is_c1():
    """Slope and its derivative continuous; the derivative vanishes at the zone edges."""
    w = 0.3
    t = Terrain.from_segments(PROFILE, transition_m=w)
    eps = 1e-7
    for c in (1.0, 3.0, 3.5, 8.0):
        for edge in (c - w / 2, c + w / 2):
            lo, hi = t.slope_and_gradient(edge - eps), t.slope_and_gradient(edge + eps)
            assert abs(hi[0] - lo[0]) < 1e-9
            assert abs(hi[1] - lo[1]) < 1e-4 and abs(lo[1]) < 1e-4
    # the gradient is the derivative of the slope (central differences across a whole zone)
    for s in np.linspace(0.8, 3.7, 301):
        a, da = t.slope_and_gradient(float(s))
        num = (t.slope_rad(float(s) + 1e-6) - t.slope_rad(float(s) - 1e-6)) / 2e-6
        assert da == pytest.approx(num, abs=1e-5)
    # bounded: max |d alpha/ds| = (pi/2) |delta alpha| / w
    assert max(abs(t.slope_and_gradient(float(s))[1]) for s in np.linspace(3.3, 3.7, 401)) <= (
        math.pi / 2 * math.radians(31.0) / w + 1e-12
    )


def test_step_transition_when_width_zero():
    t = Terrain.from_segments([(0.0, 0.0), (1.0, 10.0)], transition_m=0.0)
    assert t.slope_rad(0.999999) == 0.0 and t.slope_rad(1.0) == math.radians(10.0)
    assert t.height_m(2.0) == pytest.approx(math.sin(math.radians(10.0)), rel=1e-12)


def test_height_matches_numerical_quadrature():
    """height(s) = integral_0^s sin(alpha) ds, against a fine composite Simpson rule."""
    t = Terrain.from_segments(PROFILE, transition_m=0.3)
    assert t.height_m(0.0) == 0.0
    h = 1e-4  # every zone edge falls on an even grid point, so Simpson panels never straddle one
    s_grid = -2.0 + h * np.arange(110_001)
    f = np.array([math.sin(t.slope_rad(float(s))) for s in s_grid])
    panels = h / 3 * (f[0:-2:2] + 4 * f[1:-1:2] + f[2::2])
    cum = np.concatenate([[0.0], np.cumsum(panels)])  # integral from -2 to s_grid[2 j]
    cum -= cum[20_000 // 2]  # s = 0
    for s in (-2.0, -0.5, 0.9, 1.0, 1.1, 2.0, 3.02, 3.4, 3.6, 5.0, 7.9, 8.1, 9.0):
        k = int(round((s + 2.0) / h))
        assert k % 2 == 0
        assert t.height_m(float(s_grid[k])) == pytest.approx(cum[k // 2], abs=1e-10), s
    # and its derivative is sin(slope), inside a blend too
    for s in (1.05, 3.45, 7.95):
        num = (t.height_m(s + 1e-5) - t.height_m(s - 1e-5)) / 2e-5
        assert num == pytest.approx(math.sin(t.slope_rad(s)), abs=1e-8)


def test_height_is_continuous_at_edges():
    t = Terrain.from_segments(PROFILE, transition_m=0.3)
    for e in t._edges:
        assert abs(t.height_m(e + 1e-12) - t.height_m(e - 1e-12)) < 1e-11


@pytest.mark.parametrize(
    "segments, transition, field",
    [
        ([], 0.3, "segments"),
        ([(0.0, 60.0)], 0.3, "segments"),
        ([(0.0, 0.0), (1.0, -61.0)], 0.3, "segments"),
        ([(0.0, 0.0), (-1.0, 5.0)], 0.3, "segments"),  # not sorted
        ([(0.0, 0.0), (0.2, 5.0)], 0.3, "segments"),  # blends would overlap
        ([(0.0, 0.0), (float("nan"), 5.0)], 0.3, "segments"),
        ([(0.0, "steep")], 0.3, "segments"),
        ([(0.0, 0.0)], -0.1, "transition_m"),
        ([(0.0, 0.0)], float("inf"), "transition_m"),
    ],
)
def test_validation_names_the_field(segments, transition, field):
    with pytest.raises(ValueError, match=rf"Terrain\.{field}:"):
        Terrain.from_segments(segments, transition_m=transition)


def test_frozen_and_hashable():
    t = Terrain.from_segments(PROFILE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.transition_m = 1.0
    assert t == Terrain.from_segments(PROFILE) and hash(t) == hash(Terrain.from_segments(PROFILE))


_SPAN_TERRAIN = Terrain.from_segments([(0.0, 0.0), (10.0, 10.0), (30.0, -5.0)])
_LOOKUPS = [("plain", kernel.plain().slope_lookup, (_SPAN_TERRAIN.edges_m, _SPAN_TERRAIN.slopes_rad))]
if kernel.JIT:
    _LOOKUPS.append(
        ("compiled", kernel.slope_lookup, (np.asarray(_SPAN_TERRAIN.edges_m), np.asarray(_SPAN_TERRAIN.slopes_rad)))
    )


@pytest.mark.parametrize("form, lookup, arrays", _LOOKUPS, ids=[c[0] for c in _LOOKUPS])
@given(s_m=st.floats(-5.0, 60.0, allow_nan=False))
@settings(max_examples=300, deadline=None)
def test_kernel_lookup_and_its_region_agree_with_the_terrain(form, lookup, arrays, s_m):
    """The plant's step looks the slope up in :mod:`sim_bus.kernel` and skips the look-up while it
    stays in the constant region of the last one: the look-up must give exactly what
    ``Terrain.slope_and_gradient`` gives, and so must every point of that region."""
    t = _SPAN_TERRAIN
    a, da, lo, hi = lookup(*arrays, t.transition_m, s_m)
    assert (a, da) == t.slope_and_gradient(s_m)
    if math.isnan(lo):  # a blend zone: the slope changes here
        assert math.isnan(hi)
        assert any(abs(s_m - s0) <= 0.5 * t.transition_m for s0 in (10.0, 30.0))
        return
    assert lo <= s_m < hi and da == 0.0
    for x in (lo, 0.5 * (lo + hi) if math.isfinite(lo + hi) else s_m, math.nextafter(hi, -math.inf)):
        if math.isfinite(x):
            assert t.slope_and_gradient(x) == (a, 0.0)
    if math.isfinite(hi):
        assert math.isnan(lookup(*arrays, t.transition_m, hi)[2])  # hi itself starts the blend zone
