"""The seed's scenarios as data: terrain, drive commands on sim time, payload events.

Each scenario is built by name with optional overrides (slope, speed, payload mass, friction,
seed). Distances are along the terrain profile from the robot's start, in m; times in s from the
start of the run. A scenario knows nothing of the controller: it is the world and the host's
commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from hal.plan import Plan


@dataclass(frozen=True)
class Command:
    """From ``t_s`` on, the host asks for ``v_ref_mps`` (m/s) and ``yaw_rate_ref_rps`` (rad/s)."""

    t_s: float
    v_ref_mps: float
    yaw_rate_ref_rps: float = 0.0


@dataclass(frozen=True)
class PayloadEvent:
    """At ``t_s`` a point mass is put on (mass_kg > 0) or taken off (mass_kg = 0) the body.

    forward_m: along the body's forward axis; lateral_m: to the robot's left; height_m: above the
    axle along the body axis, all in m.
    """

    t_s: float
    mass_kg: float
    forward_m: float = 0.0
    lateral_m: float = 0.0
    height_m: float = 0.25


@dataclass(frozen=True)
class FrictionPatch:
    """Ground friction ``mu`` (sliding coefficient) from ``start_m`` to ``end_m`` along the profile, on
    ``side`` "both", "left" (world Y > 0: under the left wheel of a robot heading +s) or "right".
    Outside every patch the ground is dry (``sim_bus.mujoco_world.DRY_FRICTION``). The mujoco world only."""

    start_m: float
    end_m: float
    mu: float
    side: str = "both"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_m) and math.isfinite(self.end_m) and self.end_m > self.start_m):
            raise ValueError(f"FrictionPatch: need start_m < end_m, got {self.start_m!r}, {self.end_m!r}")
        if not (math.isfinite(self.mu) and 0.0 < self.mu <= 3.0):
            raise ValueError(f"FrictionPatch.mu: must be within (0, 3], got {self.mu!r}")
        if self.side not in ("both", "left", "right"):
            raise ValueError(f"FrictionPatch.side: must be both, left or right, got {self.side!r}")


@dataclass(frozen=True)
class Kerb:
    """A step of ``height_m`` (+ up) in the ground at ``at_m`` along the profile, across the whole width;
    the ground after it is raised by the height (a vertical face). The mujoco world only."""

    at_m: float
    height_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_m) and math.isfinite(self.height_m) and abs(self.height_m) <= 0.08):
            raise ValueError(f"Kerb: height_m must be within +-0.08 m, got {self.height_m!r}")


@dataclass(frozen=True)
class Rough:
    """Rough ground from ``start_m`` to ``end_m`` (flat ground there): a height field of bumps from 0 up to
    ``amplitude_m``, random with ``seed``, cells of ``cell_m`` smoothed over about 3 cells. The mujoco world only."""

    start_m: float
    end_m: float
    amplitude_m: float = 0.02
    seed: int = 0
    cell_m: float = 0.02

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_m) and math.isfinite(self.end_m) and self.end_m > self.start_m):
            raise ValueError(f"Rough: need start_m < end_m, got {self.start_m!r}, {self.end_m!r}")
        if not (0.0 < self.amplitude_m <= 0.08 and 0.005 <= self.cell_m <= 0.5):
            raise ValueError(f"Rough: amplitude_m in (0, 0.08], cell_m in [0.005, 0.5], got {self!r}")


@dataclass(frozen=True)
class Scenario:
    name: str
    figure: str  # the seed's figure(s) it reproduces
    description: str
    duration_s: float
    terrain: tuple  # ((start_m, slope_deg), ...) for sim_bus.terrain.Terrain.from_segments
    commands: tuple  # (Command, ...) sorted by time
    payload_events: tuple = ()
    ramp_start_m: float | None = None  # start of the ramp the climbing metrics look at
    ramp_end_m: float | None = None
    slope_deg: float = 0.0  # the ramp's slope (for theta_eq); negative: downhill
    speed_mps: float = 0.0  # the driving speed of the scenario
    friction: bool = True
    seed: int = 0
    variants: tuple = ()  # fig3-slopes: the slopes run one after the other (deg)
    params: dict = field(default_factory=dict, compare=False)  # the builder arguments
    ground: tuple = ()  # contact features (FrictionPatch, Kerb, Rough): only the mujoco world has them

    @property
    def needs_contact(self) -> bool:
        """True when the scenario's ground has features only the mujoco world can express."""
        return bool(self.ground)

    def command_at(self, t_s: float) -> Command:
        """The host command in force at time t_s."""
        cur = self.commands[0]
        for c in self.commands:
            if c.t_s <= t_s + 1e-12:
                cur = c
            else:
                break
        return cur

    def standstill_windows(self) -> list[tuple[float, float]]:
        """Intervals (t0, t1) in s during which the host commands v_ref = 0 after a change:
        a stop command after motion, or a payload put on while standing."""
        out = []
        cmds = self.commands
        for i, c in enumerate(cmds):
            t1 = cmds[i + 1].t_s if i + 1 < len(cmds) else self.duration_s
            if c.v_ref_mps != 0.0:
                continue
            if i > 0 and cmds[i - 1].v_ref_mps != 0.0:
                out.append((c.t_s, t1))
            for ev in self.payload_events:
                if c.t_s <= ev.t_s < t1 and ev.mass_kg > 0:
                    out.append((ev.t_s, t1))
        return out


# The robot starts from rest; the nominal loops (tuned for posture, slow in velocity) take about
# 6 s to settle at the commanded speed, so ramps begin after about 7 s of driving at that speed
# (the seed's simulations enter at about 4 s, apparently already at speed).
RUN_UP_S = 7.0


def _ramp(start_m: float, length_m: float, slope_deg: float) -> tuple:
    return ((0.0, 0.0), (start_m, slope_deg), (start_m + length_m, 0.0))


def fig3_slopes(slope_deg: float = 10.0, speed_mps: float = 1.0, payload_kg: float = 0.0) -> Scenario:
    return Scenario(
        name="fig3-slopes",
        figure="Fig. 3",
        description="1 m/s onto slopes of 0, 5, 10, 15 deg (seed: PID only)",
        duration_s=22.0,
        terrain=_ramp(RUN_UP_S * speed_mps, 40.0, slope_deg),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=RUN_UP_S * speed_mps,
        ramp_end_m=RUN_UP_S * speed_mps + 40.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        variants=(0.0, 5.0, 10.0, 15.0),
    )


def ramp_climb(slope_deg: float = 10.0, speed_mps: float = 1.5, payload_kg: float = 0.0) -> Scenario:
    return Scenario(
        name="ramp-climb",
        figure="Fig. 7-8",
        description="1.5 m/s onto an unknown 10 deg ramp",
        duration_s=22.0,
        terrain=_ramp(RUN_UP_S * speed_mps, 60.0, slope_deg),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=RUN_UP_S * speed_mps,
        ramp_end_m=RUN_UP_S * speed_mps + 60.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def ramp_standstill(slope_deg: float = 10.0, speed_mps: float = 1.5, payload_kg: float = 0.0) -> Scenario:
    return Scenario(
        name="ramp-standstill",
        figure="Fig. 9-10",
        description="climb the 10 deg ramp at 1.5 m/s, v_ref = 0 for 3 s about 7 s after entry, restart",
        duration_s=22.0,
        terrain=_ramp(RUN_UP_S * speed_mps, 60.0, slope_deg),
        commands=(Command(0.0, speed_mps), Command(14.0, 0.0), Command(17.0, speed_mps)),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=RUN_UP_S * speed_mps,
        ramp_end_m=RUN_UP_S * speed_mps + 60.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def payload_longitudinal(slope_deg: float = 0.0, speed_mps: float = 0.0, payload_kg: float = 3.0) -> Scenario:
    return Scenario(
        name="payload-longitudinal",
        figure="Fig. 12",
        description="standing still, a dummy weight put on the body ahead of the axle at 2 s",
        duration_s=12.0,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, speed_mps),),
        payload_events=(PayloadEvent(2.0, payload_kg, forward_m=0.12, height_m=0.25),),
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def payload_lateral(slope_deg: float = 0.0, speed_mps: float = 1.0, payload_kg: float = 5.0) -> Scenario:
    return Scenario(
        name="payload-lateral",
        figure="Fig. 13",
        description="driving straight at 1 m/s, a weight put on the body's left side at 8 s",
        duration_s=20.0,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, speed_mps),),
        payload_events=(PayloadEvent(8.0, payload_kg, lateral_m=0.2, height_m=0.2),),
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def uphill_downhill(slope_deg: float = 10.0, speed_mps: float = 0.5, payload_kg: float = 0.0) -> Scenario:
    up = RUN_UP_S * speed_mps
    top, down = up + 4.0, up + 5.0
    return Scenario(
        name="uphill-downhill",
        figure="Fig. 14-15",
        description="0.5 m/s up a 4 m 10 deg ramp, over a 1 m top and down the other side",
        duration_s=36.0,
        terrain=((0.0, 0.0), (up, slope_deg), (top, 0.0), (down, -slope_deg), (down + 4.0, 0.0)),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=up,
        ramp_end_m=top,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def climb_stop(slope_deg: float = 10.0, speed_mps: float = 0.5, payload_kg: float = 0.0) -> Scenario:
    return Scenario(
        name="climb-stop",
        figure="Fig. 16-17",
        description="0.5 m/s up a 10 deg ramp, a 10 s zero-velocity command in the middle of the climb",
        duration_s=30.0,
        terrain=_ramp(RUN_UP_S * speed_mps, 30.0, slope_deg),
        commands=(Command(0.0, speed_mps), Command(13.0, 0.0), Command(23.0, speed_mps)),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=RUN_UP_S * speed_mps,
        ramp_end_m=RUN_UP_S * speed_mps + 30.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def flat_accel(slope_deg: float = 0.0, speed_mps: float = 1.0, payload_kg: float = 0.0) -> Scenario:
    """Fig. 4: accelerate and decelerate on flat ground, the gain-tuning trade-off (run it with
    the two gain sets of examples/fig4-*.toml): velocity steps up and down, each held 5 s."""
    return Scenario(
        name="flat-accel",
        figure="Fig. 4",
        description="flat ground, velocity steps 0 -> v -> 0 -> v -> 0 (each held 5 s): tracking against pitch swing",
        duration_s=21.0,
        terrain=((0.0, slope_deg),),
        commands=(
            Command(0.0, 0.0),
            Command(1.0, speed_mps),
            Command(6.0, 0.0),
            Command(11.0, speed_mps),
            Command(16.0, 0.0),
        ),
        payload_events=_static_payload(payload_kg),
        slope_deg=slope_deg,
        speed_mps=speed_mps,
    )


def _static_payload(mass_kg: float) -> tuple:
    """--payload on a scenario without its own weight: the dummy weight rides from the start."""
    if mass_kg and mass_kg > 0:
        return (PayloadEvent(0.0, mass_kg, forward_m=0.12, height_m=0.25),)
    return ()


# -- contact scenarios (the mujoco world only: sim_bus/mujoco_world.py, docs/worlds.md) -------------
ICE_MU = 0.2  # ice-patch's stretch: just above tan(10 deg) = 0.176, the least friction a 10 deg ramp can be held on
SPLIT_MU = 0.1  # split-friction: the left wheel's ice
START_MU = 0.2  # ice-start: the whole slope


def ice_patch(slope_deg: float = 10.0, speed_mps: float = 1.5, payload_kg: float = 0.0, mu: float = ICE_MU) -> Scenario:
    """ramp-climb with a 3 m stretch of friction ``mu`` (both wheels) beginning 4 m up the ramp."""
    up = RUN_UP_S * speed_mps
    return Scenario(
        name="ice-patch",
        figure="contact world",
        description=f"1.5 m/s up the 10 deg ramp across a 3 m low-friction patch (mu {mu:g}) 4 m after entry",
        duration_s=22.0,
        terrain=_ramp(up, 60.0, slope_deg),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=up,
        ramp_end_m=up + 60.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        ground=(FrictionPatch(up + 4.0, up + 7.0, mu),),
    )


def split_friction(
    slope_deg: float = 10.0, speed_mps: float = 1.5, payload_kg: float = 0.0, mu: float = SPLIT_MU
) -> Scenario:
    """ramp-climb with the left wheel on friction ``mu`` for 5 m from 3 m after ramp entry (the right dry)."""
    up = RUN_UP_S * speed_mps
    return Scenario(
        name="split-friction",
        figure="contact world",
        description=f"1.5 m/s up the 10 deg ramp, the left wheel on ice (mu {mu:g}) for 5 m from 3 m after entry",
        duration_s=22.0,
        terrain=_ramp(up, 60.0, slope_deg),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=up,
        ramp_end_m=up + 60.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        ground=(FrictionPatch(up + 3.0, up + 8.0, mu, side="left"),),
    )


def kerb(slope_deg: float = 0.0, speed_mps: float = 1.0, payload_kg: float = 0.0, height_m: float = 0.03) -> Scenario:
    """Flat ground, a step up of ``height_m`` at 7 s of driving, across both wheels."""
    at = RUN_UP_S * speed_mps
    return Scenario(
        name="kerb",
        figure="contact world",
        description=f"flat ground at 1 m/s, up a {100 * height_m:g} cm kerb at {at:g} m",
        duration_s=14.0,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=at,  # the metrics' window: from the kerb on
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        ground=(Kerb(at, height_m),),
    )


def rough(
    slope_deg: float = 0.0, speed_mps: float = 1.0, payload_kg: float = 0.0, amplitude_m: float = 0.02
) -> Scenario:
    """Flat ground, 10 m of rough ground (height field, bumps up to ``amplitude_m``) after 7 s of driving;
    the bumps are drawn from the scenario's seed."""
    at = RUN_UP_S * speed_mps
    return Scenario(
        name="rough",
        figure="contact world",
        description=f"flat ground at 1 m/s over 10 m of random bumps up to {100 * amplitude_m:g} cm (seeded)",
        duration_s=20.0,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=at,
        ramp_end_m=at + 10.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        ground=(Rough(at, at + 10.0, amplitude_m, seed=0),),
    )


def ice_start(
    slope_deg: float = 10.0, speed_mps: float = 0.5, payload_kg: float = 0.0, mu: float = START_MU
) -> Scenario:
    """At rest on a 10 deg slope whose ground has friction ``mu`` everywhere; the host asks for 0.5 m/s
    from the start: hold, accelerate and climb on low friction (the controller's start-up transient included)."""
    return Scenario(
        name="ice-start",
        figure="contact world",
        description=f"from rest on a 10 deg slope, 0.5 m/s up it at once, all on low friction (mu {mu:g})",
        duration_s=16.0,
        terrain=((0.0, slope_deg),),
        commands=(Command(0.0, speed_mps),),
        payload_events=_static_payload(payload_kg),
        ramp_start_m=0.0,
        ramp_end_m=30.0,
        slope_deg=slope_deg,
        speed_mps=speed_mps,
        ground=(FrictionPatch(-20.0, 40.0, mu),),
    )


BUILDERS: dict[str, Callable[..., Scenario]] = {
    "fig3-slopes": fig3_slopes,
    "ramp-climb": ramp_climb,
    "ramp-standstill": ramp_standstill,
    "payload-longitudinal": payload_longitudinal,
    "payload-lateral": payload_lateral,
    "uphill-downhill": uphill_downhill,
    "climb-stop": climb_stop,
    "flat-accel": flat_accel,
}

#: the scenarios with contact features (``Scenario.ground``): the mujoco world only, so kept out of
#: BUILDERS (what runs on the analytic plant: twip demo, the closed-loop tests); ``build`` knows both
CONTACT_BUILDERS: dict[str, Callable[..., Scenario]] = {
    "ice-patch": ice_patch,
    "split-friction": split_friction,
    "kerb": kerb,
    "rough": rough,
    "ice-start": ice_start,
}
CONTACT_SCENARIOS = tuple(CONTACT_BUILDERS)
ALL_BUILDERS: dict[str, Callable[..., Scenario]] = {**BUILDERS, **CONTACT_BUILDERS}


def worlds_of(name: str) -> tuple:
    """The worlds scenario ``name`` runs in (``sim_bus.world.WORLDS``): a contact scenario the MuJoCo one only."""
    if name not in ALL_BUILDERS:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(ALL_BUILDERS)}")
    return ("mujoco",) if name in CONTACT_BUILDERS else ("analytic", "mujoco")


class ScenarioError(ValueError):
    pass


def build(
    name: str,
    slope_deg: float | None = None,
    speed_mps: float | None = None,
    payload_kg: float | None = None,
    friction: bool | None = None,
    seed: int | None = None,
) -> Scenario:
    """The scenario ``name`` with the given overrides (None keeps the scenario's own value)."""
    if name not in ALL_BUILDERS:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(ALL_BUILDERS)}")
    kwargs = {}
    if slope_deg is not None:
        if not math.isfinite(slope_deg) or abs(slope_deg) > 30.0:
            raise ScenarioError(f"--slope: must be within [-30, 30] deg, got {slope_deg}")
        kwargs["slope_deg"] = slope_deg
    if speed_mps is not None:
        if not math.isfinite(speed_mps) or abs(speed_mps) > 3.0:
            raise ScenarioError(f"--speed: must be within [-3, 3] m/s, got {speed_mps}")
        kwargs["speed_mps"] = speed_mps
    if payload_kg is not None:
        if not math.isfinite(payload_kg) or not 0.0 <= payload_kg <= 20.0:
            raise ScenarioError(f"--payload: must be within [0, 20] kg, got {payload_kg}")
        kwargs["payload_kg"] = payload_kg
    sc = ALL_BUILDERS[name](**kwargs)
    changes = {"params": kwargs}
    if friction is not None:
        changes["friction"] = friction
    if seed is not None:
        changes["seed"] = int(seed)
        # rough ground is drawn from the scenario's seed
        changes["ground"] = tuple(replace(g, seed=int(seed)) if isinstance(g, Rough) else g for g in sc.ground)
    if slope_deg is not None and sc.variants:
        changes["variants"] = ()
    return replace(sc, **changes)


def variant(sc: Scenario, slope_deg: float) -> Scenario:
    """One of fig3-slopes' slopes as a scenario of its own."""
    out = build(
        sc.name,
        slope_deg=slope_deg,
        speed_mps=sc.speed_mps,
        payload_kg=sc.params.get("payload_kg"),
        friction=sc.friction,
        seed=sc.seed,
    )
    return out


def with_plan(sc: Scenario, plan: Plan) -> Scenario:
    """The scenario's world (terrain, ground, payload) driven by a plan's commands instead of its own.

    Each plan step becomes a :class:`Command` at the same time; a step with the dead-man released
    (``enable = false``) and the plan's end both command zero (the host ramps the references down;
    the scenario's commander, which has no ramp, steps them). The run lasts the plan's duration.
    """
    commands = tuple(
        Command(s.t_s, s.speed_mps if s.enable else 0.0, s.yaw_rate_rps if s.enable else 0.0) for s in plan.steps
    )
    if commands[0].t_s > 0.0:
        commands = (Command(0.0, 0.0),) + commands
    end = (Command(plan.duration_s, 0.0),) if plan.duration_s < sc.duration_s else ()
    return replace(
        sc,
        name=f"{sc.name}+plan:{plan.name}" if plan.name else f"{sc.name}+plan",
        commands=commands + end,
        duration_s=plan.duration_s,
        speed_mps=max((abs(c.v_ref_mps) for c in commands), default=0.0),
    )
