"""Independent derivation of the TWIP equations of motion, compared with ``sim_bus.plant``.

Kane's method (Lagrange-d'Alembert projected on independent speeds), written from scratch with
``sympy.physics.vector`` from 3D positions and orientations:

- slope frame N: N.x uphill along the fall line, N.y to its left, N.z the slope normal; the world
  "up" is ``sin(alpha) N.x + cos(alpha) N.z``;
- heading frame H = N rotated by psi about N.z (H.x forward, H.y along the axle to the left);
- body frame Bf = H rotated by ths about H.y (Bf.z is the body axis, + ths = top forward); the
  (composite) body's principal frame C = Bf rotated by beta about Bf.y, the COM at l C.z;
- wheels at -d/2 (right) and +d/2 (left) along H.y, rotated by their absolute spin about H.y.

The no-slip constraints are nonholonomic; they are embedded by writing every velocity in the three
independent speeds [u_x, u_th, u_psi] through the kinematic equations
``S' = u_x cos psi, Y' = u_x sin psi, psi' = u_psi, ths' = u_th, phi_R/L' = (u_x +/- (d/2) u_psi)/r``
(the contact point of each wheel then has zero velocity; asserted below). Nothing here is copied
from docs/model.md's formulas; only its reference numbers are used at the end.
"""

from __future__ import annotations

import math
import random

import pytest
import sympy as sp
from sympy.physics.vector import Point, ReferenceFrame, cross, dot, dynamicsymbols, outer

from sim_bus.plant import Payload, Plant, PlantParams, composite_body, dynamics_terms, input_matrix
from sim_bus.terrain import Terrain

# --------------------------------------------------------------------------------------------
# Symbolic derivation (module scope, once)
# --------------------------------------------------------------------------------------------
_t = dynamicsymbols._t
S, Y, psi, ths, phR, phL = dynamicsymbols("S Y psi ths phR phL")
ux, uth, ups = dynamicsymbols("u_x u_th u_psi")
mB, mw, l, beta, I1, I2, I3, J, K, r, d, g, alpha = sp.symbols("m_B m_w l beta I_1 I_2 I_3 J K r d g alpha", real=True)
TR, TL, fR, fL, FR, FL = sp.symbols("T_R T_L f_R f_L F_R F_L", real=True)  # torques, frictions


def _derive():
    N = ReferenceFrame("N")
    H = N.orientnew("H", "Axis", [psi, N.z])
    Bf = H.orientnew("Bf", "Axis", [ths, H.y])
    C = Bf.orientnew("C", "Axis", [beta, Bf.y])
    WR = H.orientnew("WR", "Axis", [phR, H.y])
    WL = H.orientnew("WL", "Axis", [phL, H.y])
    kd = {
        S.diff(_t): ux * sp.cos(psi),
        Y.diff(_t): ux * sp.sin(psi),
        psi.diff(_t): ups,
        ths.diff(_t): uth,
        phR.diff(_t): (ux + d / 2 * ups) / r,
        phL.diff(_t): (ux - d / 2 * ups) / r,
    }
    speeds = [ux, uth, ups]
    O = Point("O")
    O.set_vel(N, 0)
    P = O.locatenew("P", S * N.x + Y * N.y + r * N.z)  # axle centre
    GB = P.locatenew("GB", l * C.z)  # body COM
    PR = P.locatenew("PR", -d / 2 * H.y)  # right wheel centre
    PL = P.locatenew("PL", d / 2 * H.y)
    up = sp.sin(alpha) * N.x + sp.cos(alpha) * N.z

    def vel(pt):
        return pt.pos_from(O).dt(N).subs(kd)

    def acc_of(v):
        return v.dt(N).subs(kd)

    # contact points must not slip: v_centre + w x (-r N.z) = 0
    for centre, W in ((PR, WR), (PL, WL)):
        vc = vel(centre) + cross(W.ang_vel_in(N).subs(kd), -r * N.z)
        for e in (N.x, N.y, N.z):
            assert sp.simplify(dot(vc, e)) == 0

    # (mass, COM point, frame of angular velocity, central inertia dyadic)
    bodies = [
        (mB, GB, Bf, I1 * outer(C.x, C.x) + I2 * outer(C.y, C.y) + I3 * outer(C.z, C.z)),
        (mw, PR, WR, K * outer(WR.x, WR.x) + J * outer(WR.y, WR.y) + K * outer(WR.z, WR.z)),
        (mw, PL, WL, K * outer(WL.x, WL.x) + J * outer(WL.y, WL.y) + K * outer(WL.z, WL.z)),
    ]
    # torques on the bodies: motors T (wheel) / -T (body); axle friction -f on the wheel / +f on the
    # body; rolling resistance as a ground torque -F r on each wheel (the contact does no work)
    torques = {
        Bf: (-(TR - fR) - (TL - fL)) * H.y,
        WR: (TR - fR - FR * r) * H.y,
        WL: (TL - fL - FL * r) * H.y,
    }
    eqs = [sp.S.Zero] * 3
    for m, pt, frame, inertia in bodies:
        v = vel(pt)
        a = acc_of(v)
        w = frame.ang_vel_in(N).subs(kd)
        wd = acc_of(w)
        h_dot = dot(inertia, wd) + cross(w, dot(inertia, w))
        force = -m * g * up
        for k, u in enumerate(speeds):
            vr = v.diff(u, N)
            wr = w.diff(u, N)
            eqs[k] += dot(force - m * a, vr) + dot(torques[frame] - h_dot, wr)
    # plain symbols for lambdify
    x_d, th_d, ps_d, x_dd, th_dd, ps_dd, q_ths, q_psi, q_r, q_l = sp.symbols(
        "xd thd psd xdd thdd psdd ths_ psi_ phr_ phl_"
    )
    rep = {ux.diff(_t): x_dd, uth.diff(_t): th_dd, ups.diff(_t): ps_dd}
    rep2 = {ux: x_d, uth: th_d, ups: ps_d, ths: q_ths, psi: q_psi, phR: q_r, phL: q_l}
    eqs = [sp.expand(e.subs(rep).subs(rep2)) for e in eqs]
    acc = [x_dd, th_dd, ps_dd]
    E = sp.Matrix(eqs)  # E = -M q'' - c - G + B tau + Q_fric = 0
    Mm = -E.jacobian(acc)
    rest = -E.subs({a: 0 for a in acc})
    zero_in = {TR: 0, TL: 0, fR: 0, fL: 0, FR: 0, FL: 0}
    Gv = rest.subs(zero_in).subs({x_d: 0, th_d: 0, ps_d: 0})
    cv = rest.subs(zero_in) - Gv
    Bm = -rest.jacobian([TR, TL])
    Fm = -rest.jacobian([fR, fL, FR, FL])
    # the wheel spin angles are arguments too: the result must not depend on them (checked by
    # passing random values), as S and Y do not appear at all on a plane
    args = (mB, mw, l, beta, I1, I2, I3, J, K, r, d, g, alpha, q_ths, q_psi, x_d, th_d, ps_d, q_r, q_l)
    return {
        name: sp.lambdify(args, expr.tolist(), "math")
        for name, expr in (("M", Mm), ("c", cv), ("G", Gv), ("B", Bm), ("F", Fm))
    }


_FN = _derive()
_RNG = random.Random(2024)


def _derived(params, ths_, psi_, alpha_, xd, thd, psd, body=None):
    body = body or composite_body(params, None)
    args = (
        body["m_body_kg"],
        params.m_wheel_kg,
        body["com_l_m"],
        body["com_beta_rad"],
        body["i1_kgm2"],
        body["i2_kgm2"],
        body["i3_kgm2"],
        params.j_wheel_kgm2,
        params.k_wheel_kgm2,
        params.r_wheel_m,
        params.d_track_m,
        params.g_mps2,
        alpha_,
        ths_,
        psi_,
        xd,
        thd,
        psd,
        _RNG.uniform(-9, 9),
        _RNG.uniform(-9, 9),
    )
    return {k: [[float(v) for v in row] for row in f(*args)] for k, f in _FN.items()}


def _close(a, b, scale, rel=1e-9):
    return abs(a - b) <= rel * (abs(b) + scale)


def _random_states(n, seed):
    rng = random.Random(seed)
    for _ in range(n):
        yield (
            rng.uniform(-1.2, 1.2),
            rng.uniform(-math.pi, math.pi),
            math.radians(rng.uniform(-20, 20)),
            rng.uniform(-2, 2),
            rng.uniform(-3, 3),
            rng.uniform(-3, 3),
        )


PAYLOADS = [
    None,
    Payload(5.0, forward_m=0.08, lateral_m=0.0, height_m=0.3),
    Payload(3.0, forward_m=-0.05, lateral_m=0.1, height_m=0.2),
]


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("payload", PAYLOADS, ids=["body", "payload_fwd", "payload_back_lat"])
def test_dynamics_terms_match_independent_derivation(payload):
    """GIVEN random states (|alpha| <= 20 deg, any heading) WHEN M, c, G are evaluated by the plant
    module and by the derivation THEN they agree to 1e-9 relative, for the body and composites."""
    p = PlantParams()
    body = composite_body(p, payload)
    kw = dict(
        com_l_m=body["com_l_m"],
        com_beta_rad=body["com_beta_rad"],
        m_body_kg=body["m_body_kg"],
        i1_kgm2=body["i1_kgm2"],
        i2_kgm2=body["i2_kgm2"],
        i3_kgm2=body["i3_kgm2"],
    )
    for state in _random_states(20, seed=hash(str(payload)) & 0xFFFF):
        ref = _derived(p, *state, body=body)
        m, c, gv = dynamics_terms(p, *state, **(kw if payload else {}))
        mscale = max(abs(v) for row in ref["M"] for v in row)
        for i in range(3):
            for j in range(3):
                assert _close(m[i][j], ref["M"][i][j], mscale), ("M", i, j, state)
        cscale = max(abs(row[0]) for row in ref["c"]) + 1.0
        gscale = body["m_body_kg"] * p.g_mps2 * body["com_l_m"]
        for i in range(3):
            assert _close(c[i], ref["c"][i][0], cscale), ("c", i, state)
            assert _close(gv[i], ref["G"][i][0], gscale), ("G", i, state)


def test_input_matrix_matches_derivation():
    p = PlantParams()
    ref = _derived(p, 0.3, 0.7, 0.1, 0.5, 0.2, -0.4)["B"]
    b = input_matrix(p)
    for i in range(3):
        for j in range(2):
            assert _close(b[i][j], ref[i][j], 1.0 / p.r_wheel_m)


@pytest.mark.parametrize("payload", PAYLOADS[:2], ids=["body", "payload_fwd"])
@pytest.mark.parametrize("friction", [False, True])
def test_plant_step_accelerations_match_derivation(payload, friction):
    """The inline step math (block solve, friction, rolling resistance) equals
    q'' = M^-1 (B tau + F [f_R, f_L, F_R, F_L] - c - G) of the derivation, at random states on a
    constant slope."""
    p = PlantParams(friction_enabled=friction, motor_lag_s=0.0)
    rng = random.Random(7)
    for state in _random_states(10, seed=11):
        ths_, psi_, alpha_, xd, thd, psd = state
        plant = Plant(p, Terrain.from_segments([(0.0, math.degrees(alpha_))]))
        plant.set_payload(payload)
        plant.reset(s_m=0.0, v_mps=xd, theta_rad=ths_ - alpha_, psi_rad=psi_, theta_rate_rps=thd, yaw_rate_rps=psd)
        tr, tl = rng.uniform(-5, 5), rng.uniform(-5, 5)
        plant.command_torque(tr, tl)
        plant.tau_r_applied_nm, plant.tau_l_applied_nm = tr, tl
        plant._update_outputs()
        got = (plant.xdd_mps2, plant.thetadd_rps2, plant.psidd_rps2)
        body = composite_body(p, payload)
        ref = _derived(p, *state, body=body)
        # friction laws from the brief, at this state
        hd = p.d_track_m / 2
        w_r = (xd + hd * psd) / p.r_wheel_m - thd
        w_l = (xd - hd * psd) / p.r_wheel_m - thd
        n_wheel = body["m_body_kg"] / 2 + p.m_wheel_kg
        if friction:
            f = [
                p.axle_viscous_nms_per_rad * w + p.axle_coulomb_nm * math.tanh(w / p.coulomb_smoothing_radps)
                for w in (w_r, w_l)
            ]
            shift = body["m_body_kg"] * body["com_y_m"] / p.d_track_m
            loads = [(n_wheel - shift) * p.g_mps2 * math.cos(alpha_), (n_wheel + shift) * p.g_mps2 * math.cos(alpha_)]
            big_f = [
                p.rolling_resistance * n * math.tanh(v / p.rolling_smoothing_mps)
                for n, v in zip(loads, (xd + hd * psd, xd - hd * psd))
            ]
        else:
            f, big_f = [0.0, 0.0], [0.0, 0.0]
        fr_vec = f + big_f
        rhs = [
            ref["B"][i][0] * tr
            + ref["B"][i][1] * tl
            + sum(ref["F"][i][k] * fr_vec[k] for k in range(4))
            - ref["c"][i][0]
            - ref["G"][i][0]
            for i in range(3)
        ]
        m = ref["M"]
        det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
        want = (
            (m[1][1] * rhs[0] - m[0][1] * rhs[1]) / det,
            (m[0][0] * rhs[1] - m[1][0] * rhs[0]) / det,
            rhs[2] / m[2][2],
        )
        assert abs(m[0][2]) + abs(m[1][2]) + abs(m[2][0]) + abs(m[2][1]) < 1e-12
        for gi, wi in zip(got, want):
            assert _close(gi, wi, 1.0), (state, got, want)


# --------------------------------------------------------------------------------------------
# docs/model.md reference numbers, through the plant's own step
# --------------------------------------------------------------------------------------------
def test_m33_at_upright():
    m, _, _ = dynamics_terms(PlantParams(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert m[2][2] == pytest.approx(0.57695, abs=5e-6)


def _accels_after_tiny_step(plant, theta, u):
    plant.reset(theta_rad=theta)
    plant.command_torque(u / 2, u / 2)
    plant.advance(1e-7)  # one substep of 0.1 us: applied torque = command, state ~ unchanged
    return plant.xdd_mps2, plant.thetadd_rps2


def test_flat_linearization_by_finite_differences():
    """x'' = -6.4407 theta + 0.78697 u, theta'' = 59.118 theta - 4.24089 u (docs/model.md)."""
    plant = Plant(PlantParams(friction_enabled=False, motor_lag_s=0.0))
    e = 1e-5
    xp, tp = _accels_after_tiny_step(plant, e, 0.0)
    xm, tm = _accels_after_tiny_step(plant, -e, 0.0)
    assert (xp - xm) / (2 * e) == pytest.approx(-6.4407, rel=2e-5)
    assert (tp - tm) / (2 * e) == pytest.approx(59.118, rel=2e-5)
    xp, tp = _accels_after_tiny_step(plant, 0.0, 1e-3)
    xm, tm = _accels_after_tiny_step(plant, 0.0, -1e-3)
    assert (xp - xm) / 2e-3 == pytest.approx(0.78697, rel=2e-5)
    assert (tp - tm) / 2e-3 == pytest.approx(-4.24089, rel=2e-5)
    # the integrator follows those accelerations: v after 1 ms from rest ~ x'' * 1 ms
    plant.reset(theta_rad=0.0)
    plant.command_torque(0.5, 0.5)
    plant.advance(1e-3)
    assert plant.v_mps == pytest.approx(0.78697e-3, rel=1e-3)


def test_eq3_holding_on_10deg_slope():
    """On a 10 deg slope at theta = 10.590 deg with T_R = T_L = 4.7595/2 N m, accelerations ~ 0."""
    plant = Plant(PlantParams(friction_enabled=False, motor_lag_s=0.0), Terrain.from_segments([(0.0, 10.0)]))
    assert math.degrees(plant.equilibrium_theta_rad()) == pytest.approx(10.590, abs=5e-4)
    plant.reset(theta_rad=math.radians(10.590))
    plant.command_torque(4.7595 / 2, 4.7595 / 2)
    plant.advance(1e-7)
    # sensitivities: 59 rad/s^2 per rad of theta (5e-4 deg rounding -> 5e-4), 4.2 per N m
    assert abs(plant.xdd_mps2) < 1e-3
    assert abs(plant.thetadd_rps2) < 2e-3
    assert abs(plant.psidd_rps2) < 1e-12
    # and it stays there for a second with the holding torque
    p = plant.params
    u_hold = p.r_wheel_m * (p.m_body_kg + 2 * p.m_wheel_kg) * p.g_mps2 * math.sin(math.radians(10.0))
    assert u_hold == pytest.approx(4.7595, abs=1e-4)
    plant.reset()  # theta = exact equilibrium; open loop unstable, so use the exact torque
    plant.command_torque(u_hold / 2, u_hold / 2)
    for _ in range(500):
        plant.advance(0.002)
    assert abs(plant.theta_rad - math.radians(10.590)) < 1e-5
    assert abs(plant.v_mps) < 1e-5
