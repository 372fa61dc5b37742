"""A run's time series, one row per control tick: the truth of the world and the controller's outputs.

Filled by the one-process runner or rebuilt from a recorded bus log; metrics and plots read it.
"""

from __future__ import annotations

import numpy as np

FIELDS = (
    "t_s",  # time of the tick, in s
    "s_m",  # position along the terrain profile (truth), in m
    "x_m",  # distance travelled along the heading (truth), in m
    "v_mps",  # forward velocity (truth), in m/s
    "theta_rad",  # pitch from vertical (truth), in rad
    "psi_rad",  # heading (truth), in rad
    "alpha_rad",  # local slope under the robot (truth), in rad
    "v_cmd_mps",  # host's velocity command, in m/s
    "theta_ref_rad",  # controller's pitch reference, in rad
    "d1_n",
    "d2_nm",
    "d3_nm",  # disturbance estimates
    "tau_r_nm",
    "tau_l_nm",  # commanded wheel torques, in N m
    "comp_r_nm",
    "comp_l_nm",  # compensation part of the commands, in N m
)


class Record:
    """Preallocated columns; ``append`` writes one row. The columns are views of one (capacity x fields)
    array in column order (each column contiguous), so a row is one write: 0.4 us, against 1.3 us for a
    write per column."""

    def __init__(self, capacity: int) -> None:
        self.n = 0
        self._rows = np.zeros((capacity, len(FIELDS)), order="F")
        self.cols = {f: self._rows[:, j] for j, f in enumerate(FIELDS)}
        self.fell = False

    def append(self, *row: float) -> None:
        i = self.n
        self._rows[i] = row
        self.n = i + 1

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cols[name][: self.n]

    @classmethod
    def from_columns(cls, cols: dict) -> "Record":
        n = len(cols["t_s"])
        rec = cls(n)
        for f in FIELDS:
            rec.cols[f][:] = np.asarray(cols[f], dtype=float)
        rec.n = n
        return rec
