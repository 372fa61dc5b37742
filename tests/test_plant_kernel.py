"""The plant's kernel (:mod:`sim_bus.kernel`): compiled and plain Python give the same floats.

The numba-compiled step is what every simulation runs; the plain-Python form of the same source is
what a debugger sees, what ``TWIP_JIT=0`` selects and what runs where numba cannot be installed.
A difference between them would mean that a run depends on the machine it ran on.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from sim_bus import kernel
from sim_bus.plant import Payload, Plant, PlantParams
from sim_bus.terrain import Terrain

needs_jit = pytest.mark.skipif(not kernel.JIT, reason=f"compiled kernel unavailable: {kernel.JIT_STATUS}")

TRUTH = (
    "t_s",
    "x_m",
    "theta_rad",
    "psi_rad",
    "v_mps",
    "theta_rate_rps",
    "yaw_rate_rps",
    "s_m",
    "y_m",
    "alpha_rad",
    "phi_rel_r_rad",
    "phi_rel_l_rad",
    "wheel_rate_rel_r_rps",
    "wheel_rate_rel_l_rps",
    "tau_r_applied_nm",
    "tau_l_applied_nm",
    "xdd_mps2",
    "thetadd_rps2",
    "psidd_rps2",
)

# a climb through blend zones, across the slope, with friction, motor lag and an off-centre payload
TERRAIN = Terrain.from_segments([(0.0, 0.0), (0.35, 12.0), (0.7, -8.0)], transition_m=0.2)


def _drive(plant: Plant, steps: int = 1500) -> list[tuple]:
    """Open-loop torques that keep the robot moving and turning; the truth after every 2 ms."""
    plant.reset(s_m=-0.2, v_mps=0.9, psi_rad=0.3, yaw_rate_rps=0.2)
    out = []
    for i in range(steps):
        if i == 500:
            plant.set_payload(Payload(mass_kg=2.0, forward_m=0.05, lateral_m=0.03, height_m=0.3))
        # a PD on pitch keeps it from falling over for the length of the run
        tau = -(40.0 * plant.theta_rad + 4.0 * plant.theta_rate_rps)
        plant.command_torque(-tau + 0.3 * math.sin(0.01 * i), -tau - 0.3 * math.sin(0.01 * i))
        plant.advance(0.002)
        out.append(tuple(getattr(plant, f) for f in TRUTH))
    return out


@needs_jit
@pytest.mark.parametrize("friction", [True, False])
def test_compiled_and_plain_kernels_give_the_same_floats(friction):
    p = PlantParams(friction_enabled=friction)
    fast = _drive(Plant(p, TERRAIN, jit=True))
    slow = _drive(Plant(p, TERRAIN, jit=False))
    assert fast == slow  # exactly: same operations in the same order, no fast-math
    # and the run went where it should: through the blends, turning, still upright
    s = [row[TRUTH.index("s_m")] for row in fast]
    alpha = {round(math.degrees(row[TRUTH.index("alpha_rad")]), 6) for row in fast}
    assert max(s) > 0.65 and {0.0, 12.0} <= alpha and len(alpha) > 100  # and in the blends
    assert abs(fast[-1][TRUTH.index("psi_rad")] - 0.3) > 0.1
    assert max(abs(row[TRUTH.index("theta_rad")]) for row in fast) < 0.5


def test_plant_jit_argument_is_checked():
    with pytest.raises(TypeError, match=r"Plant\.jit"):
        Plant(jit="yes")
    plant = Plant(jit=False)
    assert plant.jit is False and Plant().jit is kernel.JIT


def _subprocess(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={**os.environ, **env}
    )


_STATE = (
    "from sim_bus.plant import Plant; from sim_bus.terrain import Terrain; import json; "
    "p = Plant(terrain=Terrain.from_segments([(0.0, 0.0), (0.5, 10.0)])); p.reset(v_mps=0.5); "
    "p.command_torque(0.4, 0.3); [p.advance(0.002) for _ in range(200)]; "
)


def test_twip_jit_0_runs_plain_python_with_the_same_result():
    r = _subprocess(
        _STATE + "from sim_bus import kernel; "
        "print(json.dumps([kernel.JIT, kernel.JIT_STATUS, p.jit, p.s_m, p.theta_rad]))",
        TWIP_JIT="0",
    )
    assert r.returncode == 0, r.stderr
    jit, status, plant_jit, s_m, theta = json.loads(r.stdout)
    assert (jit, plant_jit) == (False, False) and "TWIP_JIT=0" in status
    ref = Plant(terrain=Terrain.from_segments([(0.0, 0.0), (0.5, 10.0)]))
    ref.reset(v_mps=0.5)
    ref.command_torque(0.4, 0.3)
    for _ in range(200):
        ref.advance(0.002)
    assert (s_m, theta) == (ref.s_m, ref.theta_rad)  # JSON round-trips floats exactly
    r = _subprocess(
        "from sim_bus.plant import Plant\ntry:\n    Plant(jit=True)\nexcept ValueError as e:\n    print(e)",
        TWIP_JIT="0",
    )
    assert "Plant.jit: the compiled kernel is not available: off (TWIP_JIT=0)" in r.stdout, r.stderr


def test_without_numba_the_plant_warns_and_runs_plain():
    r = _subprocess("import sys; sys.modules['numba'] = None\n" + _STATE + "print(p.jit, p.s_m > 0.1)")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True"]
    assert "RuntimeWarning: sim_bus.kernel: numba unavailable" in r.stderr
    assert "plain Python" in r.stderr


def test_numba_cache_moves_where_the_source_dir_is_read_only(tmp_path, monkeypatch):
    """A read-only checkout (a VM's shared file system, a robot's read-only root) gets its numba
    cache under XDG_CACHE_HOME; a writable one keeps numba's own place; NUMBA_CACHE_DIR wins."""
    import os

    from sim_bus.kernel import numba_cache_dir

    src = tmp_path / "ro"
    src.mkdir()
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    read_only = str(src)

    def access(path, mode):  # root may write anywhere: the read-only place is simulated
        return not str(path).startswith(read_only) and os.access(path, mode)

    assert numba_cache_dir(str(src), access) == str(tmp_path / "cache" / "twip" / "numba")
    assert numba_cache_dir(str(src)) is None  # writable: numba's __pycache__ beside the source
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/somewhere")
    assert numba_cache_dir(str(src), access) is None
