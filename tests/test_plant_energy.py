"""Energy bookkeeping of the plant: conserved without friction and input, dissipated with friction.

A wrong sign in a velocity term (c) or in the heading/slope gravity terms breaks conservation at
first order; RK4 at 2 kHz leaves an error far below the 1e-6 tolerance over 5 s.
"""

from __future__ import annotations

import math

import pytest

from sim_bus import kernel
from sim_bus.plant import Payload, Plant, PlantParams
from sim_bus.terrain import Terrain

DT = 0.002  # advance period [s] (4 RK4 substeps at 2 kHz)
T_END = 5.0


def _scale(plant):
    """Initial kinetic energy + mB g l: the energy that can be exchanged in a swing [J]."""
    p = plant.params
    e_tot = plant.energy_j()
    plant_rest = Plant(p, plant.terrain)
    plant_rest.set_payload(plant.payload)
    plant_rest.reset(s_m=plant.s_m, v_mps=0.0, theta_rad=plant.theta_rad, psi_rad=plant.psi_rad)
    kinetic = e_tot - plant_rest.energy_j()
    assert kinetic > 0.0
    return kinetic + plant.m_body_kg * p.g_mps2 * plant.com_l_m


def _run(plant, t_end=T_END):
    energies = [plant.energy_j()]
    thetas = [plant.theta_rad]
    for _ in range(int(round(t_end / DT))):
        plant.advance(DT)
        energies.append(plant.energy_j())
        thetas.append(plant.theta_rad)
    return energies, thetas


CASES = {
    "flat": ((0.0, 0.0), None),
    "slope10": ((10.0, 0.0), None),
    "slope10_heading_across": ((10.0, 0.9), None),
    "slope10_payload": ((10.0, -2.3), Payload(4.0, forward_m=0.1, lateral_m=0.05, height_m=0.35)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_energy_conserved_without_friction_and_input(case):
    (slope_deg, psi0), payload = CASES[case]
    p = PlantParams(friction_enabled=False, motor_lag_s=0.0)
    plant = Plant(p, Terrain.from_segments([(0.0, slope_deg)]))
    plant.set_payload(payload)
    # nonzero x', theta', psi': the pendulum falls and swings through (no ground contact for the body)
    plant.reset(s_m=0.5, v_mps=0.8, theta_rad=0.2, psi_rad=psi0, theta_rate_rps=-1.5, yaw_rate_rps=2.0)
    scale = _scale(plant)
    energies, thetas = _run(plant)
    e0 = energies[0]
    worst = max(abs(e - e0) for e in energies) / scale
    assert worst <= 1e-6, f"relative energy drift {worst:.2e}"
    # the test exercised large motion, not a quiet equilibrium
    assert max(thetas) - min(thetas) > 1.0
    assert abs(plant.psi_rad - psi0) > 0.5


def test_energy_drift_detects_a_wrong_term(monkeypatch):
    """Sanity of the method: the same run with a dropped gravity cross-term is caught.

    Dropping the psi-dependence of the slope gravity (the paper's psi = 0 form) at psi != 0 makes
    the energy drift far beyond the tolerance, so the tolerance is tight enough to matter. The
    plant runs its kernel as plain Python here, so that the wrong term can be swapped in.
    """
    p = PlantParams(friction_enabled=False, motor_lag_s=0.0)
    plant = Plant(p, Terrain.from_segments([(0.0, 10.0)]), jit=False)
    plant.reset(v_mps=0.8, theta_rad=0.2, psi_rad=0.9, theta_rate_rps=-1.5, yaw_rate_rps=2.0)
    scale = _scale(plant)
    plain = kernel.plain()
    good = plain.accelerations

    def paper_form(k, th, ps, v, w, q, u_r, u_l, a, sa, ca, da):  # heading-free slope gravity
        xdd, thdd, psdd, _, _ = good(k, th, 0.0, v, w, q, u_r, u_l, a, sa, ca, da)
        return xdd, thdd, psdd, math.cos(ps), math.sin(ps)

    energies, _ = _run(plant, t_end=1.0)  # the right term first: within the tolerance
    assert max(abs(e - energies[0]) for e in energies) / scale < 1e-6
    plant.reset(v_mps=0.8, theta_rad=0.2, psi_rad=0.9, theta_rate_rps=-1.5, yaw_rate_rps=2.0)
    monkeypatch.setattr(plain, "accelerations", paper_form)
    energies, _ = _run(plant, t_end=1.0)
    assert max(abs(e - energies[0]) for e in energies) / scale > 1e-3


@pytest.mark.parametrize("slope_deg", [0.0, 10.0])
def test_energy_decreases_with_friction(slope_deg):
    p = PlantParams(friction_enabled=True, motor_lag_s=0.0)
    plant = Plant(p, Terrain.from_segments([(0.0, slope_deg)]))
    plant.reset(v_mps=0.8, theta_rad=0.2, theta_rate_rps=-1.5, yaw_rate_rps=2.0)
    scale = _scale(plant)
    energies, _ = _run(plant)
    steps = [b - a for a, b in zip(energies, energies[1:])]
    assert max(steps) <= 1e-9 * scale  # never gains energy (beyond integration error)
    assert energies[-1] < energies[0] - 0.01 * scale  # and loses a visible amount in 5 s
