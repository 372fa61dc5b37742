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
- motors: a ``general`` actuator per wheel (no actuator dynamics), its command clamped at
  ``motor_torque_limit_nm`` (the saturation) and followed by the plant's first-order lag
  (``motor_lag_s``), computed here per MuJoCo step: each step applies the exact mean of the lagged
  torque over it, as the plant's substeps do. (MuJoCo's own ``filterexact`` applies the filter state at
  the start of each step, a 0.5 ms delay that the unstable pitch amplified into 0.31 rad of open-loop
  difference over 1 s on 10 deg; with this, 0.006 rad: docs/worlds.md.)
- friction as the plant has it: axle viscous friction as joint damping (implicit), axle Coulomb
  ``Tc tanh(w/eps)`` and rolling resistance ``Crr N_i tanh(v_i/eps_v)`` (static loads N_i, as the
  plant) as explicit forces evaluated at the start of each MuJoCo step.
- contact: elliptic friction cones (condim 3, no rolling/torsional friction), Newton solver, timestep
  ``1 / physics_rate_hz``, ``solref = (SOLREF_TIMECONST_S, 1)`` (critically damped, stiff: static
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

``mujoco`` is imported lazily here only (the simulator's ``mujoco`` extra; the firmware never needs
it). Never imports ``firmware_py``.
"""

from __future__ import annotations

import math

import numpy as np

from .plant import Payload, Plant, PlantParams, composite_body
from .terrain import Terrain

__all__ = ["MujocoWorld", "mujoco_available", "DRY_FRICTION", "SOLREF_TIMECONST_S", "SOLIMP"]

DRY_FRICTION = 1.0  # sliding friction coefficient of ground outside any patch (dry asphalt-like)
SOLREF_TIMECONST_S = 0.002  # contact time constant (4 steps at 2 kHz; MuJoCo wants >= 2 steps)
SOLIMP = (0.95, 0.99, 0.0005, 0.5, 2.0)  # contact impedance: d0, dwidth, width [m], midpoint, power
BLEND_CHORD_M = 0.02  # longest chord of a slope blend [m]
GROUND_HALF_WIDTH_M = 5.0  # the ground reaches this far to each side of Y = 0 [m]
GROUND_HALF_THICK_M = 0.1  # half thickness of each ground box [m] (> any kerb)
WHEEL_HALF_WIDTH_M = 0.02  # half width of the wheel cylinders [m]
SOLVER_ITERATIONS = 30
PROFILE_STEP_M = 0.005  # resolution of the s <-> X table [m]
START_PENETRATION_M = 1e-6  # the tyres start this far into the ground (about the static penetration)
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
        return float(np.interp(x, self.x, self.s))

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
    ) -> None:
        params = PlantParams() if params is None else params
        if not isinstance(params, PlantParams):
            raise TypeError(f"MujocoWorld.params: must be a PlantParams, got {type(params).__name__}")
        self._mj = _import_mujoco()
        self.params = params
        self.jit = False
        #: explicit friction re-evaluated every MuJoCo step (True) or once per advance and held (False)
        self.friction_per_step = True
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
        h = 1.0 / p.physics_rate_hz
        assets: list[str] = []
        ground = self._profile.mjcf_ground(assets)
        dyn = 'dyntype="none"'  # the lag is applied in advance(), as the plant's (exact mean per step)
        lim = p.motor_torque_limit_nm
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
                f'<general name="motor_r" joint="axle_r" {dyn} gainprm="1" ctrlrange="{-lim:.9g} {lim:.9g}"/>',
                f'<general name="motor_l" joint="axle_l" {dyn} gainprm="1" ctrlrange="{-lim:.9g} {lim:.9g}"/>',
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
        self._apply_body(self.payload)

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
        self._cmd_r = tau_r_nm
        self._cmd_l = tau_l_nm

    def advance(self, dt_s: float) -> None:
        """Step MuJoCo ``n = max(1, round(dt_s * physics_rate_hz))`` times (its timestep is 1 / rate)."""
        if not (dt_s > 0.0 and dt_s < math.inf):
            raise ValueError(f"MujocoWorld.advance: dt_s must be a finite number > 0, got {dt_s!r}")
        p = self.params
        n = int(round(dt_s * p.physics_rate_hz))
        if n < 1:
            n = 1
        dd = self.data
        mj, m = self._mj, self.model
        lim = p.motor_torque_limit_nm
        cr = max(-lim, min(lim, self._cmd_r))  # the saturation, then the lag (as the plant)
        cl = max(-lim, min(lim, self._cmd_l))
        if p.motor_lag_s > 0.0:
            h = 1.0 / p.physics_rate_hz
            e = math.exp(-h / p.motor_lag_s)
            mf = (p.motor_lag_s / h) * (1.0 - e)
        else:
            e = mf = 0.0
        fric = p.friction_enabled
        if fric:
            tc, inv_ec = p.axle_coulomb_nm, 1.0 / p.coulomb_smoothing_radps
            inv_ev = 1.0 / p.rolling_smoothing_mps
            nr, nl = self._n_r0 * math.cos(self.alpha_rad), self._n_l0 * math.cos(self.alpha_rad)
            hx = self._hx
            hd = 0.5 * p.d_track_m
        qv, qa, xf, ctrl = dd.qvel, dd.qfrc_applied, dd.xfrc_applied, dd.ctrl  # views, fetched once
        dr, dl, br, bl = self._dof_r, self._dof_l, self._wid_r, self._wid_l
        tr, tl = self._tau_r, self._tau_l
        v0 = self.v_mps
        step = mj.mj_step
        if fric:
            hx0, hx1, hx2 = hx
            dq = hd * self.yaw_rate_rps
        per_step = fric and self.friction_per_step
        if fric and not per_step:
            self._friction_forces(qv, qa, xf, dr, dl, br, bl, tc, inv_ec, inv_ev, nr, nl, hx0, hx1, hx2, dq)
        for _ in range(n):
            # each step: the exact mean of the lagged torque over it; explicit friction from the step's start
            ctrl[0] = cr + (tr - cr) * mf
            ctrl[1] = cl + (tl - cl) * mf
            if per_step:
                wr, wl, vx, vy, vz = qv[dr], qv[dl], qv[0], qv[1], qv[2]
                qa[dr] = -tc * math.tanh(wr * inv_ec)
                qa[dl] = -tc * math.tanh(wl * inv_ec)
                v = vx * hx0 + vy * hx1 + vz * hx2
                fr = -nr * math.tanh((v + dq) * inv_ev)
                fl = -nl * math.tanh((v - dq) * inv_ev)
                xf[br, 0] = fr * hx0
                xf[br, 1] = fr * hx1
                xf[br, 2] = fr * hx2
                xf[bl, 0] = fl * hx0
                xf[bl, 1] = fl * hx1
                xf[bl, 2] = fl * hx2
            step(m, dd)
            tr = cr + (tr - cr) * e
            tl = cl + (tl - cl) * e
        self._tau_r, self._tau_l = tr, tl
        self.t_s += dt_s
        self._update_outputs(0.0)
        self.x_m += 0.5 * (v0 + self.v_mps) * dt_s

    @staticmethod
    def _friction_forces(qv, qa, xf, dr, dl, br, bl, tc, inv_ec, inv_ev, nr, nl, hx0, hx1, hx2, dq) -> None:
        """Axle Coulomb and rolling resistance from the current velocities (held until set again)."""
        wr, wl, vx, vy, vz = qv[dr], qv[dl], qv[0], qv[1], qv[2]
        qa[dr] = -tc * math.tanh(wr * inv_ec)
        qa[dl] = -tc * math.tanh(wl * inv_ec)
        v = vx * hx0 + vy * hx1 + vz * hx2
        fr = -nr * math.tanh((v + dq) * inv_ev)
        fl = -nl * math.tanh((v - dq) * inv_ev)
        xf[br, 0] = fr * hx0
        xf[br, 1] = fr * hx1
        xf[br, 2] = fr * hx2
        xf[bl, 0] = fl * hx0
        xf[bl, 1] = fl * hx1
        xf[bl, 2] = fl * hx2

    def _slip(self, w, by, hx, wr, wl, vx, vy, vz) -> tuple[float, float]:
        """Each tyre's slip [m/s]: the velocity of the tyre's material point at its contact (hub velocity +
        wheel angular velocity x (contact - hub)), its component along the heading in the contact's tangent
        plane; 0 for a tyre without contact (in the air). 0 for a rolling wheel, whatever the ground's shape."""
        dd = self.data
        out = [0.0, 0.0]
        hd = 0.5 * self.params.d_track_m
        nc = dd.ncon
        if nc == 0:
            return 0.0, 0.0
        con = dd.contact
        geoms = con.geom.tolist()
        frames = con.frame.tolist()
        for i in range(nc):
            g1, g2 = geoms[i]
            if self._gid_r in (g1, g2):
                k, side, rate = 0, -1.0, wr
            elif self._gid_l in (g1, g2):
                k, side, rate = 1, 1.0, wl
            else:
                continue
            fr = frames[i]
            n = (fr[0], fr[1], fr[2])  # from geom1 to geom2
            if g1 in (self._gid_r, self._gid_l):
                n = (-n[0], -n[1], -n[2])  # from the ground to the tyre
            # hub: the body origin + side d/2 along the axle; its velocity v + w x (hub - origin)
            ox, oy, oz = side * hd * by[0], side * hd * by[1], side * hd * by[2]
            vh = (vx + w[1] * oz - w[2] * oy, vy + w[2] * ox - w[0] * oz, vz + w[0] * oy - w[1] * ox)
            ww = (w[0] + rate * by[0], w[1] + rate * by[1], w[2] + rate * by[2])  # the wheel's, in the world
            r = self.params.r_wheel_m
            q = (-r * n[0], -r * n[1], -r * n[2])  # contact - hub
            vc = (
                vh[0] + ww[1] * q[2] - ww[2] * q[1],
                vh[1] + ww[2] * q[0] - ww[0] * q[2],
                vh[2] + ww[0] * q[1] - ww[1] * q[0],
            )
            vn = vc[0] * n[0] + vc[1] * n[1] + vc[2] * n[2]
            vt = (vc[0] - vn * n[0], vc[1] - vn * n[1], vc[2] - vn * n[2])
            out[k] = vt[0] * hx[0] + vt[1] * hx[1] + vt[2] * hx[2]
        return out[0], out[1]

    def _update_outputs(self, _unused: float) -> None:
        """Truth in the plant's terms from MuJoCo's state (see the module docstring)."""
        dd = self.data
        p = self.params
        qp = dd.qpos.tolist()
        qv = dd.qvel.tolist()
        px, py = qp[0], qp[1]
        qw, qx, qy, qz = qp[3], qp[4], qp[5], qp[6]
        # body axes in the world (columns of the rotation matrix)
        by = (2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz + qw * qx))
        bz = (2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
        bx = (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz), 2.0 * (qx * qz - qw * qy))
        # profile position under the axle: the contact lies r along -N.z from the axle
        r = p.r_wheel_m
        a = self.terrain.slope_rad(self.s_m)
        s = self._profile.s_of(px + r * math.sin(a))
        a = self.terrain.slope_rad(s)
        sa, ca = math.sin(a), math.cos(a)
        nx, nz = (ca, 0.0, sa), (-sa, 0.0, ca)
        # heading frame: axle projected on the slope plane
        k = by[0] * nz[0] + by[2] * nz[2]
        hy = (by[0] - k * nz[0], by[1], by[2] - k * nz[2])
        nh = math.sqrt(hy[0] * hy[0] + hy[1] * hy[1] + hy[2] * hy[2]) or 1.0
        hy = (hy[0] / nh, hy[1] / nh, hy[2] / nh)
        hx = (hy[1] * nz[2] - hy[2] * nz[1], hy[2] * nz[0] - hy[0] * nz[2], hy[0] * nz[1] - hy[1] * nz[0])
        self._hx = hx
        psi = math.atan2(hx[1], hx[0] * nx[0] + hx[2] * nx[2])
        psi += 2.0 * math.pi * round((self.psi_rad - psi) / (2.0 * math.pi))  # continuous
        ths = math.atan2(bz[0] * hx[0] + bz[1] * hx[1] + bz[2] * hx[2], bz[0] * nz[0] + bz[1] * nz[1] + bz[2] * nz[2])
        ths += 2.0 * math.pi * round((self.theta_rad + a - ths) / (2.0 * math.pi))  # continuous, as the plant's
        # angular velocity: free joint qvel[3:6] is in the body frame; express along H.y and N.z
        wlx, wly, wlz = float(qv[3]), float(qv[4]), float(qv[5])
        w = (
            bx[0] * wlx + by[0] * wly + bz[0] * wlz,
            bx[1] * wlx + by[1] * wly + bz[1] * wlz,
            bx[2] * wlx + by[2] * wly + bz[2] * wlz,
        )
        v = float(qv[0]) * hx[0] + float(qv[1]) * hx[1] + float(qv[2]) * hx[2]
        thd = w[0] * hy[0] + w[1] * hy[1] + w[2] * hy[2]
        psid = w[0] * nz[0] + w[2] * nz[2]
        self.s_m = s
        self.alpha_rad = a
        self.psi_rad = psi
        self.theta_rad = ths - a
        self.v_mps = v
        self.theta_rate_rps = thd
        self.yaw_rate_rps = psid
        self.y_m = py - getattr(self, "_y0", 0.0)
        self.phi_rel_r_rad = float(qp[self._qr])
        self.phi_rel_l_rad = float(qp[self._ql])
        wr, wl = float(qv[self._dof_r]), float(qv[self._dof_l])
        self.wheel_rate_rel_r_rps = wr
        self.wheel_rate_rel_l_rps = wl
        self.slip_r_mps, self.slip_l_mps = self._slip(w, by, hx, wr, wl, float(qv[0]), float(qv[1]), float(qv[2]))
        self.tau_r_applied_nm = self._tau_r
        self.tau_l_applied_nm = self._tau_l
        qa = dd.qacc.tolist()
        al = (
            bx[0] * qa[3] + by[0] * qa[4] + bz[0] * qa[5],
            bx[1] * qa[3] + by[1] * qa[4] + bz[1] * qa[5],
            bx[2] * qa[3] + by[2] * qa[4] + bz[2] * qa[5],
        )
        self.xdd_mps2 = float(qa[0] * hx[0] + qa[1] * hx[1] + qa[2] * hx[2])
        self.thetadd_rps2 = float(al[0] * hy[0] + al[1] * hy[1] + al[2] * hy[2])
        self.psidd_rps2 = float(al[0] * nz[0] + al[2] * nz[2])
