"""A fixed-step PID with clamping anti-windup and a filtered derivative."""

from __future__ import annotations

from .filters import FilteredDerivative


class Pid:
    """u = kp e + I + kd de/dt, with I += ki e dt clamped to +-i_limit.

    Clamping anti-windup: when the caller reports that the actuator saturated in the direction
    the error pushes (``hold_integrator``), the integrator is left unchanged for that step.
    The derivative is either supplied (a measured rate: derivative on measurement, no kick) or
    taken as a filtered difference of the error.
    """

    __slots__ = ("kp", "ki", "kd", "dt", "i_limit", "integral", "deriv", "out", "p_term", "d_term", "error")

    def __init__(
        self, kp: float, ki: float, kd: float, dt_s: float, i_limit: float, derivative_cutoff_hz: float
    ) -> None:
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.dt = dt_s
        self.i_limit = i_limit
        self.integral = 0.0
        self.deriv = FilteredDerivative(derivative_cutoff_hz, dt_s)
        self.out = 0.0
        self.p_term = 0.0
        self.d_term = 0.0
        self.error = 0.0  # the last step's error (a gain change's bumpless transfer needs it)

    def reset(self) -> None:
        self.integral = 0.0
        self.deriv.reset()
        self.out = 0.0
        self.p_term = 0.0
        self.d_term = 0.0
        self.error = 0.0

    def update(self, error: float, hold_integrator: bool = False, keep: float = 1.0) -> float:
        """One step with the derivative taken from the error itself."""
        de = self.deriv.update(error) if self.kd != 0.0 else 0.0
        return self.update_with_rate(error, de, hold_integrator, keep)

    def update_with_rate(
        self, error: float, error_rate: float, hold_integrator: bool = False, keep: float = 1.0
    ) -> float:
        """One step with a supplied error rate (e.g. a gyro rate for a pitch error). ``keep``: the
        part of the integral kept from the last step (1: a plain integrator; below 1 it decays,
        I <- keep I + ki e dt: the controller's standstill bleed)."""
        if not hold_integrator and self.ki != 0.0:
            i = self.integral * keep + self.ki * error * self.dt
            lim = self.i_limit
            self.integral = lim if i > lim else (-lim if i < -lim else i)
        self.error = error
        self.p_term = self.kp * error
        self.d_term = self.kd * error_rate
        self.out = self.p_term + self.integral + self.d_term
        return self.out
