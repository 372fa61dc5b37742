"""Terrain: a slope profile along the world fall-line axis.

The coordinate ``s_m`` is the distance along the profile (arc length in the slope plane). The
profile is a sequence of constant-slope segments; at each change the slope angle is blended over
``transition_m`` (centred on the change) with a cosine blend ``0.5 (1 - cos(pi t))``, which makes
the slope C1 in ``s`` (slope and its first derivative continuous).

Approximation used by the plant (quasi-static slope): the dynamics use the local slope
``alpha(s)`` as if the ground were a plane of that slope. Terms from the ground's curvature
(``alpha-dot`` = ``d alpha/ds * s-dot``) are neglected in the dynamics inside transition zones;
only the kinematics of the encoders (pitch from the local normal, ``ths = theta + alpha``) see them.

``height_m(s)`` is the integral of ``sin(alpha(s)) ds`` from ``s = 0`` (so ``height_m(0) = 0``):
exact on constant segments, 16-point Gauss-Legendre inside each blend (the integrand is entire; the
quadrature error is at rounding level).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from .kernel import blend_slope

_MAX_SLOPE_DEG = 60.0  # plant model (point contact, no slip) is meaningless beyond this

_GL_X, _GL_W = (list(map(float, a)) for a in np.polynomial.legendre.leggauss(16))


@dataclass(frozen=True)
class Terrain:
    """Piecewise-constant slope profile with C1 cosine blends.

    Parameters
    ----------
    segments : tuple of (start_m, slope_deg)
        "From ``start_m`` [m] on, the slope is ``slope_deg`` [deg]", positive = uphill in +s.
        The first segment extends to -inf; starts must increase and be at least
        ``transition_m`` apart so that blends do not overlap.
    transition_m : float
        Length of each blend zone [m], centred on each change; 0 = step change.
    """

    segments: tuple = ((0.0, 0.0),)
    transition_m: float = 0.3
    # derived, precomputed in __post_init__ (pure-float lists for the hot path)
    _edges: tuple = field(init=False, repr=False, compare=False)
    _slopes: tuple = field(init=False, repr=False, compare=False)
    _sin: tuple = field(init=False, repr=False, compare=False)
    _h_edges: tuple = field(init=False, repr=False, compare=False)
    _h0: float = field(init=False, repr=False, compare=False)
    _uniform: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        segs = self.segments
        try:
            segs = tuple((float(a), float(b)) for a, b in segs)
        except (TypeError, ValueError):
            raise ValueError(
                f"Terrain.segments: must be a sequence of (start_m, slope_deg) pairs, got {self.segments!r}"
            ) from None
        if not segs:
            raise ValueError("Terrain.segments: must hold at least one (start_m, slope_deg), got ()")
        w = self.transition_m
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0.0:
            raise ValueError(f"Terrain.transition_m: must be a finite number >= 0 m, got {w!r}")
        w = float(w)
        for i, (s0, deg) in enumerate(segs):
            if not math.isfinite(s0):
                raise ValueError(f"Terrain.segments: start_m of segment {i} must be finite, got {s0!r}")
            if not (math.isfinite(deg) and abs(deg) < _MAX_SLOPE_DEG):
                raise ValueError(
                    f"Terrain.segments: slope_deg of segment {i} must satisfy |slope| < {_MAX_SLOPE_DEG} deg, "
                    f"got {deg!r}"
                )
            if i and not (s0 - segs[i - 1][0] >= w and s0 > segs[i - 1][0]):
                raise ValueError(
                    f"Terrain.segments: starts must increase by at least transition_m={w} m "
                    f"(segment {i} starts at {s0} after {segs[i - 1][0]})"
                )
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "transition_m", w)
        slopes = [math.radians(d) for _, d in segs]
        edges: list[float] = []
        for s0, _ in segs[1:]:
            edges.append(s0 - 0.5 * w)
            edges.append(s0 + 0.5 * w)
        object.__setattr__(self, "_edges", tuple(edges))
        object.__setattr__(self, "_slopes", tuple(slopes))
        object.__setattr__(self, "_sin", tuple(math.sin(a) for a in slopes))
        object.__setattr__(self, "_uniform", all(a == slopes[0] for a in slopes))
        # heights at the edges, relative to edges[0] first, then shifted so that h(0) = 0
        h_edges = [0.0] * len(edges)
        for k in range(1, len(edges)):
            if k % 2:  # edges[k-1] .. edges[k] is a blend zone
                h_edges[k] = h_edges[k - 1] + self._blend_integral(k, edges[k - 1], edges[k])
            else:  # constant region with slope index k // 2
                h_edges[k] = h_edges[k - 1] + self._sin[k // 2] * (edges[k] - edges[k - 1])
        object.__setattr__(self, "_h_edges", tuple(h_edges))
        object.__setattr__(self, "_h0", 0.0)
        object.__setattr__(self, "_h0", self.height_m(0.0))

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_segments(cls, segments, transition_m: float = 0.3) -> "Terrain":
        """Build from ``[(start_m, slope_deg), ...]``; see the class docstring."""
        return cls(segments=tuple(tuple(s) for s in segments), transition_m=transition_m)

    @classmethod
    def flat(cls) -> "Terrain":
        """Level ground everywhere."""
        return cls(segments=((0.0, 0.0),), transition_m=0.0)

    @property
    def edges_m(self) -> tuple:
        """Blend-zone edges [m], start and end of each zone in turn (empty for one segment)."""
        return self._edges

    @property
    def slopes_rad(self) -> tuple:
        """Slope of each segment [rad], in order."""
        return self._slopes

    @property
    def is_uniform(self) -> bool:
        """True when the slope is the same everywhere (lets the plant skip the look-up)."""
        return self._uniform

    # -- evaluation -------------------------------------------------------------------------
    def _blend(self, i: int, s: float) -> tuple[float, float]:
        """Slope [rad] and d slope/ds [rad/m] inside blend zone between edges[i-1] and edges[i]."""
        k = (i + 1) // 2  # index of the segment being blended in
        return blend_slope(self._slopes[k - 1], self._slopes[k], self.transition_m, s - self._edges[i - 1])

    def _blend_integral(self, i: int, s_lo: float, s_hi: float) -> float:
        """Integral of sin(slope) over [s_lo, s_hi] inside blend zone ``i`` (Gauss-Legendre)."""
        half = 0.5 * (s_hi - s_lo)
        if half == 0.0:
            return 0.0
        mid = 0.5 * (s_hi + s_lo)
        acc = 0.0
        for xg, wg in zip(_GL_X, _GL_W):
            acc += wg * math.sin(self._blend(i, mid + half * xg)[0])
        return acc * half

    def slope_rad(self, s_m: float) -> float:
        """Slope angle at ``s_m`` [rad], positive uphill in +s."""
        if self._uniform:
            return self._slopes[0]
        i = bisect_right(self._edges, s_m)
        if i % 2 == 0:
            return self._slopes[i // 2]
        return self._blend(i, s_m)[0]

    def slope_and_gradient(self, s_m: float) -> tuple[float, float]:
        """(slope [rad], d slope / ds [rad/m]) at ``s_m``; one look-up for both."""
        if self._uniform:
            return self._slopes[0], 0.0
        i = bisect_right(self._edges, s_m)
        if i % 2 == 0:
            return self._slopes[i // 2], 0.0
        return self._blend(i, s_m)

    def height_m(self, s_m: float) -> float:
        """Height of the ground at ``s_m`` relative to s = 0 [m]: integral of sin(slope) ds."""
        edges = self._edges
        if not edges:
            return self._sin[0] * s_m
        i = bisect_right(edges, s_m)
        if i == 0:
            h = self._sin[0] * (s_m - edges[0])
        elif i % 2 == 0:
            h = self._h_edges[i - 1] + self._sin[i // 2] * (s_m - edges[i - 1])
        else:
            h = self._h_edges[i - 1] + self._blend_integral(i, edges[i - 1], s_m)
        return h - self._h0
