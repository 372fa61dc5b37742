"""The seed's scenarios as data: terrain, drive commands on sim time, payload events.

Each scenario is built by name with optional overrides (slope, speed, payload mass, friction,
seed). Distances are along the terrain profile from the robot's start, in m; times in s from the
start of the run. A scenario knows nothing of the controller: it is the world and the host's
commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable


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
    if name not in BUILDERS:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(BUILDERS)}")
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
    sc = BUILDERS[name](**kwargs)
    changes = {"params": kwargs}
    if friction is not None:
        changes["friction"] = friction
    if seed is not None:
        changes["seed"] = int(seed)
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
