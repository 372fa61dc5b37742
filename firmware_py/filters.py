"""Fixed-step scalar filters used by the estimator, PID and observer (plain floats, in place)."""

from __future__ import annotations

import math


def lowpass_gain(cutoff_hz: float, dt_s: float) -> float:
    """Gain a of the exact discretisation y += a (u - y) of a first-order low-pass."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)


class LowPass:
    """First-order low-pass y += a (u - y); the first sample initialises the output."""

    __slots__ = ("a", "y", "primed")

    def __init__(self, cutoff_hz: float, dt_s: float) -> None:
        self.a = lowpass_gain(cutoff_hz, dt_s)
        self.y = 0.0
        self.primed = False

    def reset(self, value: float = 0.0, primed: bool = False) -> None:
        self.y = value
        self.primed = primed

    def update(self, u: float) -> float:
        if self.primed:
            self.y += self.a * (u - self.y)
        else:
            self.y = u
            self.primed = True
        return self.y


class FilteredDerivative:
    """Backward difference of a signal, low-passed: an acceleration from a velocity, say."""

    __slots__ = ("inv_dt", "a", "prev", "y", "primed")

    def __init__(self, cutoff_hz: float, dt_s: float) -> None:
        self.inv_dt = 1.0 / dt_s
        self.a = lowpass_gain(cutoff_hz, dt_s)
        self.prev = 0.0
        self.y = 0.0
        self.primed = False

    def reset(self) -> None:
        self.prev = 0.0
        self.y = 0.0
        self.primed = False

    def update(self, u: float) -> float:
        if self.primed:
            self.y += self.a * ((u - self.prev) * self.inv_dt - self.y)
        else:
            self.y = 0.0
            self.primed = True
        self.prev = u
        return self.y


class RateLimiter:
    """Moves its output toward the input by at most rate*dt per step."""

    __slots__ = ("step_max", "y")

    def __init__(self, rate_per_s: float, dt_s: float) -> None:
        self.step_max = rate_per_s * dt_s
        self.y = 0.0

    def reset(self, value: float = 0.0) -> None:
        self.y = value

    def update(self, u: float) -> float:
        e = u - self.y
        m = self.step_max
        if e > m:
            self.y += m
        elif e < -m:
            self.y -= m
        else:
            # a float of its own (u * 1.0 == u exactly, signed zero included): the output never
            # aliases the caller's input, so how many objects are alive does not depend on
            # whether the limiter is limiting (the allocation bench counts them)
            self.y = u * 1.0
        return self.y
