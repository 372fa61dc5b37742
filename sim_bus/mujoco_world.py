"""A contact world: the robot as a MuJoCo multibody on ground built from the terrain profile.

:class:`MujocoWorld` takes the analytic plant's place (``sim_bus.world.make_world(..., world="mujoco")``)
with the same interface (``reset``, ``command_torque``, ``advance``, ``set_terrain``, ``set_payload``,
``equilibrium_theta_rad`` and the truth attributes of :class:`sim_bus.plant.Plant`), so the sensors, the
truth frames and the drive emulations read it unchanged and the firmware cannot tell the worlds apart.
What it adds is contact: wheels that can slip, friction per patch of ground, steps and rough ground
(:class:`sim_bus.scenarios.FrictionPatch`, :class:`~sim_bus.scenarios.Kerb`, :class:`~sim_bus.scenarios.Rough`).
``docs/worlds.md`` states what it models, its settings and how it was cross-checked against the plant.

The model (MJCF generated from :class:`sim_bus.plant.PlantParams`, frames of ``docs/model.md``):

- world: X along the terrain profile's +S direction projected on the horizontal, Y to the left of a
  robot heading +X (psi = 0), Z up. The ground is a chain of thin boxes whose top faces follow the
  profile ``(X(s), Z(s))`` (``Z = Terrain.height_m``): one box per constant-slope segment, the cosine
  blends cut into chords of at most ``BLEND_CHORD_M``; boxes are also cut at friction-patch and kerb
  edges and split at Y = 0 where a patch covers only one side. A kerb raises the ground after it by its
  height (a vertical face); a rough stretch is a height field laid on the flat ground.
- robot: the (composite, with payload) body on a free joint, its frame at the axle centre (x forward,
  y left along the axle, z along the body axis), COM and central inertias from
  :func:`sim_bus.plant.composite_body` (principal axes rotated by beta about y, as the plant takes them;
  the lateral COM offset is a real offset here); two wheels on hinges about +y at y = -d/2 (right) and
  +d/2 (left), mass mw, inertias (K, J, K), drawn as cylinders of radius r; each wheel's collision
  shape is a sphere of radius r (a round tyre: one contact point, as the plant's). A flat cylinder
  tread touches the ground along a line: its two contact points scrub when the robot turns (a yaw
  torque of about mu N w / 2 per wheel), which held the open-loop yaw at 0.012 rad where the point
  contact gives 1.07 rad (1 N m of differential torque for 1 s); the plant has no such term.
- motors: per wheel, two ``general`` actuators on its hinge with the same command, clamped at
  ``motor_torque_limit_nm`` (the saturation): one without dynamics, one ``filterexact`` with
  ``actearly`` (time constant ``motor_lag_s``), whose gains (:func:`lag_gains`) make their sum, in every
  MuJoCo step, the exact mean of the plant's first-order lagged torque over that step, as the plant's
  substeps apply it (tests/test_mujoco_world.py: to 1e-9 N m per step; the same runs as the earlier
  Python loop per step to 1e-13 rad). ``filterexact`` alone applies the filter state at the start of
  each step, a 0.5 ms delay that the unstable pitch amplified into 0.31 rad of open-loop difference over
  1 s on 10 deg; with the exact mean, 0.006 rad: docs/worlds.md.
- friction as the plant has it: axle viscous friction as joint damping (implicit), axle Coulomb
  ``Tc tanh(w/eps)`` and rolling resistance ``Crr N_i tanh(v_i/eps_v)`` (static loads N_i, as the
  plant; at the hubs along the heading) as explicit forces evaluated at the start of each MuJoCo step;
  where every tanh is saturated over an advance (argument beyond ``HOLD_TANH_ARG``, tanh = +-1 to the
  last bit; 95 % of ramp-climb's ticks) they are evaluated once and MuJoCo takes the advance's steps in
  one call, the same forces to the last bit. Measured and not taken (open-loop pitch difference on
  10 deg, tolerance 0.01 rad, per step: 0.006): held per 2 ms tick (``friction_per_step = False``)
  0.036, linearized per tick about its start and integrated implicitly (affine actuator bias) 0.050,
  linearized per step 0.030.
- contact: elliptic friction cones (condim 3, no rolling/torsional friction), Newton solver, timestep
  ``1 / physics_rate_hz`` (``timestep_s``; an advance of dt takes ``ceil(dt / timestep_s)`` steps of
  equal length), ``solref = (SOLREF_TIMECONST_S, 1)`` (critically damped, stiff: static
  penetration under the robot's weight below 1 um) and ``solimp = SOLIMP``. The ground geoms have
  ``priority="1"``, so a contact takes the ground's friction (MuJoCo would otherwise take the larger of
  the two geoms', the tyre's default 1, and no patch would be slippery). The tyres start
  ``START_PENETRATION_M`` into the ground, so they are in contact from the first step.

Truth attributes (the plant's names and meanings): heading frame from the body's axle projected on the
local slope plane of the profile; ``theta_rad = ths - alpha`` with ``ths`` the body axis' angle from
the local normal about the axle (the plant's label), ``theta_rate_rps`` the body's angular velocity
about the axle, ``yaw_rate_rps`` about the normal, ``v_mps`` the axle centre's velocity along the
heading, ``x_m`` its integral (trapezoid per ``advance``), ``s_m`` the profile coordinate under the
axle, ``y_m`` the world Y, ``phi_rel_*`` / ``wheel_rate_rel_*`` the hinge angles and rates (wheel
relative to the body, + forward), accelerations from MuJoCo's last step. Extra: ``slip_r_mps`` /
``slip_l_mps``, the velocity of each tyre's material point at its ground contact, along the heading in
the contact's tangent plane (0 for a rolling wheel on any ground shape, 0 for a tyre in the air; the
analytic plant never slips).

The per-tick Python (the truth and slip above, the explicit friction of each step and the test for holding
it) runs compiled by numba (:mod:`sim_bus.mujoco_truth`, the same arithmetic as the Python kept here for
``jit=False``: the same floats).

``mujoco`` is imported lazily here only (the simulator's ``mujoco`` extra; the firmware never needs
it). Never imports ``firmware_py``.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .plant import Payload, Plant, PlantParams, composite_body
from .terrain import Terrain

__all__ = ["MujocoWorld", "mujoco_available", "DRY_FRICTION", "SOLREF_TIMECONST_S", "SOLIMP"]

DRY_FRICTION = 1.0  # sliding friction coefficient of ground outside any patch (dry asphalt-like)
HOLD_TANH_ARG = 20.0  # |x| >= this: tanh(x) is +-1 to the last bit (from |x| = 19.07 on)
SOLREF_TIMECONST_S = 0.002  # contact time constant (4 steps at 2 kHz; MuJoCo wants >= 2 steps)
SOLIMP = (0.95, 0.99, 0.0005, 0.5, 2.0)  # contact impedance: d0, dwidth, width [m], midpoint, power
BLEND_CHORD_M = 0.02  # longest chord of a slope blend [m]
GROUND_HALF_WIDTH_M = 5.0  # the ground reaches this far to each side of Y = 0 [m]
GROUND_HALF_THICK_M = 0.1  # half thickness of each ground box [m] (> any kerb)
WHEEL_HALF_WIDTH_M = 0.02  # half width of the wheel cylinders [m]
SOLVER_ITERATIONS = 30
PROFILE_STEP_M = 0.005  # resolution of the s <-> X table [m]
START_PENETRATION_M = 1e-6  # the tyres start this far into the ground (about the static penetration)
_TWO_PI = 2.0 * math.pi
SLIP_MPS = 0.05  # a wheel counts as slipping above this |slip| [m/s] (tools.metrics)


def mujoco_available() -> tuple[bool, str]:
    """(True, version) where ``import mujoco`` works, else (False, why)."""
    try:
        import mujoco
    except Exception as e:  # noqa: BLE001 - ImportError, or a broken binary wheel
        return (
            False,
            f"mujoco is not importable ({type(e).__name__}: {e}); pip install 'twip[sim]' (the simulator's extra)",
        )
    return True, mujoco.__version__


def _import_mujoco():
    ok, why = mujoco_available()
    if not ok:
        raise RuntimeError(f"the mujoco world needs the MuJoCo engine: {why}")
    import mujoco

    return mujoco


def lag_gains(lag_s: float, h_s: float) -> tuple[float, float, float]:
    """Gains ``(k_ctrl, k_act, tau_s)`` of the two actuators per wheel that apply, in each MuJoCo step of
    ``h_s``, the exact mean of the plant's first-order lag (time constant ``lag_s``) over that step.

    The plant (per substep j, command c held): ``a_{j+1} = c + (a_j - c) e`` with ``e = exp(-h/lag)``, and
    the substep's torque is the mean ``c + (a_j - c) mf``, ``mf = (lag/h)(1 - e)``. MuJoCo's ``filterexact``
    actuator with ``actearly`` applies ``a_{j+1}`` (its activation after the step); with
    ``a_j = c + (a_{j+1} - c)/e`` the mean is ``c (1 - mf/e) + (mf/e) a_{j+1}``: a ``dyntype="none"``
    actuator of gain ``k_ctrl = 1 - mf/e`` plus a ``filterexact`` one of gain ``k_act = mf/e``, same ctrl.
    ``lag_s = 0``: (1, 0, 0), no lag (the second actuator has no dynamics and no gain)."""
    if lag_s <= 0.0:
        return 1.0, 0.0, 0.0
    e = math.exp(-h_s / lag_s)
    mf = (lag_s / h_s) * (1.0 - e)
    return 1.0 - mf / e, mf / e, float(lag_s)


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _quat_axis(axis: int, ang: float):
    h = 0.5 * ang
    q = [math.cos(h), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(h)
    return tuple(q)


class _Profile:
    """The ground profile: s <-> (X, Z) of the ground surface, friction patches, kerbs, rough stretches."""

    def __init__(self, terrain: Terrain, features: tuple, s_lo: float, s_hi: float) -> None:
        from .scenarios import FrictionPatch, Kerb, Rough

        self.terrain = terrain
        self.patches = [f for f in features if isinstance(f, FrictionPatch)]
        self.kerbs = sorted((f for f in features if isinstance(f, Kerb)), key=lambda k: k.at_m)
        self.rough = [f for f in features if isinstance(f, Rough)]
        n = int(math.ceil((s_hi - s_lo) / PROFILE_STEP_M)) + 1
        s = np.linspace(s_lo, s_hi, n)
        a = np.array([terrain.slope_rad(float(v)) for v in s])
        c = np.cos(a)
        xs = np.concatenate(([0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(s))))
        i0 = int(np.searchsorted(s, 0.0))
        x0 = float(np.interp(0.0, s, xs)) if 0 < i0 < n else 0.0
        self.s = s
        self.x = xs - x0  # X(0) = 0
        self._xl, self._sl = self.x.tolist(), self.s.tolist()
        self.s_lo, self.s_hi = s_lo, s_hi

    def z(self, s: float) -> float:
        h = self.terrain.height_m(s)
        for k in self.kerbs:
            if s >= k.at_m:
                h += k.height_m
        return h

    def x_of(self, s: float) -> float:
        return float(np.interp(s, self.s, self.x))

    def s_of(self, x: float) -> float:
        """``np.interp(x, self.x, self.s)`` (the same arithmetic) by bisection on lists: 0.4 us, not 1.4."""
        xl, sl = self._xl, self._sl
        j = bisect.bisect_right(xl, x) - 1
        if j < 0:
            return sl[0]
        if j >= len(xl) - 1:
            return sl[-1]
        return (sl[j + 1] - sl[j]) / (xl[j + 1] - xl[j]) * (x - xl[j]) + sl[j]

    def cuts(self) -> list[float]:
        """Break points of the ground boxes along s."""
        t = self.terrain
        pts = {self.s_lo, self.s_hi}
        edges = t.edges_m
        for i in range(0, len(edges), 2):
            a, b = edges[i], edges[i + 1]
            m = max(1, int(math.ceil((b - a) / BLEND_CHORD_M))) if b > a else 0
            for j in range(m + 1):
                pts.add(a + (b - a) * j / max(m, 1))
        for p in self.patches:
            pts.update((p.start_m, p.end_m))
        for k in self.kerbs:
            pts.add(k.at_m)
        for r in self.rough:
            pts.update((r.start_m, r.end_m))
        return sorted(v for v in pts if self.s_lo <= v <= self.s_hi)

    def friction(self, s_mid: float, side: str) -> float:
        """Sliding friction at profile position ``s_mid`` on ``side`` ("left": Y > 0, "right": Y < 0)."""
        mu = DRY_FRICTION
        for p in self.patches:  # the last patch listed wins where patches overlap
            if p.start_m <= s_mid < p.end_m and p.side in ("both", side):
                mu = p.mu
        return mu

    def mjcf_ground(self, assets: list[str]) -> list[str]:
        out = []
        cuts = self.cuts()
        ht = GROUND_HALF_THICK_M
        w = GROUND_HALF_WIDTH_M
        for i in range(len(cuts) - 1):
            sa, sb = cuts[i], cuts[i + 1]
            if sb - sa < 1e-9:
                continue
            sm = 0.5 * (sa + sb)
            za = self.z(sa) if not any(k.at_m == sa for k in self.kerbs) else self.z(sa + 1e-9)
            zb = self.z(sb - 1e-9) if any(k.at_m == sb for k in self.kerbs) else self.z(sb)
            xa, xb = self.x_of(sa), self.x_of(sb)
            ang = math.atan2(zb - za, xb - xa)
            half = 0.5 * math.hypot(xb - xa, zb - za)
            # box centre: chord midpoint, one half thickness below along the chord's normal
            cx = 0.5 * (xa + xb) + ht * math.sin(ang)
            cz = 0.5 * (za + zb) - ht * math.cos(ang)
            mur, mul = self.friction(sm, "right"), self.friction(sm, "left")
            sides = [(0.0, w, mur)] if mur == mul else [(-0.5 * w, 0.5 * w, mur), (0.5 * w, 0.5 * w, mul)]
            for cy, hy, mu in sides:
                out.append(
                    f'<geom type="box" size="{half:.9g} {hy:.9g} {ht:.9g}" pos="{cx:.9g} {cy:.9g} {cz:.9g}" '
                    f'euler="0 {-ang:.12g} 0" friction="{mu:.6g} 0 0" priority="1" rgba="0.5 0.5 0.5 1"/>'
                )
        for j, r in enumerate(self.rough):
            nrow = max(2, int(round(GROUND_HALF_WIDTH_M * 0.4 / r.cell_m)) + 1)  # +-1 m across
            ncol = max(2, int(round((r.end_m - r.start_m) / r.cell_m)) + 1)
            rng = np.random.default_rng(r.seed)
            raw = rng.standard_normal((nrow, ncol))
            k = np.array([0.25, 0.5, 0.25])  # two passes of a 3-tap smoother each way: bumps of ~3 cells
            for _ in range(2):
                raw = np.apply_along_axis(lambda v, k=k: np.convolve(v, k, mode="same"), 1, raw)
                raw = np.apply_along_axis(lambda v, k=k: np.convolve(v, k, mode="same"), 0, raw)
            raw -= raw.min()
            raw /= max(raw.max(), 1e-12)
            raw[:, 0] = raw[:, -1] = 0.0  # meets the flat ground at both ends
            data = " ".join(f"{v:.5f}" for v in raw.ravel())
            assets.append(
                f'<hfield name="rough{j}" nrow="{nrow}" ncol="{ncol}" '
                f'size="{0.5 * (r.end_m - r.start_m):.9g} 1.0 {r.amplitude_m:.9g} 0.01" elevation="{data}"/>'
            )
            sm = 0.5 * (r.start_m + r.end_m)
            out.append(
                f'<geom type="hfield" hfield="rough{j}" pos="{self.x_of(sm):.9g} 0 {self.z(sm):.9g}" '
                f'friction="{self.friction(sm, "right"):.6g} 0 0" priority="1" rgba="0.4 0.35 0.3 1"/>'
            )
        return out


class MujocoWorld:
    """The robot in MuJoCo on the scenario's ground (see the module docstring). The plant's interface."""

    def __init__(
        self,
        params: PlantParams | None = None,
        terrain: Terrain | None = None,
        features: tuple = (),
        s_range_m: tuple[float, float] = (-30.0, 120.0),
        timestep_s: float | None = None,
        jit: bool | None = None,
    ) -> None:
        params = PlantParams() if params is None else params
        if not isinstance(params, PlantParams):
            raise TypeError(f"MujocoWorld.params: must be a PlantParams, got {type(params).__name__}")
        self._mj = _import_mujoco()
        self.params = params
        from . import mujoco_truth

        #: the truth per tick by sim_bus.mujoco_truth.truth, compiled (None: where numba is there); False:
        #: the same arithmetic as plain Python here (_update_outputs_py), the same floats
        if jit and not mujoco_truth.JIT:
            raise ValueError("MujocoWorld.jit: the compiled kernel is not available (numba does not import)")
        self.jit = mujoco_truth.JIT if jit is None else bool(jit)
        self._truth = mujoco_truth.truth
        self._friction_forces = mujoco_truth.friction_forces
        self._sat = mujoco_truth.saturated
        self._out = np.zeros(mujoco_truth.N_OUT)
        #: explicit friction re-evaluated every MuJoCo step (True) or once per advance and held (False)
        self.friction_per_step = True
        #: with friction_per_step: one evaluation per advance where every tanh is saturated (``_saturated``:
        #: the same forces as per step, to the last bit); False: every step
        self.hold_saturated_friction = True
        self.held_advances = 0  # advances that held it
        #: MuJoCo's integration blew up (its BADQPOS / BADQVEL / BADQACC warning; it resets its data then):
        #: theta, v and theta' read NaN from there on (a run treats that as a fall), until reset()
        self.unstable = False
        #: MuJoCo's longest step [s]: ``timestep_s``, by default the plant's substep 1 / physics_rate_hz
        #: (0.5 ms; 1 ms changed the contact scenarios' results: docs/worlds.md, Speed and determinism)
        self.timestep_s = 1.0 / params.physics_rate_hz if timestep_s is None else float(timestep_s)
        if not (self.timestep_s > 0.0 and math.isfinite(self.timestep_s)):
            raise ValueError(f"MujocoWorld.timestep_s: must be a finite number > 0, got {timestep_s!r}")
        self.features = tuple(features)
        self.s_range_m = (float(s_range_m[0]), float(s_range_m[1]))
        self._ref = Plant(params, terrain, jit=False)  # equilibrium, composite body (no integration)
        self.terrain = self._ref.terrain
        self.payload = None
        self._cmd_r = self._cmd_l = 0.0
        self._tau_r = self._tau_l = 0.0
        self._build()
        self.reset()

    # -- model ------------------------------------------------------------------------------------
    def mjcf(self) -> str:
        """The MJCF of the current terrain and body (no payload: ``set_payload`` adjusts the body)."""
        p = self.params
        r, d = p.r_wheel_m, p.d_track_m
        h = self.timestep_s
        assets: list[str] = []
        ground = self._profile.mjcf_ground(assets)
        k_ctrl, k_act, tau_lag = lag_gains(p.motor_lag_s, h)
        lag = f'dyntype="filterexact" dynprm="{tau_lag!r}" actearly="true"' if tau_lag > 0.0 else 'dyntype="none"'
        lim = p.motor_torque_limit_nm
        rng = f"{-lim!r} {lim!r}"
        damp = p.axle_viscous_nms_per_rad if p.friction_enabled else 0.0
        tc, dw, ws = SOLREF_TIMECONST_S, WHEEL_HALF_WIDTH_M, " ".join(f"{v:.9g}" for v in SOLIMP)
        wheel = (
            '<body name="wheel_{n}" pos="0 {y:.9g} 0"><joint name="axle_{n}" type="hinge" axis="0 1 0" '
            f'damping="{damp:.9g}"/><inertial pos="0 0 0" mass="{p.m_wheel_kg:.9g}" '
            f'diaginertia="{max(p.k_wheel_kgm2, 1e-9):.9g} {max(p.j_wheel_kgm2, 1e-9):.9g} '
            f'{max(p.k_wheel_kgm2, 1e-9):.9g}"/>'
            f'<geom name="tyre_{{n}}" type="sphere" size="{r:.9g}" group="3" rgba="0 0 0 0"/>'
            f'<geom type="cylinder" size="{r:.9g} {dw:.9g}" euler="1.5707963267948966 0 0" '
            'contype="0" conaffinity="0" mass="0" rgba="0.1 0.1 0.1 1"/></body>'
        )
        return "\n".join(
            [
                '<mujoco model="twip">',
                '<compiler angle="radian" autolimits="true"/>',
                f'<option timestep="{h:.12g}" gravity="0 0 {-p.g_mps2:.9g}" cone="elliptic" solver="Newton" '
                f'iterations="{SOLVER_ITERATIONS}" tolerance="1e-10" integrator="implicitfast"/>',
                f'<default><geom condim="3" solref="{tc:.9g} 1" solimp="{ws}"/></default>',
                "<asset>" + "".join(assets) + "</asset>",
                "<worldbody>",
                *ground,
                '<body name="body" pos="0 0 1"><freejoint name="root"/>',
                '<inertial pos="0 0 0.15" mass="1" diaginertia="1 1 1"/>',
                wheel.format(n="r", y=-0.5 * d),
                wheel.format(n="l", y=0.5 * d),
                "</body>",
                "</worldbody>",
                "<actuator>",
                *(
                    f'<general name="{name}_{n}" joint="axle_{n}" {kind} gainprm="{gain!r}" ctrlrange="{rng}"/>'
                    for name, kind, gain in (("motor", 'dyntype="none"', k_ctrl), ("lag", lag, k_act))
                    for n in ("r", "l")
                ),
                "</actuator>",
                "</mujoco>",
            ]
        )

    def _build(self) -> None:
        mj = self._mj
        self._profile = _Profile(self.terrain, self.features, *self.s_range_m)
        self.model = mj.MjModel.from_xml_string(self.mjcf())
        self.data = mj.MjData(self.model)
        m = self.model
        self._bid = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "body")
        self._wid_r = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "wheel_r")
        self._wid_l = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "wheel_l")
        self._dof_r = int(m.jnt_dofadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "axle_r")])
        self._dof_l = int(m.jnt_dofadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "axle_l")])
        self._qr = int(m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "axle_r")])
        self._ql = int(m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "axle_l")])
        self._gid_r = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "tyre_r")
        self._gid_l = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "tyre_l")
        self._lagged = m.na == 2  # the lag actuators' activations are the applied (lagged) torques
        self._ctrl = self.data.ctrl[0:4]  # motor_r, motor_l, lag_r, lag_l
        # views of the applied forces: the axles' generalized forces, the wheels' forces at their centres
        assert self._dof_l == self._dof_r + 1 and self._wid_l == self._wid_r + 1
        self._qfrc_axles = self.data.qfrc_applied[self._dof_r : self._dof_r + 2]
        self._xfrc_wheels = self.data.xfrc_applied[self._wid_r : self._wid_r + 2, 0:3]
        self._h = float(m.opt.timestep)
        self._qpos, self._qvel, self._qacc = self.data.qpos, self.data.qvel, self.data.qacc  # views, fixed
        self._act = self.data.act
        p = self.params
        self._r, self._hd, self._lim = p.r_wheel_m, 0.5 * p.d_track_m, p.motor_torque_limit_nm
        #: (Tc, 1/eps, 1/eps_v) of the explicit friction; None: friction off
        self._fric = (
            (p.axle_coulomb_nm, 1.0 / p.coulomb_smoothing_radps, 1.0 / p.rolling_smoothing_mps)
            if p.friction_enabled
            else None
        )
        self._y0 = 0.0
        self._contact = self.data.contact
        self._cgeom, self._cframe = self._contact.geom, self._contact.frame  # live views (mujoco 3.x, 4.x)
        # the truth kernel's tables: the profile's X(s), the terrain (sim_bus.kernel's form)
        self._xl_arr = np.ascontiguousarray(self._profile.x, dtype=np.float64)
        self._sl_arr = np.ascontiguousarray(self._profile.s, dtype=np.float64)
        self._edges_arr = np.ascontiguousarray(self.terrain.edges_m, dtype=np.float64)
        self._slopes_arr = np.ascontiguousarray(self.terrain.slopes_rad, dtype=np.float64)
        self._apply_body(self.payload)

    def _set_timestep(self, h_s: float) -> None:
        """MuJoCo's timestep ``h_s`` (an advance of dt in n steps: dt / n, as the plant's substeps) and the
        lag actuators' gains for it (``filterexact`` takes the timestep itself)."""
        k_ctrl, k_act, _ = lag_gains(self.params.motor_lag_s, h_s)
        self.model.opt.timestep = h_s
        self.model.actuator_gainprm[0:4, 0] = (k_ctrl, k_ctrl, k_act, k_act)
        self._h = h_s

    def _apply_body(self, payload: Payload | None) -> None:
        cb = composite_body(self.params, payload)
        self.payload = payload
        self.m_body_kg = cb["m_body_kg"]
        self.com_l_m = cb["com_l_m"]
        self.com_beta_rad = cb["com_beta_rad"]
        self.com_y_m = cb["com_y_m"]
        self.i1_kgm2, self.i2_kgm2, self.i3_kgm2 = cb["i1_kgm2"], cb["i2_kgm2"], cb["i3_kgm2"]
        m, b = self.model, self._bid
        beta = self.com_beta_rad
        m.body_mass[b] = self.m_body_kg
        m.body_ipos[b] = (self.com_l_m * math.sin(beta), self.com_y_m, self.com_l_m * math.cos(beta))
        m.body_iquat[b] = _quat_axis(1, beta)
        m.body_inertia[b] = (self.i1_kgm2, self.i2_kgm2, self.i3_kgm2)
        # mj_setConst computes the model's constants at qpos0 and leaves the data there: the state is
        # put back (before this, a payload put on mid-run teleported the robot to its initial pose)
        d = self.data
        qpos, qvel, act = d.qpos.copy(), d.qvel.copy(), d.act.copy()
        self._mj.mj_setConst(m, d)
        d.qpos[:], d.qvel[:], d.act[:] = qpos, qvel, act
        # rolling resistance: static normal loads per unit cos(alpha), as the plant
        p = self.params
        mtg = (self.m_body_kg + 2.0 * p.m_wheel_kg) * p.g_mps2
        shift = self.m_body_kg * p.g_mps2 * self.com_y_m / p.d_track_m
        crr = p.rolling_resistance if p.friction_enabled else 0.0
        self._n_r0 = crr * max(0.0, 0.5 * mtg - shift)
        self._n_l0 = crr * max(0.0, 0.5 * mtg + shift)

    # -- configuration ----------------------------------------------------------------------------
    def set_terrain(self, terrain: Terrain | None) -> None:
        """Replace the terrain (None = flat): the ground is rebuilt and the robot restarts at rest on it
        at its current profile position (a contact world cannot keep a pose that the new ground cuts)."""
        if terrain is not None and not isinstance(terrain, Terrain):
            raise TypeError(f"MujocoWorld.terrain: must be a Terrain or None, got {type(terrain).__name__}")
        s = getattr(self, "s_m", 0.0)
        self._ref.set_terrain(terrain)
        self.terrain = self._ref.terrain
        self._build()
        self.reset(s_m=s)

    def set_payload(self, payload: Payload | None) -> None:
        """Attach (or with None remove) a payload from now on; the state is kept."""
        if payload is not None and not isinstance(payload, Payload):
            raise TypeError(f"MujocoWorld.payload: must be a Payload or None, got {type(payload).__name__}")
        self._ref.set_payload(payload)
        self._apply_body(payload)
        self._mj.mj_forward(self.model, self.data)
        self._update_outputs(0.0)

    def equilibrium_theta_rad(self, s_m: float = 0.0, psi_rad: float = 0.0) -> float:
        """Static equilibrium pitch from vertical (Eq. 3, the analytic plant's)."""
        return self._ref.equilibrium_theta_rad(s_m, psi_rad)

    # -- state ------------------------------------------------------------------------------------
    def reset(
        self,
        s_m: float = 0.0,
        v_mps: float = 0.0,
        theta_rad: float | None = None,
        psi_rad: float = 0.0,
        theta_rate_rps: float = 0.0,
        yaw_rate_rps: float = 0.0,
    ) -> None:
        """As :meth:`sim_bus.plant.Plant.reset`: the wheels on the ground at ``s_m``, rolling."""
        self._ref.reset(s_m, v_mps, theta_rad, psi_rad, theta_rate_rps, yaw_rate_rps)
        th = self._ref.theta_rad
        mj, m, dd = self._mj, self.model, self.data
        mj.mj_resetData(m, dd)
        w = mj.mjtWarning  # live views of MuJoCo's instability warnings' counts
        self._bad = tuple(dd.warning[int(k)] for k in (w.mjWARN_BADQPOS, w.mjWARN_BADQVEL, w.mjWARN_BADQACC))
        self._bad_seen = sum(b.number for b in self._bad)
        self.unstable = False
        p = self.params
        r = p.r_wheel_m
        a = self.terrain.slope_rad(s_m)
        ths = th + a
        # ground frame N = world rotated by -alpha about Y; heading: psi about N.z; pitch: ths about H.y
        q = _quat_mul(_quat_mul(_quat_axis(1, -a), _quat_axis(2, psi_rad)), _quat_axis(1, ths))
        nz = (-math.sin(a), 0.0, math.cos(a))
        cx, cz = self._profile.x_of(s_m), self._profile.z(s_m)
        rp = r - START_PENETRATION_M  # in contact from the first step (at 0 the first step falls freely)
        dd.qpos[0:3] = (cx + rp * nz[0], 0.0, cz + rp * nz[2])
        dd.qpos[3:7] = q
        ca, sa, cp, sp = math.cos(a), math.sin(a), math.cos(psi_rad), math.sin(psi_rad)
        hx = (ca * cp, sp, sa * cp)  # heading forward in the world
        hy = (-ca * sp, cp, -sa * sp)  # axle (left) in the world
        dd.qvel[0:3] = (v_mps * hx[0], v_mps * hx[1], v_mps * hx[2])
        w_world = [theta_rate_rps * hy[i] + yaw_rate_rps * nz[i] for i in range(3)]
        rot = np.zeros(9)
        mj.mju_quat2Mat(rot, np.asarray(q, dtype=float))
        dd.qvel[3:6] = rot.reshape(3, 3).T @ np.asarray(w_world)  # free joint: body-frame angular velocity
        hdq = 0.5 * p.d_track_m * yaw_rate_rps
        dd.qvel[self._dof_r] = (v_mps + hdq) / r - theta_rate_rps
        dd.qvel[self._dof_l] = (v_mps - hdq) / r - theta_rate_rps
        dd.ctrl[:] = 0.0
        mj.mj_forward(m, dd)
        self._cmd_r = self._cmd_l = 0.0
        self._tau_r = self._tau_l = 0.0
        self.t_s = 0.0
        self.x_m = 0.0
        self.s_m = float(s_m)
        self.psi_rad = float(psi_rad)
        self.theta_rad = th
        self.alpha_rad = a
        self._update_outputs(0.0)
        self.x_m = 0.0
        self.y_m = 0.0
        self._y0 = float(dd.qpos[1])

    def command_torque(self, tau_r_nm: float, tau_l_nm: float) -> None:
        """Torques commanded to the right/left motor drivers [N m] (held until the next command)."""
        tau_r_nm = float(tau_r_nm)
        tau_l_nm = float(tau_l_nm)
        if not (math.isfinite(tau_r_nm) and math.isfinite(tau_l_nm)):
            raise ValueError(f"MujocoWorld.command_torque: torques must be finite, got {tau_r_nm!r}, {tau_l_nm!r}")
        self._cmd_r = tau_r_nm * self.params.torque_scale_r
        self._cmd_l = tau_l_nm * self.params.torque_scale_l

    def advance(self, dt_s: float) -> None:
        """Step MuJoCo ``n = max(1, ceil(dt_s / timestep_s))`` times, each step ``dt_s / n`` long (as the
        plant's substeps are ``dt_s / n``): 4 steps of 0.5 ms per 2 ms tick at the defaults."""
        if not (dt_s > 0.0 and dt_s < math.inf):
            raise ValueError(f"MujocoWorld.advance: dt_s must be a finite number > 0, got {dt_s!r}")
        n = math.ceil(dt_s / self.timestep_s - 1e-9)  # steps of dt / n <= timestep_s (the contact needs it)
        if n < 1:
            n = 1
        h = dt_s / n
        dd = self.data
        mj, m = self._mj, self.model
        lim = self._lim
        cr = max(-lim, min(lim, self._cmd_r))  # the saturation, then the lag (as the plant)
        cl = max(-lim, min(lim, self._cmd_l))
        v0 = self.v_mps
        c = self._ctrl  # motor_r, motor_l, lag_r, lag_l: the lag's exact mean, in MuJoCo
        c[0] = c[2] = cr
        c[1] = c[3] = cl
        if self._h != h:
            self._set_timestep(h)
        if self._fric is None:
            mj.mj_step(m, dd, n)
        else:
            # axle Coulomb -Tc tanh(w/eps) and rolling resistance -Crr N tanh(v/eps_v) along the heading at the
            # hubs, explicit, from each step's start velocities (the wheels' yaw part d/2 psi' held per advance)
            tc, ie, iv = self._fric
            ca = math.cos(self.alpha_rad)
            nr, nl = self._n_r0 * ca, self._n_l0 * ca
            dq = self._hd * self.yaw_rate_rps
            hx0, hx1, hx2 = self._hx
            qv, qa, xf = self._qvel, self._qfrc_axles, self._xfrc_wheels
            dr, dl = self._dof_r, self._dof_l
            tanh, step = math.tanh, mj.mj_step
            # saturated (every tanh at +-1 over the whole advance): one evaluation, n steps in one call
            # friction_per_step False: held over every advance (docs/worlds.md: 0.036 rad instead of 0.006)
            if self.jit:  # the same arithmetic compiled (sim_bus.mujoco_truth): the same forces, the same floats
                ff = self._friction_forces
                if n <= 1 or not self.friction_per_step:
                    hold = n > 1
                elif self.hold_saturated_friction:
                    qa_ = self._qacc
                    hold = self._sat(
                        HOLD_TANH_ARG,
                        self.wheel_rate_rel_r_rps,
                        self.wheel_rate_rel_l_rps,
                        qa_[dr],
                        qa_[dl],
                        self.v_mps,
                        self.xdd_mps2,
                        ie,
                        iv,
                        dq,
                        dt_s,
                    )
                else:
                    hold = False
                for _ in range(1 if hold else n):
                    ff(qv, qa, xf, dr, dl, hx0, hx1, hx2, nr, nl, dq, tc, ie, iv)
                    step(m, dd, n if hold else 1)
                self.held_advances += hold
            else:
                hold = n > 1 and (
                    not self.friction_per_step or (self.hold_saturated_friction and self._saturated(ie, iv, dq, dt_s))
                )
                for _ in range(1 if hold else n):  # element writes: 0.07 us each, a slice write 0.5 to 0.9 us
                    q = qv.tolist()
                    v = q[0] * hx0 + q[1] * hx1 + q[2] * hx2
                    fr = -nr * tanh((v + dq) * iv)
                    fl = -nl * tanh((v - dq) * iv)
                    qa[0] = -tc * tanh(q[dr] * ie)
                    qa[1] = -tc * tanh(q[dl] * ie)
                    xf[0, 0] = fr * hx0
                    xf[0, 1] = fr * hx1
                    xf[0, 2] = fr * hx2
                    xf[1, 0] = fl * hx0
                    xf[1, 1] = fl * hx1
                    xf[1, 2] = fl * hx2
                    step(m, dd, n if hold else 1)
                self.held_advances += hold
        if self._lagged:
            self._tau_r, self._tau_l = self._act.tolist()
        else:
            self._tau_r, self._tau_l = cr, cl
        self.t_s += dt_s
        self._update_outputs(0.0)
        self.x_m += 0.5 * (v0 + self.v_mps) * dt_s

    def _saturated(self, ie: float, iv: float, dq: float, dt_s: float) -> bool:
        """Whether every friction term's tanh argument is beyond ``HOLD_TANH_ARG`` at this advance's start and,
        extrapolated with the last step's accelerations, at its end, on the same side: then tanh is +-1 at
        every step's start and the per-step evaluation gives the same forces to the last bit."""
        x = HOLD_TANH_ARG
        qa = self._qacc.tolist()
        ur, ul = self.wheel_rate_rel_r_rps * ie, self.wheel_rate_rel_l_rps * ie
        er, el = ur + qa[self._dof_r] * ie * dt_s, ul + qa[self._dof_l] * ie * dt_s
        if not ((ur >= x and er >= x) or (ur <= -x and er <= -x)):
            return False
        if not ((ul >= x and el >= x) or (ul <= -x and el <= -x)):
            return False
        v, dv = self.v_mps, self.xdd_mps2 * dt_s
        for u, e in (((v + dq) * iv, (v + dv + dq) * iv), ((v - dq) * iv, (v + dv - dq) * iv)):
            if not ((u >= x and e >= x) or (u <= -x and e <= -x)):
                return False
        return True

    def _slip(self, w0, w1, w2, by0, by1, by2, hx0, hx1, hx2, wr, wl, vx, vy, vz) -> tuple[float, float]:
        """Each tyre's slip [m/s]: the velocity of the tyre's material point at its contact (hub velocity +
        wheel angular velocity x (contact - hub)), its component along the heading in the contact's tangent
        plane; 0 for a tyre without contact (in the air). 0 for a rolling wheel, whatever the ground's shape.
        ``w``: the body's angular velocity, ``by`` its axle, ``hx`` the heading (world); ``wr``, ``wl`` the
        hinge rates; ``v`` the body origin's velocity. A tyre with two contacts (a chord joint, a kerb's
        edge) takes the last one MuJoCo lists."""
        con = self._contact
        geoms = con.geom.tolist()
        nc = len(geoms)
        if nc != self.data.ncon:  # the list held is a live view in mujoco 4.2; where not, a fresh one
            con = self._contact = self.data.contact
            geoms = con.geom.tolist()
            nc = len(geoms)
        if nc == 0:
            return 0.0, 0.0
        frames = con.frame.tolist()
        gr, gl = self._gid_r, self._gid_l
        hd, r = self._hd, self.params.r_wheel_m
        out = [0.0, 0.0]
        for i in range(nc):
            g1, g2 = geoms[i]
            if g1 == gr or g2 == gr:
                k, sd, rate = 0, -hd, wr
            elif g1 == gl or g2 == gl:
                k, sd, rate = 1, hd, wl
            else:
                continue
            fr = frames[i]
            if g1 == gr or g1 == gl:  # the frame's normal points from geom1 to geom2: from the ground to the tyre
                n0, n1, n2 = -fr[0], -fr[1], -fr[2]
            else:
                n0, n1, n2 = fr[0], fr[1], fr[2]
            # hub: the body origin + side d/2 along the axle; its velocity v + w x (hub - origin)
            o0, o1, o2 = sd * by0, sd * by1, sd * by2
            ww0, ww1, ww2 = w0 + rate * by0, w1 + rate * by1, w2 + rate * by2  # the wheel's, in the world
            # contact point velocity: hub velocity + ww x q with q = -r n (contact - hub)
            q0, q1, q2 = -r * n0, -r * n1, -r * n2
            c0 = vx + w1 * o2 - w2 * o1 + ww1 * q2 - ww2 * q1
            c1 = vy + w2 * o0 - w0 * o2 + ww2 * q0 - ww0 * q2
            c2 = vz + w0 * o1 - w1 * o0 + ww0 * q1 - ww1 * q0
            cn = c0 * n0 + c1 * n1 + c2 * n2
            out[k] = (c0 - cn * n0) * hx0 + (c1 - cn * n1) * hx1 + (c2 - cn * n2) * hx2
        return out[0], out[1]

    def _update_outputs(self, _unused: float = 0.0) -> None:
        """Truth in the plant's terms from MuJoCo's state (see the module docstring): one call of the
        compiled :func:`sim_bus.mujoco_truth.truth` (``jit``), else :meth:`_update_outputs_py`, the same
        arithmetic in Python."""
        b = self._bad
        if self.unstable or b[0].number + b[1].number + b[2].number != self._bad_seen:
            # MuJoCo found a non-finite or huge position, velocity or acceleration and reset its data to the
            # initial pose (its warning, logged to MUJOCO_LOG.TXT): the run is over, and the truth says so
            # rather than teleport the robot
            self.unstable = True
            self.theta_rad = self.v_mps = self.theta_rate_rps = math.nan
            return
        if not self.jit:
            self._update_outputs_py()
            return
        nc = self.data.ncon
        if nc != len(self._cgeom):  # the views held are live but of the length they were made with
            con = self._contact = self.data.contact
            self._cgeom, self._cframe = con.geom, con.frame
        out = self._out
        self._truth(
            out,
            self._qpos,
            self._qvel,
            self._qacc,
            self._cgeom,
            self._cframe,
            nc,
            self._xl_arr,
            self._sl_arr,
            self._edges_arr,
            self._slopes_arr,
            self.terrain.transition_m,
            self._r,
            self._hd,
            self.alpha_rad,
            self.psi_rad,
            self.theta_rad,
            self._y0,
            self._qr,
            self._ql,
            self._dof_r,
            self._dof_l,
            self._gid_r,
            self._gid_l,
        )
        (
            self.s_m,
            self.alpha_rad,
            self.psi_rad,
            self.theta_rad,
            self.v_mps,
            self.theta_rate_rps,
            self.yaw_rate_rps,
            self.y_m,
            self.phi_rel_r_rad,
            self.phi_rel_l_rad,
            self.wheel_rate_rel_r_rps,
            self.wheel_rate_rel_l_rps,
            self.slip_r_mps,
            self.slip_l_mps,
            xdd,
            self.thetadd_rps2,
            self.psidd_rps2,
            hx0,
            hx1,
            hx2,
        ) = out.tolist()
        self.xdd_mps2 = self.axle_xdd_mps2 = xdd
        self._hx = (hx0, hx1, hx2)
        self.tau_r_applied_nm = self._tau_r
        self.tau_l_applied_nm = self._tau_l

    def _update_outputs_py(self) -> None:
        """The truth as plain Python (``jit = False``): scalar Python on lists read once (a numpy scalar
        access costs about as much as ten float operations); the arithmetic of the compiled kernel."""
        qp = self._qpos.tolist()
        qv = self._qvel.tolist()
        px, py = qp[0], qp[1]
        qw, qx, qy, qz = qp[3], qp[4], qp[5], qp[6]
        # body axes in the world (columns of the rotation matrix)
        bx0, bx1, bx2 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz), 2.0 * (qx * qz - qw * qy)
        by0, by1, by2 = 2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz + qw * qx)
        bz0, bz1, bz2 = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
        # profile position under the axle: the contact lies r along -N.z from the axle
        s = self._profile.s_of(px + self._r * math.sin(self.alpha_rad))  # alpha_rad: the slope at s_m
        a = self.terrain.slope_rad(s)
        sa, ca = math.sin(a), math.cos(a)
        # slope frame: N.x = (ca, 0, sa), N.z = (-sa, 0, ca); heading frame: axle projected on the slope plane
        k = -by0 * sa + by2 * ca
        hy0, hy1, hy2 = by0 + k * sa, by1, by2 - k * ca
        nh = math.sqrt(hy0 * hy0 + hy1 * hy1 + hy2 * hy2) or 1.0
        hy0, hy1, hy2 = hy0 / nh, hy1 / nh, hy2 / nh
        hx0, hx1, hx2 = hy1 * ca, -hy2 * sa - hy0 * ca, hy1 * sa  # hy x N.z
        self._hx = (hx0, hx1, hx2)
        psi = math.atan2(hx1, hx0 * ca + hx2 * sa)
        d = self.psi_rad - psi
        if d > math.pi or d < -math.pi:  # continuous
            psi += _TWO_PI * round(d / _TWO_PI)
        ths = math.atan2(bz0 * hx0 + bz1 * hx1 + bz2 * hx2, -bz0 * sa + bz2 * ca)
        d = self.theta_rad + a - ths
        if d > math.pi or d < -math.pi:  # continuous, as the plant's
            ths += _TWO_PI * round(d / _TWO_PI)
        # angular velocity: free joint qvel[3:6] is in the body frame; in the world, along H.y and N.z
        wlx, wly, wlz = qv[3], qv[4], qv[5]
        w0 = bx0 * wlx + by0 * wly + bz0 * wlz
        w1 = bx1 * wlx + by1 * wly + bz1 * wlz
        w2 = bx2 * wlx + by2 * wly + bz2 * wlz
        vx, vy, vz = qv[0], qv[1], qv[2]
        self.s_m = s
        self.alpha_rad = a
        self.psi_rad = psi
        self.theta_rad = ths - a
        self.v_mps = vx * hx0 + vy * hx1 + vz * hx2
        self.theta_rate_rps = w0 * hy0 + w1 * hy1 + w2 * hy2
        self.yaw_rate_rps = -w0 * sa + w2 * ca
        self.y_m = py - self._y0
        self.phi_rel_r_rad = qp[self._qr]
        self.phi_rel_l_rad = qp[self._ql]
        wr, wl = qv[self._dof_r], qv[self._dof_l]
        self.wheel_rate_rel_r_rps = wr
        self.wheel_rate_rel_l_rps = wl
        self.slip_r_mps, self.slip_l_mps = self._slip(w0, w1, w2, by0, by1, by2, hx0, hx1, hx2, wr, wl, vx, vy, vz)
        self.tau_r_applied_nm = self._tau_r
        self.tau_l_applied_nm = self._tau_l
        qa = self._qacc.tolist()
        a3, a4, a5 = qa[3], qa[4], qa[5]
        al0 = bx0 * a3 + by0 * a4 + bz0 * a5
        al1 = bx1 * a3 + by1 * a4 + bz1 * a5
        al2 = bx2 * a3 + by2 * a4 + bz2 * a5
        self.xdd_mps2 = qa[0] * hx0 + qa[1] * hx1 + qa[2] * hx2
        self.axle_xdd_mps2 = self.xdd_mps2  # the body frame sits at the axle: the IMU's (sim_bus.sensors)
        self.thetadd_rps2 = al0 * hy0 + al1 * hy1 + al2 * hy2
        self.psidd_rps2 = -al0 * sa + al2 * ca
