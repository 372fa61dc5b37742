"""Robustness campaigns: many seeded runs of one scenario over distributions of terrain, payload,
model error, sensor error, motor lag and control delay, each run with every chosen controller.

A spec (TOML, docs/campaign.md) names a base scenario and, in ``[vary]``, a distribution per
quantity. Case ``i`` is drawn from ``numpy.random.default_rng(SeedSequence([seed, i]))`` in the
fixed order of :data:`VARY_KEYS`, so a case depends on the campaign seed and its index alone (not on
the number of runs, the workers or the backend). One *task* is one (case index, controller):
:func:`run_task` is the function both backends (a local process pool, Ray) run, and its row is a
pure function of (spec, index, controller).

Results go to an output directory, one row per finished task, appended and flushed as it finishes
(``runs.jsonl``, ``runs.csv``); ``--resume`` reads ``runs.jsonl`` back, drops a line cut short by a
kill, and runs only the tasks not there. The report (tables, worst runs, frontier, figures) is made
from the rows alone (:func:`report`).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from firmware_py.params import CONTROLLER_NAMES, MODES, ControllerParams
from sim_bus.plant import PlantParams
from sim_bus.scenarios import ALL_BUILDERS, CONTACT_BUILDERS, FrictionPatch, Kerb, PayloadEvent, Rough, Scenario, build
from sim_bus.sensors import SensorParams

from . import metrics as M
from .record import Record

try:  # Python 3.11+
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

WORLDS = ("analytic", "mujoco")

#: [vary] keys, in the order a case draws them: key -> (lowest, highest, kind, what)
VARY_KEYS: dict[str, tuple] = {
    "slope_deg": (-30.0, 30.0, "float", "the ramp's slope, deg (negative: downhill)"),
    "speed_mps": (-3.0, 3.0, "float", "the commanded driving speed, m/s"),
    "ramp_start_m": (0.0, 200.0, "float", "where the ramp begins, m along the profile"),
    "ramp_length_m": (0.5, 200.0, "float", "the ramp's length, m"),
    "payload_kg": (0.0, 20.0, "float", "the payload's mass, kg (0: none)"),
    "payload_forward_m": (-0.5, 0.5, "float", "the payload ahead of the body axis, m"),
    "payload_lateral_m": (-0.5, 0.5, "float", "the payload to the robot's left, m"),
    "payload_height_m": (0.0, 1.0, "float", "the payload above the axle, m"),
    "payload_t_s": (0.0, 600.0, "float", "when the payload is put on, s"),
    "friction": (0.05, 2.0, "float", "ground friction coefficient (MuJoCo world only)"),
    "model_error_m_body_pct": (-80.0, 200.0, "float", "true body mass against the model's, %"),
    "model_error_l_com_pct": (-80.0, 200.0, "float", "true COM height against the model's, %"),
    "model_error_i2_pct": (-80.0, 200.0, "float", "true pitch inertia against the model's, %"),
    "model_error_r_wheel_pct": (-50.0, 100.0, "float", "true wheel radius against the model's, %"),
    "sensor_bias_scale": (0.0, 100.0, "float", "the sensor biases times this (1: sim_bus.sensors defaults)"),
    "sensor_noise_scale": (0.0, 100.0, "float", "the sensor noise std times this (1: defaults)"),
    "motor_lag_s": (0.0, 0.5, "float", "the drives' first-order torque lag, s"),
    "control_delay_s": (0.0, 0.1, "float", "the torque reaches the drives this late, s (whole ticks)"),
    # appended (a case draws the keys above first, so adding keys here leaves every earlier case as it was);
    # a row carries these only where the spec varies them (``row_keys``)
    "slip_threshold_mps": (0.0, 1.0, "float", "the controller's slip hold threshold, m/s (0: off, the default)"),
    "patch_mu": (0.05, 3.0, "float", "the friction of the scenario's own friction patch (MuJoCo world)"),
    "patch_start_m": (-200.0, 200.0, "float", "where that patch begins, m after the ramp's start (or the start)"),
    "patch_length_m": (0.1, 400.0, "float", "that patch's length, m"),
    "kerb_height_m": (-0.08, 0.08, "float", "the kerb scenario's step height, m (MuJoCo world)"),
    "rough_amplitude_m": (0.001, 0.08, "float", "the rough scenario's bump height, m (MuJoCo world)"),
}
#: keys a row carries only where the spec varies them (the rows of a campaign without them stay as they were)
OPTIONAL_ROW_KEYS = (
    "slip_threshold_mps",
    "patch_mu",
    "patch_start_m",
    "patch_length_m",
    "kerb_height_m",
    "rough_amplitude_m",
)
#: the contact-scenario keys and the ground feature each needs in the base scenario
FEATURE_KEYS = {
    "patch_mu": FrictionPatch,
    "patch_start_m": FrictionPatch,
    "patch_length_m": FrictionPatch,
    "kerb_height_m": Kerb,
    "rough_amplitude_m": Rough,
}
MODEL_ERROR_KEYS = ("model_error_m_body_pct", "model_error_l_com_pct", "model_error_i2_pct", "model_error_r_wheel_pct")
#: a case's value of each key when the spec leaves it out (None: the base scenario's own)
DEFAULTS = {
    "slope_deg": None,
    "speed_mps": None,
    "ramp_start_m": None,
    "ramp_length_m": None,
    "payload_kg": 0.0,
    "payload_forward_m": 0.12,
    "payload_lateral_m": 0.0,
    "payload_height_m": 0.25,
    "payload_t_s": 0.0,
    "friction": None,
    "model_error_m_body_pct": 0.0,
    "model_error_l_com_pct": 0.0,
    "model_error_i2_pct": 0.0,
    "model_error_r_wheel_pct": 0.0,
    "sensor_bias_scale": 1.0,
    "sensor_noise_scale": 1.0,
    "motor_lag_s": PlantParams().motor_lag_s,
    "control_delay_s": 0.0,
    "slip_threshold_mps": 0.0,
    "patch_mu": None,
    "patch_start_m": None,
    "patch_length_m": None,
    "kerb_height_m": None,
    "rough_amplitude_m": None,
}
CAMPAIGN_KEYS = ("scenario", "runs", "seed", "controllers", "world", "duration_s", "axle_friction", "model")
#: [campaign] model: the controller's model of each case: the nominal RobotParams, or the one
#: ``twip identify`` fits from the case's own simulated manoeuvres (tools.identify_runs, docs/identify.md)
MODELS = ("nominal", "identified")
FRONTIER_KEYS = ("bin_deg", "success_pct", "min_runs")
#: metrics kept in a row (tools.metrics), and those the tables summarise (median, p95)
ROW_METRICS = (
    "fell",
    "recovered",
    "velocity_rmse_mps",
    "max_velocity_drop_mps",
    "recovery_time_s",
    "standstill_drift_m",
    "steady_pitch_deg",
    "peak_torque_nm",
    "ramp_entry_s",
)
TABLE_METRICS = (
    ("velocity_rmse_mps", "RMSE m/s"),
    ("max_velocity_drop_mps", "drop m/s"),
    ("recovery_time_s", "recover s"),
    ("standstill_drift_m", "drift m"),
)
#: the MuJoCo world's slip metrics (tools.metrics), in a row of a campaign in that world
SLIP_METRICS = ("peak_slip_mps", "slip_time_s")
#: a row's keys where the spec varies none of OPTIONAL_ROW_KEYS, in the analytic world (``row_keys``)
ROW_KEYS = (
    "index",
    "controller",
    "sensor_seed",
    *(k for k in VARY_KEYS if k not in OPTIONAL_ROW_KEYS),
    "max_model_error_pct",
    "success",
    *ROW_METRICS,
    "rerun",
)
#: the test hook: TWIP_CAMPAIGN_RAISE=INDEX or INDEX:CONTROLLER makes that task raise (tests/test_campaign.py)
RAISE_ENV = "TWIP_CAMPAIGN_RAISE"


class SpecError(ValueError):
    """A bad campaign spec: the message names the file and the key."""


# --------------------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class Dist:
    """``const`` (value), ``uniform`` (lo, hi) or ``choice`` (values)."""

    kind: str
    args: tuple

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "const":
            return self.args[0]
        if self.kind == "uniform":
            lo, hi = self.args
            return float(rng.uniform(lo, hi))
        return self.args[int(rng.integers(len(self.args)))]

    def values(self) -> tuple:
        """The extreme values the distribution may give (for the range check)."""
        return self.args


@dataclass(frozen=True)
class Frontier:
    bin_deg: float = 1.0  # the slope bins' width, deg
    success_pct: float = 90.0  # a bin passes with at least this share of successful runs, %
    min_runs: int = 5  # a bin with fewer runs ends the frontier (too few to say)


@dataclass(frozen=True)
class Spec:
    path: str
    scenario: str
    runs: int
    seed: int
    controllers: tuple
    world: str
    duration_s: float | None
    axle_friction: bool | None
    vary: tuple  # ((key, Dist), ...) in VARY_KEYS order
    frontier: Frontier = field(default_factory=Frontier)
    digest: str = ""  # sha256 of the spec file's text
    model: str = "nominal"  # MODELS
    controller: tuple = ()  # ((key, value), ...): ControllerParams fields set for every controller

    def controller_params(self) -> ControllerParams:
        """The controllers' parameters: the defaults with the spec's [controller] table."""
        return ControllerParams(**dict(self.controller))

    def dist(self, key: str) -> Dist | None:
        for k, d in self.vary:
            if k == key:
                return d
        return None


def _err(path, where: str, msg: str) -> SpecError:
    return SpecError(f"{path}: {where}: {msg}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _parse_dist(path, key: str, raw) -> Dist:
    lo, hi, _kind, _what = VARY_KEYS[key]
    where = f"[vary] {key}"
    if _number(raw):
        d = Dist("const", (float(raw),))
    elif isinstance(raw, dict):
        if len(raw) != 1 or next(iter(raw)) not in ("uniform", "choice"):
            raise _err(path, where, f"a number, {{uniform = [lo, hi]}} or {{choice = [a, b, ...]}}; got {raw!r}")
        kind, args = next(iter(raw.items()))
        if not isinstance(args, list) or not all(_number(a) for a in args):
            raise _err(path, where, f"{kind}: a list of numbers, got {args!r}")
        if kind == "uniform":
            if len(args) != 2:
                raise _err(path, where, f"uniform: two numbers [lo, hi], got {args!r}")
            if args[0] > args[1]:
                raise _err(path, where, f"uniform: lo {args[0]} > hi {args[1]}")
        elif len(args) < 1:
            raise _err(path, where, "choice: at least one value")
        d = Dist(kind, tuple(float(a) for a in args))
    else:
        raise _err(path, where, f"a number, {{uniform = [lo, hi]}} or {{choice = [a, b, ...]}}; got {raw!r}")
    bad = [v for v in d.values() if not lo <= v <= hi]
    if bad:
        raise _err(path, where, f"{bad[0]:g} out of range: must be within [{lo:g}, {hi:g}] ({VARY_KEYS[key][3]})")
    return d


def parse_spec(text: str, path="<spec>") -> Spec:
    """The campaign spec in ``text`` (TOML); SpecError naming ``path`` and the key when bad."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not TOML: {e}") from None
    unknown = sorted(set(raw) - {"campaign", "vary", "frontier", "controller"})
    if unknown:
        raise _err(
            path, f"[{unknown[0]}]", "unknown table; the tables are [campaign], [vary], [frontier], [controller]"
        )
    camp = raw.get("campaign", {})
    if not isinstance(camp, dict):
        raise _err(path, "campaign", "must be a table")
    for k in camp:
        if k not in CAMPAIGN_KEYS:
            raise _err(path, f"[campaign] {k}", f"unknown key; known: {', '.join(CAMPAIGN_KEYS)}")
    scenario = camp.get("scenario", "ramp-climb")
    if scenario not in ALL_BUILDERS:
        raise _err(path, "[campaign] scenario", f"unknown scenario {scenario!r}; known: {', '.join(ALL_BUILDERS)}")
    runs = camp.get("runs", 100)
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= 10_000_000:
        raise _err(path, "[campaign] runs", f"an integer >= 1, got {runs!r}")
    seed = camp.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _err(path, "[campaign] seed", f"an integer >= 0, got {seed!r}")
    controllers = camp.get("controllers", list(MODES))
    if not isinstance(controllers, list) or not controllers or any(c not in MODES for c in controllers):
        raise _err(path, "[campaign] controllers", f"a list of {', '.join(MODES)}; got {controllers!r}")
    if len(set(controllers)) != len(controllers):
        raise _err(path, "[campaign] controllers", f"a controller twice: {controllers!r}")
    # a contact scenario's world is the MuJoCo one unless the spec says otherwise (then check_world refuses)
    world = camp.get("world", "mujoco" if scenario in CONTACT_BUILDERS else "analytic")
    if world not in WORLDS:
        raise _err(path, "[campaign] world", f"one of {', '.join(WORLDS)}, got {world!r}")
    duration = camp.get("duration_s")
    if duration is not None and (not _number(duration) or not 0.1 <= duration <= 3600.0):
        raise _err(path, "[campaign] duration_s", f"a number of seconds in [0.1, 3600], got {duration!r}")
    model = camp.get("model", "nominal")
    if model not in MODELS:
        raise _err(path, "[campaign] model", f"one of {', '.join(MODELS)}, got {model!r}")
    axle = camp.get("axle_friction")
    if axle is not None and not isinstance(axle, bool):
        raise _err(path, "[campaign] axle_friction", f"true or false, got {axle!r}")
    vary_raw = raw.get("vary", {})
    if not isinstance(vary_raw, dict):
        raise _err(path, "vary", "must be a table")
    for k in vary_raw:
        if k not in VARY_KEYS:
            raise _err(path, f"[vary] {k}", f"unknown key; known: {', '.join(VARY_KEYS)}")
    vary = tuple((k, _parse_dist(path, k, vary_raw[k])) for k in VARY_KEYS if k in vary_raw)
    fr_raw = raw.get("frontier", {})
    if not isinstance(fr_raw, dict):
        raise _err(path, "frontier", "must be a table")
    for k in fr_raw:
        if k not in FRONTIER_KEYS:
            raise _err(path, f"[frontier] {k}", f"unknown key; known: {', '.join(FRONTIER_KEYS)}")
    fr = Frontier(**fr_raw)
    if not _number(fr.bin_deg) or not 0.1 <= fr.bin_deg <= 30:
        raise _err(path, "[frontier] bin_deg", f"a number in [0.1, 30], got {fr.bin_deg!r}")
    if not _number(fr.success_pct) or not 0 < fr.success_pct <= 100:
        raise _err(path, "[frontier] success_pct", f"a number in (0, 100], got {fr.success_pct!r}")
    if isinstance(fr.min_runs, bool) or not isinstance(fr.min_runs, int) or fr.min_runs < 1:
        raise _err(path, "[frontier] min_runs", f"an integer >= 1, got {fr.min_runs!r}")
    controller = _parse_controller(path, raw.get("controller", {}))
    spec = Spec(
        path=str(path),
        scenario=scenario,
        runs=runs,
        seed=seed,
        controllers=tuple(controllers),
        world=world,
        duration_s=None if duration is None else float(duration),
        axle_friction=axle,
        vary=vary,
        frontier=fr,
        digest=hashlib.sha256(text.encode()).hexdigest(),
        model=model,
        controller=controller,
    )
    check_world(spec)
    base = build(scenario)
    if (spec.dist("ramp_start_m") or spec.dist("ramp_length_m")) and not _one_ramp(base):
        raise _err(path, "[vary] ramp_start_m", f"scenario {scenario!r} has no single ramp to move")
    for key, kind in FEATURE_KEYS.items():
        if spec.dist(key) is not None and not any(isinstance(g, kind) for g in base.ground):
            have = [n for n in CONTACT_BUILDERS if any(isinstance(g, kind) for g in build(n).ground)]
            raise _err(
                path,
                f"[vary] {key}",
                f"scenario {scenario!r} has no {kind.__name__} to change; scenarios with one: {', '.join(have)}",
            )
    return spec


def _parse_controller(path, ctl) -> tuple:
    """[controller]: ControllerParams fields (a robot file's [controller] keys) for every controller
    of the campaign; checked by ControllerParams itself."""
    if not isinstance(ctl, dict):
        raise _err(path, "controller", "must be a table")
    known = {f.name for f in fields(ControllerParams)}
    for k in ctl:
        if k == "mode":
            raise _err(path, "[controller] mode", "the controllers are [campaign] controllers")
        if k in VARY_KEYS:
            raise _err(path, f"[controller] {k}", "a [vary] key: set it there")
        if k not in known:
            raise _err(
                path, f"[controller] {k}", "unknown key; the keys are firmware_py.params.ControllerParams' fields"
            )
    try:
        ControllerParams(**ctl)
    except (TypeError, ValueError) as e:
        raise _err(path, "[controller]", str(e)) from None
    return tuple(sorted(ctl.items()))


def check_world(spec: Spec) -> None:
    """A contact scenario runs in the MuJoCo world only; ``friction`` is the MuJoCo world's ground friction,
    the analytic plant has none to vary."""
    if spec.world != "mujoco" and spec.scenario in CONTACT_BUILDERS:
        raise _err(
            spec.path,
            "[campaign] world",
            f"scenario {spec.scenario!r} has ground only the MuJoCo world has (friction patches, kerbs, rough "
            "ground): world = mujoco",
        )
    if spec.world != "mujoco" and spec.dist("friction") is not None:
        raise _err(
            spec.path,
            "[vary] friction",
            "the ground friction of the MuJoCo world (world = mujoco); the analytic plant rolls without "
            "slip (its axle friction: [campaign] axle_friction = true/false)",
        )


def load_spec(path) -> Spec:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise SpecError(f"{path}: cannot read: {e.strerror}") from None
    return parse_spec(text, path)


def with_overrides(spec: Spec, runs=None, seed=None, controllers=None, world=None) -> Spec:
    """The spec with the command line's --runs/--seed/--controllers/--world."""
    ch = {}
    if runs is not None:
        if runs < 1:
            raise SpecError(f"--runs: at least 1, got {runs}")
        ch["runs"] = int(runs)
    if seed is not None:
        if seed < 0:
            raise SpecError(f"--seed: >= 0, got {seed}")
        ch["seed"] = int(seed)
    if controllers is not None:
        ch["controllers"] = tuple(controllers)
    if world is not None:
        ch["world"] = world
    out = replace(spec, **ch)
    check_world(out)
    return out


# ------------------------------------------------------------------------------------- cases


def _one_ramp(sc: Scenario) -> bool:
    return sc.ramp_start_m is not None and len(sc.terrain) == 3 and sc.terrain[2][1] == 0.0


def draw_case(spec: Spec, index: int) -> dict:
    """Case ``index``: every VARY_KEYS value (DEFAULTS where the spec leaves it) and the sensor
    seed. Drawn from SeedSequence([seed, index]): the sensor seed first, then the keys in order."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, index]))
    case = {"index": index, "sensor_seed": int(rng.integers(2**31))}
    case.update(DEFAULTS)
    for key, dist in spec.vary:
        case[key] = dist.draw(rng)
    return case


def case_scenario(spec: Spec, case: dict) -> Scenario:
    """The Scenario of a case: the base scenario built at the case's slope and speed, its ramp
    moved, the case's payload put on, the campaign's duration."""
    sc = build(spec.scenario, slope_deg=case["slope_deg"], speed_mps=case["speed_mps"], seed=case["sensor_seed"])
    ch = {}
    if spec.duration_s is not None:
        ch["duration_s"] = spec.duration_s
    if spec.axle_friction is not None:
        ch["friction"] = spec.axle_friction
    ground = sc.ground
    if _one_ramp(sc) and (case["ramp_start_m"] is not None or case["ramp_length_m"] is not None):
        start = sc.ramp_start_m if case["ramp_start_m"] is None else case["ramp_start_m"]
        length = sc.ramp_end_m - sc.ramp_start_m if case["ramp_length_m"] is None else case["ramp_length_m"]
        ch.update(
            terrain=((0.0, 0.0), (start, sc.slope_deg), (start + length, 0.0)),
            ramp_start_m=start,
            ramp_end_m=start + length,
        )
        ground = _shifted(ground, start - sc.ramp_start_m)  # a contact scenario's ground moves with its ramp
    ground = _case_ground(ground, case, ch.get("ramp_start_m", sc.ramp_start_m) or 0.0)
    if ground != sc.ground:
        ch["ground"] = ground
    if case["payload_kg"] > 0:
        ev = PayloadEvent(
            case["payload_t_s"],
            case["payload_kg"],
            forward_m=case["payload_forward_m"],
            lateral_m=case["payload_lateral_m"],
            height_m=case["payload_height_m"],
        )
        ch["payload_events"] = (ev,)
    if case["friction"] is not None:
        # the MuJoCo world's ground friction: one patch over the whole profile (parse_spec allows
        # friction only with world = mujoco)
        reach_m = abs(sc.speed_mps) * sc.duration_s + 1000.0
        ch["ground"] = (FrictionPatch(-reach_m, reach_m, case["friction"]), *ground)
    return replace(sc, **ch) if ch else sc


def _shifted(ground: tuple, d_m: float) -> tuple:
    """The ground features moved ``d_m`` along the profile."""
    if d_m == 0.0:
        return ground
    out = []
    for g in ground:
        if isinstance(g, Kerb):
            out.append(replace(g, at_m=g.at_m + d_m))
        else:  # FrictionPatch, Rough
            out.append(replace(g, start_m=g.start_m + d_m, end_m=g.end_m + d_m))
    return tuple(out)


def _case_ground(ground: tuple, case: dict, ramp_start_m: float) -> tuple:
    """The scenario's own ground features with the case's patch friction, start and length (``patch_start_m``
    after ``ramp_start_m``), kerb height and bump height; the keys left None keep the scenario's."""
    mu, ps, pl = case["patch_mu"], case["patch_start_m"], case["patch_length_m"]
    kh, ra = case["kerb_height_m"], case["rough_amplitude_m"]
    if mu is None and ps is None and pl is None and kh is None and ra is None:
        return ground
    out = []
    for g in ground:
        if isinstance(g, FrictionPatch):
            start = g.start_m if ps is None else ramp_start_m + ps
            length = g.end_m - g.start_m if pl is None else pl
            g = replace(g, mu=g.mu if mu is None else mu, start_m=start, end_m=start + length)
        elif isinstance(g, Kerb) and kh is not None:
            g = replace(g, height_m=kh)
        elif isinstance(g, Rough) and ra is not None:
            g = replace(g, amplitude_m=ra)
        out.append(g)
    return tuple(out)


def case_plant(case: dict) -> PlantParams:
    """The true robot: Table 2 with the case's model error and motor lag (the controller keeps
    the nominal RobotParams)."""
    pp = PlantParams()
    f = {k: 1.0 + case[k] / 100.0 for k in MODEL_ERROR_KEYS}
    return replace(
        pp,
        m_body_kg=pp.m_body_kg * f["model_error_m_body_pct"],
        l_com_m=pp.l_com_m * f["model_error_l_com_pct"],
        i2_kgm2=pp.i2_kgm2 * f["model_error_i2_pct"],
        r_wheel_m=pp.r_wheel_m * f["model_error_r_wheel_pct"],
        motor_lag_s=case["motor_lag_s"],
    )


def case_sensors(case: dict) -> SensorParams:
    sp = SensorParams()
    b, n = case["sensor_bias_scale"], case["sensor_noise_scale"]
    return replace(
        sp,
        imu_pitch_bias_rad=sp.imu_pitch_bias_rad * b,
        gyro_bias_rps=sp.gyro_bias_rps * b,
        imu_pitch_noise_rad=sp.imu_pitch_noise_rad * n,
        gyro_noise_rps=sp.gyro_noise_rps * n,
        acc_noise_mps2=sp.acc_noise_mps2 * n,
        wheel_vel_noise_rps=sp.wheel_vel_noise_rps * n,
    )


def mujoco_available() -> bool:
    """True where the MuJoCo world can run (the ``mujoco`` package imports)."""
    from sim_bus.mujoco_world import mujoco_available as available

    return available()[0]


def simulate(
    sc: Scenario,
    mode: str,
    plant_params,
    sensor_params,
    delay_ticks: int = 0,
    world="analytic",
    params=None,
    robot=None,
):
    """One run: :func:`tools.inprocess.run` (the same tick, the same order) with the case's true robot,
    sensors and world, the torques reaching the plant ``delay_ticks`` ticks late; ``params``: the
    controller's ControllerParams (None: the defaults); ``robot``: the controller's model (None: the
    nominal RobotParams)."""
    from .inprocess import run

    return run(
        sc,
        mode,
        params=params,
        sensor_params=sensor_params,
        plant_params=plant_params,
        world=world,
        delay_ticks=delay_ticks,
        robot=robot,
    )


_IDENTIFIED: dict = {}


def identified_robot(spec: Spec, case: dict):
    """The controller's model identified from the case's own simulated manoeuvres (wheels up, stand,
    floor; the case's true robot and sensors, its sensor seed, no payload: the robot identified before
    the run), the scale's true total mass. Kept per process for the case's other controllers."""
    key = (spec.digest, case["index"])
    if key not in _IDENTIFIED:
        from firmware_py.params import RobotParams

        from .identify_runs import identify_simulated

        res, _, _ = identify_simulated(
            case_plant(case), seed=int(case["sensor_seed"]), sensor_params=case_sensors(case)
        )
        _IDENTIFIED.clear()
        _IDENTIFIED[key] = RobotParams(**res.robot)
    return _IDENTIFIED[key]


def judged(rec: Record, case: dict, r_model_m: float | None = None) -> Record:
    """The record the metrics judge: with a wheel-radius error the encoders mis-measure the speed by
    r_true / r_model, so the speed the controller drives at, as it measures it, is v_cmd * r_true /
    r_model; the command column is scaled by that (no controller can see the error without another
    speed sensor; judged against v_cmd itself, |error| > 5 % could never recover). ``r_model_m``: the
    controller's radius (None: the nominal one, whose error the case states)."""
    f = 1.0 + case["model_error_r_wheel_pct"] / 100.0
    if r_model_m is not None:
        f = case_plant(case).r_wheel_m / r_model_m
    if f != 1.0:
        rec.cols["v_cmd_mps"][: rec.n] *= f
    return rec


def _clean(v):
    if isinstance(v, float):
        return float(round(v, 9))
    return v


def row_keys(spec: Spec) -> tuple:
    """The keys of a row of ``spec``: ROW_KEYS, with the OPTIONAL_ROW_KEYS the spec varies after the other
    [vary] keys and, in the MuJoCo world, the slip metrics after the others. An error row adds ``error``."""
    extra = tuple(k for k in OPTIONAL_ROW_KEYS if spec.dist(k) is not None)
    slip = SLIP_METRICS if spec.world == "mujoco" else ()
    i = ROW_KEYS.index("max_model_error_pct")
    j = ROW_KEYS.index("rerun")
    return ROW_KEYS[:i] + extra + ROW_KEYS[i:j] + slip + ROW_KEYS[j:]


def _test_hook(index: int, controller: str) -> None:
    """Raise where ``TWIP_CAMPAIGN_RAISE`` names this task (INDEX, or INDEX:CONTROLLER): the test hook
    that shows an error row (docs/campaign.md). Unset, as always outside the tests: nothing."""
    want = os.environ.get(RAISE_ENV)
    if not want:
        return
    i, _, c = want.partition(":")
    if i.strip() == str(index) and (not c or c.strip() == controller):
        raise RuntimeError(f"{RAISE_ENV}={want}: the test hook made task {index} {controller} raise")


def run_task(spec: Spec, index: int, controller: str) -> dict:
    """One row: case ``index`` run with ``controller``. A pure function of its arguments; an exception
    goes up (:func:`run_task_or_error`, what both backends run, makes it an error row)."""
    _test_hook(index, controller)
    case = draw_case(spec, index)
    sc = case_scenario(spec, case)
    # the spec's [controller] table, with the case's slip hold threshold (a [vary] key)
    params = replace(spec.controller_params(), slip_threshold_mps=case["slip_threshold_mps"])
    delay = int(round(case["control_delay_s"] / params.dt_s))
    robot = identified_robot(spec, case) if spec.model == "identified" else None
    rec = simulate(sc, controller, case_plant(case), case_sensors(case), delay, spec.world, params, robot)
    m = M.compute(judged(rec, case, None if robot is None else robot.r_wheel_m), sc)
    row = {k: _clean(case[k]) for k in ("index", "sensor_seed", *VARY_KEYS)}
    row["controller"] = controller
    # the case as run: the base scenario's own slope and speed where the spec leaves them
    row["slope_deg"] = sc.slope_deg
    row["speed_mps"] = sc.speed_mps
    row["ramp_start_m"] = sc.ramp_start_m
    row["ramp_length_m"] = None if sc.ramp_start_m is None else _clean(sc.ramp_end_m - sc.ramp_start_m)
    row["max_model_error_pct"] = _clean(max(abs(case[k]) for k in MODEL_ERROR_KEYS))
    for k in (*ROW_METRICS, *SLIP_METRICS):
        row[k] = m.get(k)
    # success: no fall and, where there is a ramp, v back within 5 % of the command on it
    row["success"] = bool(not row["fell"] and (sc.ramp_start_m is None or row["recovered"] is True))
    row["rerun"] = rerun_command(spec, index, controller)
    return {k: row.get(k) for k in row_keys(spec)}


def error_row(spec: Spec, index: int, controller: str, error: str) -> dict:
    """The row of a task that raised: its case's keys where they can be drawn, no metrics, ``success``
    false, ``error`` the last line of the traceback and ``rerun`` the command that runs it alone."""
    row: dict = {"index": index, "controller": controller}
    try:
        case = draw_case(spec, index)
        row.update({k: _clean(case[k]) for k in ("sensor_seed", *VARY_KEYS)})
    except Exception:  # noqa: BLE001 - the case itself would not draw: the row says what it can
        pass
    row["success"] = False
    row["rerun"] = rerun_command(spec, index, controller)
    out = {k: row.get(k) for k in row_keys(spec)}
    out["error"] = error
    return out


def last_line(tb: str) -> str:
    """The last non-empty line of a formatted traceback (the exception's type and message)."""
    lines = [ln for ln in tb.strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else "unknown error"


def run_task_or_error(spec: Spec, index: int, controller: str) -> dict:
    """:func:`run_task`, or where it raises its error row (the campaign goes on)."""
    try:
        return run_task(spec, index, controller)
    except Exception:  # noqa: BLE001 - any failure of one run is that run's row, not the campaign's end
        return error_row(spec, index, controller, last_line(traceback.format_exc()))


def is_error(row: dict) -> bool:
    return bool(row.get("error"))


def run_batch(spec: Spec, tasks: list) -> list:
    """Several tasks in one call (a Ray task carries a few runs: less scheduling per run)."""
    return [run_task_or_error(spec, i, c) for i, c in tasks]


def rerun_command(spec: Spec, index: int, controller: str | None = None) -> str:
    cmd = f"twip campaign {spec.path} --seed {spec.seed} --only {index}"
    if controller:
        cmd += f" --controllers {controller}"
    if spec.world != "analytic":
        cmd += f" --world {spec.world}"
    return cmd


# ------------------------------------------------------------------------------------ storage


class Store:
    """The output directory: ``campaign.json`` (what is run), ``runs.jsonl`` and ``runs.csv`` (a row
    per finished task, appended and flushed), at the end ``runs.json`` and the report."""

    def __init__(self, out_dir, spec: Spec, resume: bool, retry_errors: bool = False) -> None:
        self.dir = Path(out_dir)
        self.spec = spec
        self.jsonl = self.dir / "runs.jsonl"
        self.csv = self.dir / "runs.csv"
        self.fields = csv_keys(spec)
        meta = self.meta(spec)
        self.rows: list[dict] = []
        if self.jsonl.exists() and not resume:
            raise SpecError(f"--out {out_dir}: holds a campaign already (runs.jsonl); --resume continues it")
        if resume and self.jsonl.exists():
            old = json.loads((self.dir / "campaign.json").read_text())
            diff = [k for k in ("spec_sha256", "seed", "world", "scenario") if old.get(k) != meta.get(k)]
            if diff:
                raise SpecError(
                    f"--resume: {out_dir} was run with another {', '.join(diff)} "
                    f"({', '.join(f'{k}={old.get(k)!r}' for k in diff)}); choose another --out"
                )
            self.rows = read_rows(self.jsonl)
            if retry_errors:  # the error rows go: their tasks run again
                self.rows = [r for r in self.rows if not is_error(r)]
            # rewrite both files from the whole lines: a line cut short by a kill is dropped
            self._rewrite()
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._rewrite()
        meta["controllers"] = sorted(set(meta["controllers"]) | set(self.done_controllers()))
        (self.dir / "campaign.json").write_text(json.dumps(meta, indent=2) + "\n")
        self._fj = open(self.jsonl, "a")
        self._fc = open(self.csv, "a", newline="")
        self._cw = csv.DictWriter(self._fc, fieldnames=self.fields, extrasaction="ignore")

    @staticmethod
    def meta(spec: Spec) -> dict:
        return {
            "spec": spec.path,
            "spec_sha256": spec.digest,
            "scenario": spec.scenario,
            "seed": spec.seed,
            "runs": spec.runs,
            "controllers": list(spec.controllers),
            "world": spec.world,
            "model": spec.model,
        }

    def done_controllers(self):
        return {r["controller"] for r in self.rows}

    def done(self) -> set:
        return {(r["index"], r["controller"]) for r in self.rows}

    def _rewrite(self) -> None:
        tmp = self.jsonl.with_suffix(".jsonl.tmp")
        with open(tmp, "w") as f:
            for r in self.rows:
                f.write(json.dumps(r) + "\n")
        os.replace(tmp, self.jsonl)
        tmp = self.csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.csv)

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._fj.write(json.dumps(row) + "\n")
        self._fj.flush()
        self._cw.writerow(row)
        self._fc.flush()

    def close(self) -> None:
        self._fj.close()
        self._fc.close()

    def finish(self) -> None:
        rows = sorted(self.rows, key=_row_order)
        (self.dir / "runs.json").write_text(json.dumps(rows, indent=1) + "\n")


def _row_order(r: dict):
    c = r["controller"]
    return (r["index"], MODES.index(c) if c in MODES else 99, c)


def read_rows(path) -> list[dict]:
    """The rows of a runs.jsonl; a last line cut short (a kill mid-write) is left out."""
    rows = []
    with open(path) as f:
        for line in f:
            if not line.endswith("\n"):
                break
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


# ----------------------------------------------------------------------------------- backends


def tasks_of(spec: Spec, done: set = frozenset()) -> list:
    return [(i, c) for i in range(spec.runs) for c in spec.controllers if (i, c) not in done]


def _quiet_worker() -> None:
    """Pool workers leave Ctrl-C to the parent (which cancels the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(spec: Spec, tasks: list, workers: int, on_row, pool: bool = False) -> None:
    """``tasks`` on a process pool of ``workers`` (1 and not ``pool``: in this process);
    ``on_row(row)`` per finished task, in completion order."""
    if workers <= 1 and not pool:
        for i, c in tasks:
            on_row(run_task_or_error(spec, i, c))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("forkserver" if sys.platform != "win32" else "spawn")
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_quiet_worker)
    try:
        pending: dict = {}  # future -> its task
        it = iter(tasks)
        limit = 4 * workers  # in flight: enough to keep the workers busy, few lost to a kill
        for _ in range(limit):
            t = next(it, None)
            if t is None:
                break
            pending[ex.submit(run_task_or_error, spec, *t)] = t
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                i, c = pending.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool:
                    raise  # a worker died (killed, out of memory): the pool is gone, the campaign with it
                except Exception:  # noqa: BLE001 - the task's result did not come back (pickling): its error row
                    row = error_row(spec, i, c, last_line(traceback.format_exc()))
                on_row(row)
                t = next(it, None)
                if t is not None:
                    pending[ex.submit(run_task_or_error, spec, *t)] = t
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def run_ray(spec: Spec, tasks: list, workers: int, on_row, address: str | None = None, batch: int = 4) -> None:
    """The same :func:`run_task` on Ray: an existing cluster at ``address``, else a local one of
    ``workers`` CPUs. Tasks go in batches of ``batch`` runs."""
    try:
        import ray
    except ImportError:
        raise SpecError("--backend ray: Ray is not installed (pip install 'twip[ray]')") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_batch)
        spec_ref = ray.put(spec)
        chunks = [tasks[i : i + batch] for i in range(0, len(tasks), batch)]
        pending = [remote.remote(spec_ref, ch) for ch in chunks]
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                for row in ray.get(ref):
                    on_row(row)
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------------- report


def _pct(values, q):
    return float(np.percentile(values, q)) if values else None


def controller_table(rows: list[dict], controllers) -> list[dict]:
    """Per controller: runs, fell, recovered, success, and median / p95 of the TABLE_METRICS over
    the runs that did not fall."""
    out = []
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c]
        up = [r for r in rs if not r["fell"]]
        entry = {
            "controller": c,
            "runs": len(rs),
            "fell": sum(1 for r in rs if r["fell"]),
            "recovered": sum(1 for r in rs if r["recovered"] is True),
            "success": sum(1 for r in rs if r["success"]),
        }
        for k, _ in TABLE_METRICS:
            vals = [r[k] for r in up if r[k] is not None]
            entry[f"{k}_median"] = None if not vals else round(float(np.median(vals)), 6)
            entry[f"{k}_p95"] = None if not vals else round(_pct(vals, 95), 6)
        out.append(entry)
    return out


def badness(r: dict) -> tuple:
    """Worst first: fell, then never recovered, then the largest velocity RMSE."""
    return (bool(r["fell"]), r["recovered"] is False, r["velocity_rmse_mps"] or 0.0)


def worst_runs(rows: list[dict], spec: Spec, n: int = 10) -> list[dict]:
    ranked = sorted(rows, key=lambda r: (badness(r), -r["index"]), reverse=True)[:n]
    return [{**r, "rerun": rerun_command(spec, r["index"], r["controller"])} for r in ranked]


def slope_bins(rows: list[dict], controllers, bin_deg: float) -> dict:
    """controller -> [(lo, hi, runs, successes)] over the slopes' bins of width bin_deg."""
    return value_bins(rows, controllers, "slope_deg", bin_deg)


#: the model-error bins of the report's success tables, in %
ERROR_BIN_PCT = 10.0
#: the report's success-per-bin tables: the key, its bin width, its label (the slope's bin is the frontier's)
BIN_LABELS = {
    "slope_deg": "slope, deg",
    "model_error_m_body_pct": "body mass error, %",
    "model_error_l_com_pct": "COM height error, %",
    "model_error_i2_pct": "pitch inertia error, %",
    "model_error_r_wheel_pct": "wheel radius error, %",
}


def value_bins(rows: list[dict], controllers, key: str, width: float) -> dict:
    """controller -> [(lo, hi, runs, successes)] over the bins of width ``width`` of ``key``'s
    values (a bin is [lo, hi); the edges are multiples of the width, from the smallest value's bin
    to the largest's)."""
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return {}
    lo = math.floor(min(vals) / width) * width
    hi = max(vals)
    edges = []
    b = lo
    while b <= hi + 1e-12:
        edges.append(b)
        b = round(b + width, 9)
    out = {}
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c and r.get(key) is not None]
        bins = []
        for e in edges:
            inside = [r for r in rs if e <= r[key] < e + width]
            bins.append((e, round(e + width, 9), len(inside), sum(1 for r in inside if r["success"])))
        out[c] = bins
    return out


def success_by_bin(rows: list[dict], controllers, spec: Spec) -> dict:
    """key -> controller -> [{"bin": [lo, hi], "runs", "success"}], for the slope (the frontier's
    bins) and each model-error key the spec varies (bins of ERROR_BIN_PCT): where each controller
    fails, against the terrain and against the robot."""
    keys = [("slope_deg", spec.frontier.bin_deg)] if spec.dist("slope_deg") else []
    keys += [(k, ERROR_BIN_PCT) for k in MODEL_ERROR_KEYS if spec.dist(k) is not None]
    out = {}
    for key, width in keys:
        by = value_bins(rows, controllers, key, width)
        if by:
            out[key] = {
                c: [{"bin": [lo, hi], "runs": n, "success": ok} for lo, hi, n, ok in bins] for c, bins in by.items()
            }
    return out


def format_bins(sb: dict) -> str:
    """The success-per-bin tables: one per key, a row per controller, a column per bin ("ok/runs")."""
    from .legend import controller_name

    out = []
    for key, by in sb.items():
        cols = next(iter(by.values()))
        head = [BIN_LABELS.get(key, key)] + [f"{b['bin'][0]:g}..{b['bin'][1]:g}" for b in cols]
        body = [
            [controller_name(c)] + [f"{b['success']}/{b['runs']}" if b["runs"] else "-" for b in bins]
            for c, bins in by.items()
        ]
        out.append(_table(head, body))
    return "\n\n".join(out)


def frontier(rows: list[dict], controllers, fr: Frontier) -> list[dict]:
    """Per controller, the steepest slope it climbs: the top edge of the last bin of the unbroken
    run of bins, from the shallowest up, each with >= min_runs runs and >= success_pct % success
    (no fall and v back within 5 % of the command on the ramp). None: the first bin fails.
    ``at_least``: no bin failed, the frontier is beyond the spec's steepest slope (a lower bound)."""
    out = []
    for c, bins in slope_bins(rows, controllers, fr.bin_deg).items():
        top, first_fail = None, None
        for lo, hi, n, ok in bins:
            if n >= fr.min_runs and 100.0 * ok / n >= fr.success_pct:
                top = hi
            else:
                first_fail = (lo, hi, n, ok)
                break
        out.append(
            {
                "controller": c,
                "frontier_slope_deg": top,
                "at_least": first_fail is None,
                "first_failing_bin": None
                if first_fail is None
                else {"slope_deg": [first_fail[0], first_fail[1]], "runs": first_fail[2], "success": first_fail[3]},
                "bins": [{"slope_deg": [lo, hi], "runs": n, "success": ok} for lo, hi, n, ok in bins],
            }
        )
    return out


#: bins of a run's friction margin, mu / tan(slope) (the least friction on its way against what standing on
#: its slope needs): (lower edge, upper edge); slope 0 needs none, so its margin is infinite (the last bin)
MARGIN_BINS = ((0.0, 0.8), (0.8, 1.0), (1.0, 1.25), (1.25, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, math.inf))


def least_friction(row: dict) -> float | None:
    """The least sliding friction on a run's way: its ground's (``friction``) and its patch's (``patch_mu``),
    where the row has them (the ground outside a patch is dry, ``sim_bus.mujoco_world.DRY_FRICTION``)."""
    vals = [v for v in (row.get("friction"), row.get("patch_mu")) if v is not None]
    if not vals:
        return None
    if row.get("friction") is None:  # a patch on dry ground
        vals.append(1.0)
    return min(vals)


def friction_margin(row: dict) -> float | None:
    """mu / tan(slope): 1 is the physical limit (below it the robot cannot even stand on its slope)."""
    mu = least_friction(row)
    if mu is None or row.get("slope_deg") is None:
        return None
    t = math.tan(math.radians(abs(row["slope_deg"])))
    return math.inf if t <= 0.0 else mu / t


def _hold_label(row: dict) -> str:
    th = row.get("slip_threshold_mps")
    return "-" if th is None else ("off" if th == 0.0 else f"on {th:g}")


def friction_limit(rows: list[dict], controllers, success_pct: float) -> list[dict]:
    """Per controller (and slip hold, where the spec varies it): runs, falls, successes and the success per
    friction-margin bin (MARGIN_BINS); ``needs_margin``: the lower edge of the unbroken run of bins, from
    the largest margin down, each with >= ``success_pct`` % success (None: the largest fails) -- the
    controller climbs where mu >= needs_margin * tan(slope); the physics allows 1 (standing) and a little
    more (accelerating)."""
    out = []
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c and friction_margin(r) is not None]
        for hold in sorted({_hold_label(r) for r in rs}):
            hs = [r for r in rs if _hold_label(r) == hold]
            bins = []
            for lo, hi in MARGIN_BINS:
                inside = [r for r in hs if lo <= friction_margin(r) < hi or friction_margin(r) == hi == math.inf]
                bins.append(
                    {
                        "margin": [lo, hi],
                        "runs": len(inside),
                        "success": sum(bool(r["success"]) for r in inside),
                        "up": sum(not r["fell"] for r in inside),
                    }
                )
            out.append(
                {
                    "controller": c,
                    "slip_hold": hold,
                    "runs": len(hs),
                    "fell": sum(bool(r["fell"]) for r in hs),
                    "success": sum(bool(r["success"]) for r in hs),
                    "bins": bins,
                    "needs_margin": _lowest_passing(bins, "success", success_pct),
                    "stays_up_margin": _lowest_passing(bins, "up", success_pct),
                }
            )
    return out


def _lowest_passing(bins: list, key: str, pct: float):
    """The lower edge of the unbroken run of bins, from the largest margin down (empty bins passed over),
    each with >= ``pct`` % of its runs ``key``; None where the largest fails."""
    need = None
    for b in reversed(bins):
        if b["runs"] and 100.0 * b[key] / b["runs"] >= pct:
            need = b["margin"][0]
        elif b["runs"]:
            break
    return need


def format_friction_limit(fl: list[dict], success_pct: float) -> str:
    from .legend import controller_name

    def cell(b):
        n = b["runs"]
        return "-" if not n else f"{100.0 * b['success'] / n:.0f}/{100.0 * b['up'] / n:.0f}% of {n}"

    def frm(v):
        return "never" if v is None else f"mu >= {v:g} tan"

    def edge(v):
        return "inf" if v == math.inf else f"{v:g}"

    head = ["controller", "slip hold", "runs", "fell", "success"]
    head += [f"{edge(lo)}-{edge(hi)}" for lo, hi in MARGIN_BINS] + ["succeeds from", "stays up from"]
    body = []
    for e in fl:
        body.append(
            [controller_name(e["controller"]), e["slip_hold"], e["runs"], e["fell"], e["success"]]
            + [cell(b) for b in e["bins"]]
            + [frm(e["needs_margin"]), frm(e.get("stays_up_margin"))]
        )
    return (
        "against the physical limit: success / no fall, % of the runs, by friction margin mu / tan(slope) (mu: the "
        "least friction on the way; 1 is the least on which the robot can stand on its slope):\n"
        + _table(head, body)
        + f"\n(succeeds / stays up from: the lowest margin of the unbroken run of bins, from the largest down, "
        f"each with >= {success_pct:g} % of its runs successful / not fallen; x tan: times tan(slope))"
    )


def _fmt(v, f="{:.3f}"):
    return "-" if v is None else f.format(v)


def _table(head, body) -> str:
    widths = [max(len(str(r[i])) for r in [head] + body) for i in range(len(head))]
    lines = ["  ".join(str(c).rjust(w) for c, w in zip(r, widths)) for r in [head] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_report(rep: dict) -> str:
    from .legend import controller_name

    head = ["controller", "runs", "fell", "recovered", "success"]
    for _, h in TABLE_METRICS:
        head += [f"{h} med", f"{h} p95"]
    body = []
    for e in rep["table"]:
        line = [controller_name(e["controller"]), e["runs"], e["fell"], e["recovered"], e["success"]]
        for k, _ in TABLE_METRICS:
            line += [_fmt(e[f"{k}_median"]), _fmt(e[f"{k}_p95"])]
        body.append(line)
    out = [f"== campaign {rep['spec']} ({rep['scenario']}, seed {rep['seed']}, {rep['world']} world)"]
    if rep.get("controller_params"):
        out.append("controllers' parameters beside the defaults: ")
        out[-1] += ", ".join(f"{k} = {v!r}" for k, v in rep["controller_params"].items())
    out.append(_table(head, body))
    out.append("(fell: |pitch| beyond the tip-over limit; recovered: v back within 5 % of the command on the ramp; ")
    out[-1] += "success: no fall and, on a ramp, recovered; medians and p95 over the runs that did not fall)"
    fr = rep["frontier"]
    if fr:
        p = rep["frontier_rule"]
        out.append(
            f"\nfrontier (steepest slope bin of width {p['bin_deg']:g} deg, from the shallowest up, each with "
            f">= {p['min_runs']} runs and >= {p['success_pct']:g} % success):"
        )
        body = []
        short = False
        for e in fr:
            ff = e["first_failing_bin"]
            short = short or (ff is not None and ff["runs"] < p["min_runs"])
            body.append(
                [
                    controller_name(e["controller"]),
                    (">= " if e.get("at_least") else "") + _fmt(e["frontier_slope_deg"], "{:g} deg")
                    if e["frontier_slope_deg"] is not None
                    else "none",
                    "the spec's slopes end there" if ff is None else stop_reason(ff, p),
                ]
            )
        out.append(_table(["controller", "frontier", "where it ends"], body))
        if short:
            out.append(
                f"(too few runs: a bin with fewer than {p['min_runs']} runs ends the frontier, however they went; "
                "more --runs move it on)"
            )
    if rep.get("success_by_bin"):
        out.append("\nsuccessful runs of the runs in each bin, per controller: against the slope and each model error")
        out.append("(model error: the true robot against the controller's model, %; a bin is [lo, hi))")
        out.append(format_bins(rep["success_by_bin"]))
    out.append("\nten worst runs (fallen first, then never recovered, then the largest v RMSE):")
    body = [
        [
            w["index"],
            controller_name(w["controller"]),
            _fmt(w["slope_deg"], "{:.1f}"),
            _fmt(w["payload_kg"], "{:.1f}"),
            _fmt(w["max_model_error_pct"], "{:.0f}"),
            outcome(w),
            _fmt(w["velocity_rmse_mps"]),
            w["rerun"],
        ]
        for w in rep["worst"]
    ]
    out.append(_table(["#", "controller", "slope", "kg", "err %", "outcome", "RMSE", "re-run"], body))
    out.append(
        "(slope: deg; kg: payload; err %: the largest |model error|; RMSE: speed error on the climb, m/s; "
        "re-run: the case alone)"
    )
    if rep.get("friction_limit"):
        out.append("\n" + format_friction_limit(rep["friction_limit"], rep["frontier_rule"]["success_pct"]))
    n_err = rep.get("errors", 0)
    if n_err:
        out.append(
            f"\nerrors: {n_err} of {rep['rows']} runs raised (error rows, left out of everything above; "
            "--resume --retry-errors runs them again):"
        )
        body = [[e["index"], controller_name(e["controller"]), e["error"], e["rerun"]] for e in rep["error_rows"][:20]]
        out.append(_table(["#", "controller", "error (the traceback's last line)", "re-run"], body))
        if n_err > 20:
            out.append(f"(and {n_err - 20} more: summary.json, error_rows)")
    return "\n".join(out)


def stop_reason(ff: dict, rule: dict) -> str:
    """Why the frontier stops at bin ``ff``: too few runs in it, or too few of them successful."""
    lo, hi = ff["slope_deg"]
    n, ok = ff["runs"], ff["success"]
    where = f"{lo:g}-{hi:g} deg"
    if n < rule["min_runs"]:
        return f"{where}: only {n} runs (fewer than {rule['min_runs']}: too few to say), {ok} of them succeeded"
    return f"{where}: {ok} of {n} runs succeeded ({100.0 * ok / n:.0f} % < {rule['success_pct']:g} %)"


def outcome(row: dict) -> str:
    """A worst run in words: fell (after recovering, when it had), never recovered, recovered."""
    if row["fell"]:
        return "fell after recovering" if row["recovered"] is True else "fell"
    return {True: "recovered", False: "never recovered", None: "-"}[row["recovered"]]


def report(rows: list[dict], spec: Spec, out_dir=None, plots: bool = True) -> dict:
    """The campaign's report from its rows; with ``out_dir``: summary.json, summary.txt, PNGs."""
    ctrls = [c for c in MODES if any(r["controller"] == c for r in rows)]
    errors = [r for r in rows if is_error(r)]
    rows = [r for r in rows if not is_error(r)]  # the tables, frontier and figures: the runs that ran
    rep = {
        "spec": spec.path,
        "scenario": spec.scenario,
        "seed": spec.seed,
        "world": spec.world,
        "controller_params": dict(spec.controller),
        "rows": len(rows) + len(errors),
        "errors": len(errors),
        "error_rows": [
            {"index": r["index"], "controller": r["controller"], "error": r["error"], "rerun": r["rerun"]}
            for r in sorted(errors, key=_row_order)
        ],
        "table": controller_table(rows, ctrls),
        "frontier_rule": {
            "bin_deg": spec.frontier.bin_deg,
            "success_pct": spec.frontier.success_pct,
            "min_runs": spec.frontier.min_runs,
        },
        "frontier": frontier(rows, ctrls, spec.frontier) if spec.dist("slope_deg") else [],
        "success_by_bin": success_by_bin(rows, ctrls, spec),
        "worst": worst_runs(rows, spec),
    }
    if any(friction_margin(r) is not None for r in rows):  # the MuJoCo world's friction varies
        rep["friction_limit"] = friction_limit(rows, ctrls, spec.frontier.success_pct)
    if out_dir is not None:
        d = Path(out_dir)
        if plots and rows:
            rep["plots"] = [str(p) for p in make_plots(rows, ctrls, spec, d, rep["frontier"])]
        (d / "summary.json").write_text(json.dumps(rep, indent=2) + "\n")
        (d / "summary.txt").write_text(format_report(rep) + "\n")
    return rep


def make_plots(rows, ctrls, spec: Spec, out_dir: Path, fr: list) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def success_against(key, xlabel, fname, bin_w, marks=None):
        xs = [r[key] for r in rows if r[key] is not None]
        if not xs or max(xs) - min(xs) < 1e-9:
            return
        fig, ax = plt.subplots(figsize=(7, 4))
        lo = math.floor(min(xs) / bin_w) * bin_w
        edges = np.arange(lo, max(xs) + bin_w, bin_w)
        for c in ctrls:
            rs = [r for r in rows if r["controller"] == c and r[key] is not None]
            cx, cy = [], []
            for e in edges:
                inside = [r for r in rs if e <= r[key] < e + bin_w]
                if inside:
                    cx.append(e + bin_w / 2)
                    cy.append(100.0 * sum(r["success"] for r in inside) / len(inside))
            (line,) = ax.plot(cx, cy, marker="o", ms=3, label=CONTROLLER_NAMES.get(c, c))
            if marks and marks.get(c) is not None:
                ax.axvline(
                    marks[c], color=line.get_color(), ls="--", lw=1, label=f"frontier, {CONTROLLER_NAMES.get(c, c)}"
                )
        if marks:
            ax.axhline(
                spec.frontier.success_pct,
                color="grey",
                ls=":",
                lw=1,
                label=f"{spec.frontier.success_pct:g} % success: a bin's pass mark "
                f"(with >= {spec.frontier.min_runs} runs)",
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success, % of runs")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
        ax.set_title(f"{Path(spec.path).stem}: {len(rows) // max(1, len(ctrls))} cases, seed {spec.seed}")
        fig.tight_layout()
        p = out_dir / fname
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    marks = {e["controller"]: e["frontier_slope_deg"] for e in fr}
    success_against("slope_deg", "slope, deg", "success_vs_slope.png", spec.frontier.bin_deg, marks)
    success_against("max_model_error_pct", "largest |model error|, %", "success_vs_model_error.png", 2.5)
    if any(r["friction"] is not None for r in rows):  # the MuJoCo world's ground friction
        success_against("friction", "ground sliding friction", "success_vs_friction.png", 0.1)
    if any(friction_margin(r) is not None for r in rows):
        paths.append(friction_slope_figure(rows, ctrls, spec, out_dir / "success_vs_friction_slope.png"))
    keys = [k for k, _ in TABLE_METRICS] + ["peak_torque_nm"]
    keys = [k for k in keys if any(r[k] is not None for r in rows)]
    if keys:
        fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.5), squeeze=False)
        for ax, k in zip(axes[0], keys):
            every = [r[k] for r in rows if r[k] is not None and not r["fell"]]
            edges = np.histogram_bin_edges(every, 30) if every else 30  # the same bins for each controller
            for c in ctrls:
                vals = [r[k] for r in rows if r["controller"] == c and r[k] is not None and not r["fell"]]
                if vals:
                    ax.hist(vals, bins=edges, alpha=0.5, label=CONTROLLER_NAMES.get(c, c))
            ax.set_xlabel(k)
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("runs (not fallen)")
        axes[0][0].legend()
        fig.tight_layout()
        p = out_dir / "metric_histograms.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def csv_keys(spec: Spec) -> tuple:
    """The columns of runs.csv: a row's keys and ``error`` (empty but in an error row)."""
    return (*row_keys(spec), "error")


def friction_slope_figure(rows, ctrls, spec: Spec, path: Path) -> Path:
    """Each run at (least friction, slope): a success or a failure, one panel per controller and slip hold,
    with the physical limit mu = tan(slope) drawn in (below it the robot cannot stand on its slope)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    holds = sorted({_hold_label(r) for r in rows if friction_margin(r) is not None})
    fig, axes = plt.subplots(
        len(holds), len(ctrls), figsize=(4.2 * len(ctrls), 3.6 * len(holds)), squeeze=False, sharex=True, sharey=True
    )
    mus = [least_friction(r) for r in rows if friction_margin(r) is not None]
    mu_line = np.linspace(0.0, max(mus) * 1.05, 200)
    for i, hold in enumerate(holds):
        for j, c in enumerate(ctrls):
            ax = axes[i][j]
            rs = [r for r in rows if r["controller"] == c and _hold_label(r) == hold and friction_margin(r) is not None]
            for ok, mk, col, lab in ((True, "o", "tab:green", "success"), (False, "x", "tab:red", "failure")):
                pts = [(least_friction(r), r["slope_deg"]) for r in rs if bool(r["success"]) == ok]
                if pts:
                    ax.scatter(*zip(*pts), marker=mk, s=12, color=col, label=f"{lab} ({len(pts)})", lw=1)
            ax.plot(mu_line, np.degrees(np.arctan(mu_line)), "k--", lw=1.2, label="mu = tan(slope): the physical limit")
            ax.set_title(f"{CONTROLLER_NAMES.get(c, c)}, slip hold {hold}", fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="lower right")
            if i == len(holds) - 1:
                ax.set_xlabel("least ground friction on the way (mu)")
            if j == 0:
                ax.set_ylabel("slope, deg")
    slopes = [r["slope_deg"] for r in rows if friction_margin(r) is not None]
    axes[0][0].set_ylim(min(0.0, min(slopes)), max(slopes) * 1.05)
    fig.suptitle(f"{Path(spec.path).stem}: {len({r['index'] for r in rows})} cases, seed {spec.seed}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rows_csv(rows: list[dict], spec: Spec | None = None) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=ROW_KEYS if spec is None else csv_keys(spec), extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


# ------------------------------------------------------------------------------------ driver


def run_campaign(
    spec: Spec,
    out_dir,
    backend="local",
    workers=1,
    address=None,
    resume=False,
    progress=None,
    pool=False,
    retry_errors=False,
) -> dict:
    """Run the tasks not yet in ``out_dir``; returns {"done", "ran", "wall_s", "rows", "errors"}. A task
    that raises is an error row (``error_row``) and the campaign goes on; ``resume`` counts an error row as
    done unless ``retry_errors``. A kill or Ctrl-C leaves every finished row on disk (KeyboardInterrupt goes
    up after the store is closed)."""
    store = Store(out_dir, spec, resume, retry_errors)
    todo = tasks_of(spec, store.done())
    t0 = time.perf_counter()
    ran = 0

    def on_row(row):
        nonlocal ran
        store.add(row)
        ran += 1
        if progress is not None:
            progress(row)

    try:
        if backend == "ray":
            run_ray(spec, todo, workers, on_row, address)
        else:
            run_local(spec, todo, workers, on_row, pool)
    finally:
        store.close()
    store.finish()
    want = {(i, c) for i in range(spec.runs) for c in spec.controllers}
    rows = [r for r in store.rows if (r["index"], r["controller"]) in want]
    errors = sum(1 for r in rows if is_error(r))
    return {"todo": len(todo), "ran": ran, "wall_s": time.perf_counter() - t0, "rows": rows, "errors": errors}
