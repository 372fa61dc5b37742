"""``firmware_py.design`` (LQR by python-control, checked as the firmware runs it) and ``twip gains``.

The sampled plant of these tests is discretised independently of python-control (scipy's matrix
exponential of the augmented [[A, B], [0, 0]]), and the margins are checked against the closed
loop itself: scale K just beyond a reported gain bound and the sampled loop must turn unstable,
just inside it must not; delay the torque by whole ticks and it must turn unstable at the first
delay past the reported delay margin.
"""

from __future__ import annotations

import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from firmware_py import design as gains
from firmware_py.design import design, design_from_table, linearise
from firmware_py.model import NominalModel
from firmware_py.params import ControllerParams, RobotParams
from tools import cli

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
HEAVY = RobotParams(
    m_body_kg=30,
    m_wheel_kg=3,
    r_wheel_m=0.2,
    d_track_m=0.6,
    l_com_m=0.25,
    i2_kgm2=0.9,
    i1_kgm2=1.1,
    i3_kgm2=0.5,
    j_wheel_kgm2=0.06,
    k_wheel_kgm2=0.03,
)
GAIN_KEYS = ("ki_vel_nm_per_m", "kp_vel_nms_per_m", "kp_pitch_nm_per_rad", "kd_pitch_nms_per_rad")


def zoh_expm(A, B, rate_hz):
    """Ad, Bd of the zero-order hold, from expm([[A, B], [0, 0]] T) (not python-control's c2d)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M / rate_hz)
    return E[:n, :n], E[:n, n:]


def rho(Ad, Bd, K, factor=1.0):
    """Spectral radius of the sampled closed loop with u[k] = -factor K x[k]."""
    return float(np.max(np.abs(np.linalg.eigvals(Ad - factor * Bd @ np.atleast_2d(K)))))


def rho_delayed(Ad, Bd, K, n_ticks):
    """Spectral radius with the torque applied n_ticks late: u[k] = -K x[k - n]."""
    K = np.atleast_2d(K)
    ns = Ad.shape[0]
    N = ns + n_ticks
    F = np.zeros((N, N))
    F[:ns, :ns] = Ad
    F[:ns, N - 1 : N] = Bd  # the oldest torque in the delay line reaches the wheels
    F[ns : ns + 1, :ns] = -K  # the newest torque enters the line
    for i in range(1, n_ticks):
        F[ns + i, ns + i - 1] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(F))))


# -- the design ---------------------------------------------------------------------------------------


def test_continuous_design_reproduces_the_controller_defaults():
    d = design(RobotParams())
    c = ControllerParams()
    assert d.method == "continuous" and d.q == (3.0, 30.0, 300.0, 1.0) and d.r == 1.0
    for k in GAIN_KEYS:
        assert round(d.gains[k], 4) == getattr(c, k), k
    assert round(d.gains["kp_vel_nms_per_m"], 4) == 7.2502
    assert round(d.gains["ki_vel_nm_per_m"], 4) == 1.7321
    assert round(d.gains["kp_pitch_nm_per_rad"], 4) == 43.4475
    assert round(d.gains["kd_pitch_nms_per_rad"], 4) == 6.0752
    # docs/model.md 7.3: -9.352 +- 3.261j, -1.024, -0.331 rad/s
    poles = sorted(d.poles_continuous_radps, key=lambda z: (z.real, z.imag))
    expect = [complex(-9.352, -3.261), complex(-9.352, 3.261), -1.024, -0.331]
    assert np.allclose(poles, expect, atol=1.5e-3)
    assert d.feasible and d.reasons == []


def test_linearise_matches_the_nominal_model_for_any_robot():
    """A, B against central differences of the firmware's nominal model (firmware_py.model), for
    the Table 2 robot, the heavy one and random ones (every RobotParams field drawn)."""
    rng = np.random.default_rng(7)
    robots = [RobotParams(), HEAVY]
    for _ in range(5):
        robots.append(
            RobotParams(
                m_body_kg=rng.uniform(1, 80),
                m_wheel_kg=rng.uniform(0.1, 8),
                l_com_m=rng.uniform(0.03, 0.8),
                d_track_m=rng.uniform(0.1, 1.0),
                r_wheel_m=rng.uniform(0.03, 0.4),
                i1_kgm2=rng.uniform(0.01, 3),
                i2_kgm2=rng.uniform(0.01, 3),
                i3_kgm2=rng.uniform(0.01, 3),
                k_wheel_kgm2=rng.uniform(1e-3, 0.1),
                j_wheel_kgm2=rng.uniform(1e-3, 0.2),
                g_mps2=rng.uniform(1.6, 9.81),
            )
        )
    for p in robots:
        m = NominalModel(p)

        def acc(theta, u, m=m):
            # rows x, theta of M(theta) q'' + N = B tau at x' = theta' = psi' = 0, u = T_R + T_L
            m.update(theta, 0.0, 0.0, 0.0)
            M = np.array([[m.m11, m.m12], [m.m12, m.m22]])
            return np.linalg.solve(M, np.array([m.b_sum_x * u - m.n1, m.b_sum_th * u - m.n2]))

        h = 1e-6
        d_theta = (acc(h, 0.0) - acc(-h, 0.0)) / (2 * h)
        d_u = (acc(0.0, h) - acc(0.0, -h)) / (2 * h)
        A, B = linearise(p)
        np.testing.assert_allclose([A[1, 2], A[3, 2]], d_theta, rtol=1e-6)
        np.testing.assert_allclose([B[1, 0], B[3, 0]], d_u, rtol=1e-6)
        assert A[0, 1] == A[2, 3] == 1.0
        assert np.count_nonzero(A) == 4 and np.count_nonzero(B) == 2


def test_zoh_is_the_matrix_exponential():
    A, B = linearise(HEAVY)
    for rate in (50.0, 500.0):
        Ad, Bd = gains.zoh(A, B, rate)
        Ae, Be = zoh_expm(A, B, rate)
        np.testing.assert_allclose(Ad, Ae, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(Bd, Be, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("robot", [RobotParams(), HEAVY], ids=["table2", "heavy"])
def test_discrete_gains_close_to_continuous_at_500hz(robot):
    """dlqr on the ZOH model at 500 Hz against lqr: within 3 % per gain. Why 3 %: the two differ
    to first order in (closed-loop pole speed) x (period), |s| T = 9.9 rad/s x 2 ms = 2 % for Table 2
    (measured: 2.0 % on ki_vel and kp_vel, 1.3 % on the pitch gains); and the difference is that
    first-order one: ten times the rate, about a tenth of the difference."""
    kc = np.array(design(robot).K)
    kd500 = np.array(design(robot, method="discrete").K)
    kd5k = np.array(design(robot, rate_hz=5000.0, method="discrete").K)
    e500 = np.abs(kd500 - kc) / np.abs(kc)
    e5k = np.abs(kd5k - kc) / np.abs(kc)
    assert np.all(e500 < 0.03), e500
    assert np.all(e500 > 1e-4), e500  # not the same design
    assert np.all((e5k > 0.05 * e500) & (e5k < 0.15 * e500)), e5k / e500


CASES = [
    (RobotParams(), "continuous", 500.0),
    (RobotParams(), "discrete", 500.0),
    (HEAVY, "continuous", 500.0),
    (HEAVY, "discrete", 500.0),
    (RobotParams(), "continuous", 50.0),
]


@pytest.mark.parametrize("robot,method,rate", CASES)
def test_gain_margins_bound_the_sampled_closed_loop(robot, method, rate):
    """K times a factor 0.5 % beyond either reported bound destabilises the sampled loop, 0.5 %
    inside does not (the pendulum needs a minimum gain: the lower bound is a gain reduction)."""
    d = design(robot, rate_hz=rate, method=method)
    m = d.margins
    Ad, Bd = zoh_expm(*linearise(robot), rate)
    K = np.array(d.K)
    assert rho(Ad, Bd, K) < 1.0
    lo, hi = m.gain_reduction_factor, m.gain_margin_factor
    assert 0.0 < lo < 1.0 < hi < math.inf
    assert m.gain_reduction_margin_db == pytest.approx(20 * math.log10(lo))
    assert m.gain_margin_db == pytest.approx(20 * math.log10(hi))
    assert m.gain_reduction_margin_db < 0 < m.gain_margin_db
    assert rho(Ad, Bd, K, lo * 0.995) > 1.0
    assert rho(Ad, Bd, K, lo * 1.005) < 1.0
    assert rho(Ad, Bd, K, hi * 0.995) < 1.0
    assert rho(Ad, Bd, K, hi * 1.005) > 1.0
    assert m.verified
    # python-control's answer (what stability_margins returned for the response) is in the report
    assert lo in m.python_control["gm"]


def test_margin_numbers_of_the_default_design():
    m = design(RobotParams()).margins
    assert m.gain_reduction_factor == pytest.approx(0.37118, abs=1e-5)
    assert m.reduction_crossover_radps == pytest.approx(2.6468, abs=1e-3)
    assert m.gain_margin_factor == pytest.approx(49.855, abs=1e-3)
    assert m.phase_crossover_radps == pytest.approx(math.pi * 500)  # the Nyquist frequency
    assert m.phase_margin_deg == pytest.approx(62.608, abs=1e-3)
    assert m.gain_crossover_radps == pytest.approx(18.794, abs=1e-3)
    assert m.delay_margin_ms == pytest.approx(1000 * math.radians(m.phase_margin_deg) / m.gain_crossover_radps)


@pytest.mark.parametrize("robot", [RobotParams(), HEAVY], ids=["table2", "heavy"])
def test_delay_margin_in_whole_ticks(robot):
    """A torque applied n ticks late: stable for the last n with n T below the delay margin,
    unstable for the first one above (58.1 ms = 29.07 ticks for Table 2: 29 holds, 30 falls)."""
    rate = 500.0
    d = design(robot, rate_hz=rate)
    Ad, Bd = zoh_expm(*linearise(robot), rate)
    n = math.floor(d.margins.delay_margin_ms * rate / 1000.0)
    assert rho_delayed(Ad, Bd, d.K, 1) < 1.0
    assert rho_delayed(Ad, Bd, d.K, n) < 1.0
    assert rho_delayed(Ad, Bd, d.K, n + 1) > 1.0


def test_discrete_poles_and_their_s_equivalents():
    d = design(RobotParams())
    Ad, Bd = zoh_expm(*linearise(), 500.0)
    z = np.linalg.eigvals(Ad - Bd @ np.atleast_2d(d.K))
    assert np.allclose(sorted(d.poles_z, key=lambda v: (v.real, v.imag)), sorted(z, key=lambda v: (v.real, v.imag)))
    assert np.allclose(np.exp(np.array(d.poles_z_as_s_radps) / 500.0), d.poles_z)
    # at 500 Hz the sampled loop is close to the continuous one: slow poles to 1e-3 rad/s, fast to 2 %
    s = sorted(d.poles_z_as_s_radps, key=lambda v: (v.real, v.imag))
    c = sorted(d.poles_continuous_radps, key=lambda v: (v.real, v.imag))
    assert np.allclose(s, c, rtol=0.02, atol=1e-3)
    assert design(RobotParams(), method="discrete").poles_continuous_radps is None


# -- feasibility --------------------------------------------------------------------------------------


def test_heavy_robot_feasible_at_30_nm_not_at_3_nm():
    ok = design(HEAVY, torque_limit_nm=30.0)
    assert ok.feasible and ok.reasons == []
    assert ok.slope_torque_sum_nm == pytest.approx(36 * 9.81 * 0.2 * math.sin(math.radians(10)))
    assert math.degrees(ok.slope_theta_eq_rad) == pytest.approx(9.60, abs=0.01)
    bad = design(HEAVY, torque_limit_nm=3.0)
    assert not bad.feasible
    assert len(bad.reasons) == 1  # the 3 deg lean needs 4.69 N m < 6 N m: only the slope fails
    (reason,) = bad.reasons
    assert "torque limit 3 N m per wheel" in reason and "10 deg slope" in reason
    assert "12.27 N m" in reason and "drives.*.torque_limit_nm" in reason


def test_a_stiff_pitch_weight_cannot_catch_a_lean_within_the_torque_limit():
    d = design(RobotParams(), q=(3, 30, 3e5, 1))
    assert not d.feasible
    assert d.peak_torque_sum_nm >= d.gains["kp_pitch_nm_per_rad"] * math.radians(3)  # the first tick alone
    (reason,) = d.reasons
    assert reason.startswith("the torque limit 12 N m per wheel cannot catch a 3 deg lean: the loop asks")
    assert f"{d.peak_torque_sum_nm:.1f} N m in sum" in reason and "pitch weight" in reason
    # the same design with more torque is fine
    assert design(RobotParams(), q=(3, 30, 3e5, 1), torque_limit_nm=20.0).feasible


def test_peak_torque_of_the_lean_against_a_direct_simulation():
    d = design(HEAVY, torque_limit_nm=30.0)
    Ad, Bd = zoh_expm(*linearise(HEAVY), 500.0)
    K = np.array(d.K)
    x = np.array([0.0, 0.0, math.radians(3), 0.0])
    peak = 0.0
    for _ in range(5000):  # 10 s
        u = -K @ x
        peak = max(peak, abs(u))
        x = Ad @ x + Bd[:, 0] * u
    assert d.peak_torque_sum_nm == pytest.approx(peak, rel=1e-9)


def test_peak_torque_is_the_peak_over_the_whole_response():
    """For the LQR designs the lean's peak is the first tick's; a lightly damped loop (poles placed
    at -0.2 +- 1.5j, -1, -2 rad/s) from 0.2 m off its position peaks 3 s later: the helper must see it."""
    import control

    A, B = linearise()
    Ad, Bd = zoh_expm(A, B, 500.0)
    K = np.atleast_2d(control.place(A, B, [-0.2 + 1.5j, -0.2 - 1.5j, -1.0, -2.0]))
    x0 = np.array([0.2, 0.0, 0.0, 0.0])
    x, peak = x0.copy(), 0.0
    for _ in range(15000):  # 30 s
        u = (-K @ x).item()
        peak = max(peak, abs(u))
        x = Ad @ x + Bd[:, 0] * u
    s = np.log(np.linalg.eigvals(Ad - Bd @ K).astype(complex)) * 500.0
    got = gains._peak_torque_sum(Ad, Bd, K, 500.0, s, x0)
    assert got == pytest.approx(peak, rel=1e-9)
    assert got > 1.5 * abs((K @ x0).item())


def test_too_slow_a_rate_is_an_unstable_sampled_loop():
    d = design(RobotParams(), rate_hz=8.0)
    assert not d.feasible and d.max_abs_z > 1.0
    assert any("|z| = " in r and "8 Hz" in r for r in d.reasons)
    assert d.peak_torque_sum_nm is None  # not evaluated on a diverging loop
    assert design(RobotParams(), rate_hz=8.0, method="discrete").max_abs_z < 1.0  # dlqr stabilises it


def test_gains_outside_the_controllers_ranges_are_not_feasible():
    d = design(RobotParams(), q=(3, 30, 1e9, 1), torque_limit_nm=1000.0)
    assert d.max_abs_z < 1.0 and d.gains["kp_pitch_nm_per_rad"] > 10000.0
    (reason,) = d.reasons
    assert reason.startswith("the gains do not fit the controller: ControllerParams.kp_pitch_nm_per_rad")


def test_an_uncontrollable_pair_is_not_feasible(monkeypatch):
    A, B = linearise()
    B_bad = np.array([[0.0], [1.0], [0.0], [0.0]])  # the torque never reaches the pitch
    monkeypatch.setattr(gains, "linearise", lambda p=None: (A, B_bad))
    d = design(RobotParams())
    assert not d.feasible and d.controllability_rank < 4
    assert d.reasons[0].startswith("(A, B) is not stabilisable: the controllability matrix has rank 2 of 4")


def test_design_from_table_defaults_and_keys():
    d = design_from_table(RobotParams(), {"design": "lqr"}, 500.0, 12.0)
    assert d.gains == design(RobotParams()).gains
    t = design_from_table(HEAVY, {"design": "lqr", "q": [1, 10, 100, 1], "r": 2, "method": "discrete"}, 400.0, 30.0)
    assert t.K == design(HEAVY, 400.0, (1, 10, 100, 1), 2.0, 30.0, "discrete").K
    assert t.rate_hz == 400.0 and t.torque_limit_nm == 30.0


@pytest.mark.parametrize(
    "q", [[1, 2, 3], [1, 2, 3, -1], "3,30,300,1", [1, 2, "x", 4], [1, 2, True, 4], 7, [1, 2, 3, math.nan]]
)
def test_design_from_table_rejects_a_bad_q(q):
    with pytest.raises(ValueError, match=r"^controller\.q: four non-negative numbers"):
        design_from_table(RobotParams(), {"q": q}, 500.0, 12.0)


def test_design_from_table_rejects_bad_r_and_method():
    with pytest.raises(ValueError, match=r"^controller\.r: "):
        design_from_table(RobotParams(), {"r": 0}, 500.0, 12.0)
    with pytest.raises(ValueError, match=r"^controller\.method: one of continuous, discrete"):
        design_from_table(RobotParams(), {"method": "tustin"}, 500.0, 12.0)


# -- twip gains ---------------------------------------------------------------------------------------


def run(capsys, *argv):
    rc = cli.main(["gains", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def snippet(text: str) -> dict:
    """The [controller] snippet of the text output, parsed as TOML."""
    lines = text.splitlines()
    i = lines.index("[controller]")
    block = [lines[i]]
    for line in lines[i + 1 :]:
        if not line.strip():
            break
        block.append(line)
    return tomllib.loads("\n".join(block))["controller"]


def test_cli_text_for_the_default_robot(capsys):
    rc, out, _ = run(capsys)
    assert rc == 0
    lines = out.splitlines()
    assert lines[0] == "robot: Table 2 defaults"
    assert "continuous LQR, implemented at 500 Hz: zero-order hold, one sample per tick" in lines[1]
    d = design(RobotParams())
    got = snippet(out)
    assert set(got) == set(GAIN_KEYS)
    for k in GAIN_KEYS:
        assert got[k] == round(d.gains[k], 4) == getattr(ControllerParams(), k), k
    assert "closed-loop poles, continuous (rad/s): -9.352+-3.261j, -1.024, -0.331" in out
    assert "gain reduction margin" in out and "phase margin: 62.61 deg" in out and "delay margin: 58.14 ms" in out
    assert lines[-1] == "feasible"


def test_cli_snippet_for_other_weights_and_the_discrete_method(capsys):
    rc, out, _ = run(capsys, "--q", "1,10,100,2", "--r", "0.5", "--rate", "250", "--method", "discrete")
    assert rc == 0
    d = design(RobotParams(), rate_hz=250.0, q=(1, 10, 100, 2), r=0.5, method="discrete")
    got = snippet(out)
    for k in GAIN_KEYS:
        assert got[k] == round(d.gains[k], 4)
    assert "discrete LQR on the zero-order-hold model at 250 Hz" in out


def test_cli_exit_1_and_reasons_when_not_feasible(capsys):
    rc, out, _ = run(capsys, "--q", "3,30,300000,1")
    assert rc == 1
    tail = out[out.index("NOT FEASIBLE:") :].splitlines()
    assert tail[1].startswith("  - the torque limit 12 N m per wheel cannot catch a 3 deg lean")
    rc, out, _ = run(capsys, "--q", "3,30,300000,1", "--json")
    assert rc == 1
    j = json.loads(out)
    assert j["feasible"] is False and len(j["reasons"]) == 1


def test_cli_json_keeps_the_old_keys(capsys):
    rc, out, _ = run(capsys, "--q", "10,1,100,1", "--r", "1", "--json")
    assert rc == 0
    j = json.loads(out)
    # docs/model.md 8.3
    assert j["K"] == pytest.approx([-3.1623, -5.7851, -37.194, -5.3512], abs=2e-3)
    assert sorted(j["gains"]) == sorted(GAIN_KEYS) and len(j["poles"]) == 4
    m = j["margins"]
    assert m["verified"] is True and m["gain_reduction_margin_db"] < 0
    for key in ("gain_margin_db", "phase_margin_deg", "gain_crossover_radps", "delay_margin_ms"):
        assert m[key] > 0, key
    assert tomllib.loads(j["toml"])["controller"] == j["gains"]


@pytest.mark.parametrize(
    "argv", [["--q", "1,2,3"], ["--q", "a,b,c,d"], ["--q", "1,2,3,-4"], ["--r", "0"], ["--rate", "-5"]]
)
def test_cli_bad_flags_exit_2(capsys, argv):
    rc, _, err = run(capsys, *argv)
    assert rc == 2 and err.startswith("twip gains: error: --")


class FakeConfig:
    def __init__(self, robot, rate_hz, torque_limit_nm, raw):
        self.robot = robot
        self.controller = ControllerParams(rate_hz=rate_hz, torque_limit_nm=torque_limit_nm)
        self.raw_controller = raw


@pytest.fixture
def fake_robotfile(monkeypatch):
    """tools.robotfile replaced by a stub whose firmware_config returns what the test put in ``files``."""
    files: dict = {}
    mod = types.ModuleType("tools.robotfile")

    class FakeError(ValueError):
        pass

    def firmware_config(path):
        if path not in files:
            raise FakeError(f"{path}: cannot read the file")
        return files[path]

    mod.firmware_config = firmware_config
    monkeypatch.setitem(sys.modules, "tools.robotfile", mod)
    return files


def test_cli_config_heavy_robot_feasible_at_30_nm_and_not_at_3(capsys, fake_robotfile):
    fake_robotfile["heavy.toml"] = FakeConfig(HEAVY, 500.0, 30.0, {"design": "lqr", "q": [3, 30, 300, 1], "r": 1.0})
    fake_robotfile["weak.toml"] = FakeConfig(HEAVY, 500.0, 3.0, {"kp_pitch_nm_per_rad": 80.0})
    rc, out, _ = run(capsys, "--config", "heavy.toml")
    assert rc == 0 and out.splitlines()[0] == "robot: heavy.toml"
    d = design(HEAVY, torque_limit_nm=30.0)
    assert snippet(out) == {k: round(v, 4) for k, v in d.gains.items()}
    assert "torque limit 30 N m per wheel" in out and out.splitlines()[-1] == "feasible"
    rc, out, _ = run(capsys, "--config", "weak.toml")
    assert rc == 1
    assert "NOT FEASIBLE:" in out and "the torque limit 3 N m per wheel cannot hold the robot on a 10 deg slope" in out


def test_cli_config_precedence_flags_then_file_then_defaults(capsys, fake_robotfile):
    fake_robotfile["f.toml"] = FakeConfig(
        RobotParams(), 250.0, 12.0, {"design": "lqr", "q": [1, 10, 100, 1], "r": 2.0, "method": "discrete"}
    )
    fake_robotfile["plain.toml"] = FakeConfig(RobotParams(), 250.0, 12.0, {"mode": "pid"})
    _, out, _ = run(capsys, "--config", "f.toml", "--json")
    j = json.loads(out)
    assert (j["q"], j["r"], j["method"], j["rate_hz"]) == ([1, 10, 100, 1], 2.0, "discrete", 250.0)
    _, out, _ = run(
        capsys, "--config", "f.toml", "--q", "3,30,300,1", "--method", "continuous", "--rate", "500", "--json"
    )
    j = json.loads(out)
    assert (j["q"], j["r"], j["method"], j["rate_hz"]) == ([3, 30, 300, 1], 2.0, "continuous", 500.0)
    _, out, _ = run(capsys, "--config", "plain.toml", "--json")
    j = json.loads(out)
    assert (j["q"], j["r"], j["method"], j["rate_hz"]) == ([3, 30, 300, 1], 1.0, "continuous", 250.0)


def test_cli_config_errors_exit_2_with_the_files_line(capsys, fake_robotfile):
    fake_robotfile["badq.toml"] = FakeConfig(RobotParams(), 500.0, 12.0, {"design": "lqr", "q": [1, 2, 3]})
    rc, _, err = run(capsys, "--config", "badq.toml")
    assert rc == 2 and "controller.q" in err
    rc, _, err = run(capsys, "--config", "missing.toml")
    assert rc == 2 and "missing.toml: cannot read the file" in err


@pytest.mark.skipif(not (ROOT / "examples/table2-twip.toml").exists(), reason="examples/table2-twip.toml absent")
def test_cli_config_with_the_table2_example(capsys):
    rc, out, _ = run(capsys, "--config", str(ROOT / "examples/table2-twip.toml"))
    assert rc == 0
    text = (ROOT / "examples/table2-twip.toml").read_text()
    file_gains = tomllib.loads(text)["controller"]
    got = snippet(out)
    for k in GAIN_KEYS:
        assert got[k] == file_gains.get(k, getattr(ControllerParams(), k)), k


@pytest.mark.skipif(not (ROOT / "examples/heavy-30kg.toml").exists(), reason="examples/heavy-30kg.toml absent")
def test_cli_config_with_the_heavy_example_and_a_weaker_copy(capsys, tmp_path):
    """The file's own design = "lqr" at 30 N m per wheel is feasible; the same file with 3 N m drives
    is refused when the firmware reads it, and ``twip gains`` still reports why (exit 1, not 2)."""
    src = (ROOT / "examples/heavy-30kg.toml").read_text()
    rc, out, _ = run(capsys, "--config", str(ROOT / "examples/heavy-30kg.toml"))
    assert rc == 0
    assert snippet(out) == {k: round(v, 4) for k, v in design(HEAVY, torque_limit_nm=30.0).gains.items()}
    weak = tmp_path / "weak.toml"
    weak.write_text(src.replace("torque_limit_nm = 30.0", "torque_limit_nm = 3.0"))
    rc, out, err = run(capsys, "--config", str(weak))
    assert rc == 1, err
    assert "NOT FEASIBLE:" in out and "the torque limit 3 N m per wheel cannot hold the robot on a 10 deg slope" in out
