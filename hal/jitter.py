"""Real time's timing, drawn deterministically: the lockstep jitter mode (``--lockstep-jitter``).

In real time three things happen that lockstep leaves out (``docs/realtime.md``, the real-time climb):

* the firmware's Sync leaves late by a random ``lateness`` (the OS wakes the loop late), so the
  devices sample at ``k T + lateness_k`` rather than at ``k T``;
* the torque computed from that sample acts ``latency`` later (the answer's trip over the bus,
  the firmware's compute, the command's trip back);
* now and then a device's feedback misses the tick (it comes after the deadline: the tick holds its
  torques and the next sample spans two periods). A tick that starts later than 0.45 T always
  does (its feedback has no time left before the deadline at 0.75 T): in real time the loss
  comes mostly with the late ticks, and a late sample is never one the controller steps on.

A :class:`JitterModel` draws the three per tick from distributions whose defaults were measured
in real-time runs on these machines (the quantiles below; ``docs/realtime.md`` gives the runs).
Every draw is a pure function of (seed, tick, stream): a counter-based generator (SplitMix64),
so the firmware (lateness: its own send times) and the simulator (all three: where the physics
samples, when the torque acts, which feedback is lost) draw the same numbers without talking, and
two runs with the same seed are identical.

Spec (both programs take the same text): ``SEED[,scale=S][,latency_us=L][,loss=P]`` - ``scale``
multiplies the measured lateness quantiles (default 1), ``latency_us`` replaces the latency
distribution by a constant, ``loss`` the feedback-loss probability per tick (in all: the late
ticks' share is part of it, the rest is drawn independently).
"""

from __future__ import annotations

import math

__all__ = ["JitterModel", "parse_jitter", "LATENESS_QUANTILES_US", "LATENCY_QUANTILES_US", "LOSS_PER_TICK"]

_MASK = (1 << 64) - 1

#: lateness of the firmware's Sync, in us: (cumulative probability, value), piecewise linear in
#: between. Measured: ``python -m tools.dev.realtime_table --runs 5`` (ramp-climb, ndob-pitchref,
#: udp_multicast, 500 Hz, 2026-12-18, these 2-core machines): the medians over the runs of the
#: firmware's status lateness quantiles (p1 as the lower end; docs/realtime.md). The model caps a draw at 0.45 T.
LATENESS_QUANTILES_US = ((0.0, 75.0), (0.5, 105.0), (0.9, 130.0), (0.99, 1205.0), (0.999, 2165.0), (1.0, 3066.0))
#: from the sample to the torque acting, in us: the same runs' Sync-to-MotorCmd times at the
#: recorder (the simulated devices sample at the Sync's arrival, the torque acts at the
#: command's); the medians over the runs of each quantile
LATENCY_QUANTILES_US = ((0.0, 53.0), (0.5, 677.0), (0.9, 1037.0), (0.99, 1662.0), (1.0, 4438.0))
#: a device's feedback misses the tick: the same runs' missed feedback per tick (median)
LOSS_PER_TICK = 0.0646

_STREAM_LATENESS, _STREAM_LATENCY, _STREAM_LOSS = 1, 2, 3


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def _inverse_cdf(quantiles, u: float) -> float:
    p0, v0 = quantiles[0]
    for p1, v1 in quantiles[1:]:
        if u <= p1:
            return v0 + (v1 - v0) * (u - p0) / (p1 - p0) if p1 > p0 else v1
        p0, v0 = p1, v1
    return v0


class JitterModel:
    """Per-tick lateness, latency and feedback loss, drawn from ``seed`` (see the module)."""

    __slots__ = ("seed", "scale", "lateness_q", "latency_q", "loss", "_key", "_rest_period", "_rest")

    def __init__(
        self, seed: int = 0, scale: float = 1.0, latency_us: float | None = None, loss: float = LOSS_PER_TICK
    ) -> None:
        if not (isinstance(seed, int) and seed >= 0):
            raise ValueError(f"jitter seed: a non-negative integer, got {seed!r}")
        if not (math.isfinite(scale) and 0.0 <= scale <= 100.0):
            raise ValueError(f"jitter scale: 0..100, got {scale!r}")
        if not (0.0 <= loss < 1.0):
            raise ValueError(f"jitter loss: a probability 0 <= P < 1, got {loss!r}")
        if latency_us is not None and not (math.isfinite(latency_us) and 0.0 <= latency_us <= 1e6):
            raise ValueError(f"jitter latency_us: 0..1000000, got {latency_us!r}")
        self.seed = seed
        self.scale = float(scale)
        self.lateness_q = tuple((p, v * self.scale) for p, v in LATENESS_QUANTILES_US)
        self.latency_q = LATENCY_QUANTILES_US if latency_us is None else ((0.0, latency_us), (1.0, latency_us))
        self.loss = float(loss)
        self._rest_period = -1.0  # the period _rest was computed for
        self._rest = 0.0  # the independent loss probability beside the late ticks'
        self._key = _splitmix64(seed)

    def _u(self, tick: int, stream: int) -> float:
        """Uniform in [0, 1) for (tick, stream)."""
        return (_splitmix64(self._key ^ (tick * 4 + stream)) >> 11) * (1.0 / 9007199254740992.0)

    def _late_share(self, cap_us: float) -> float:
        """The probability of a lateness draw at or beyond ``cap_us`` (the quantile table's)."""
        q = self.lateness_q
        if cap_us <= q[0][1]:
            return 1.0
        for (p0, v0), (p1, v1) in zip(q, q[1:]):
            if v0 <= cap_us < v1:
                return 1.0 - (p0 + (p1 - p0) * (cap_us - v0) / (v1 - v0))
        return 0.0

    def lateness_s(self, tick: int, period_s: float = 0.002) -> float:
        """How late the firmware's Sync of ``tick`` leaves (the devices sample then), in s; at most
        0.45 ``period_s``, so that the samples keep their order (a real loop later than that skips
        ticks and re-anchors: those ticks are the model's feedback loss)."""
        v = _inverse_cdf(self.lateness_q, self._u(tick, _STREAM_LATENESS)) * 1e-6
        cap = 0.45 * period_s
        return cap if v > cap else v

    def latency_s(self, tick: int) -> float:
        """From tick ``tick``'s sample to its torque acting, in s."""
        return _inverse_cdf(self.latency_q, self._u(tick, _STREAM_LATENCY)) * 1e-6

    def lost(self, tick: int, period_s: float = 0.002) -> bool:
        """A device's feedback of ``tick`` misses its tick: always when the tick starts at the
        lateness cap (0.45 ``period_s``) or later, else with the probability that brings the
        total to ``loss`` (none when the late ticks alone exceed it)."""
        if self.loss <= 0.0:
            return False
        cap_us = 0.45 * period_s * 1e6
        if _inverse_cdf(self.lateness_q, self._u(tick, _STREAM_LATENESS)) >= cap_us:
            return True
        if period_s != self._rest_period:
            late = self._late_share(cap_us)
            self._rest_period = period_s
            self._rest = (self.loss - late) / (1.0 - late) if self.loss > late and late < 1.0 else 0.0
        return self._u(tick, _STREAM_LOSS) < self._rest

    def spec(self) -> str:
        return f"{self.seed},scale={self.scale:g},loss={self.loss:g}" + (
            f",latency_us={self.latency_q[0][1]:g}" if len(self.latency_q) == 2 else ""
        )


def parse_jitter(text: str) -> JitterModel:
    """``SEED[,scale=S][,latency_us=L][,loss=P]`` -> :class:`JitterModel` (ValueError naming the part)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise ValueError("--lockstep-jitter: SEED[,scale=S][,latency_us=L][,loss=P], got nothing")
    try:
        seed = int(parts[0], 0)
    except ValueError:
        raise ValueError(f"--lockstep-jitter: the first part is the seed (an integer), got {parts[0]!r}") from None
    kw: dict = {}
    for p in parts[1:]:
        key, eq, val = p.partition("=")
        if not eq or key not in ("scale", "latency_us", "loss"):
            raise ValueError(f"--lockstep-jitter: scale=, latency_us= or loss=, got {p!r}")
        try:
            kw[key] = float(val)
        except ValueError:
            raise ValueError(f"--lockstep-jitter: {key}: a number, got {val!r}") from None
    return JitterModel(seed, **kw)
