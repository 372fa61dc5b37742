"""Plans: a file of timed host commands, for scripted driving, identification and tests.

A plan is what an operator would do with a gamepad, written down: from each step's time on, the
host asks for a speed and a turn rate, with the dead-man held (``enable = true``) or released
(``enable = false``: the references ramp to zero and the robot stands, balancing). The plan ends at
``[plan] duration_s``; after it the host treats the plan as a lost input (references to zero).

The file is TOML (read with ``tomllib``; ``tomli`` on Python 3.10)::

    [plan]
    name = "climb"                 # optional
    description = "drive up, stop" # optional
    duration_s = 20.0              # required, > the last step's t_s

    [[step]]
    t_s = 0.0                      # s from the plan's start, non-decreasing
    speed_mps = 0.0                # m/s, + forward (docs/model.md)
    yaw_rate_rps = 0.0             # rad/s, + to the left (counter-clockwise seen from above)
    enable = true                  # the dead-man held (default true)

    [[step]]
    t_s = 2.0
    speed_mps = 1.5

Speeds and turn rates follow the frames of docs/model.md. The host applies its own limits and
acceleration limits to a plan as to any input; :func:`check_limits` refuses a plan that asks for
more than the robot file's ``[host]`` limits before anything is sent. Every error is one line that
names the file, the step and what is wrong (:class:`PlanError`).
"""

from __future__ import annotations

import difflib
import math
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["PlanError", "PlanStep", "Plan", "load", "loads", "dumps", "check_limits"]

_PLAN_KEYS = ("name", "description", "duration_s")
_STEP_KEYS = ("t_s", "speed_mps", "yaw_rate_rps", "enable")
#: the longest plan accepted, in s (a day): a typo in duration_s should not drive for a year
MAX_DURATION_S = 86_400.0


class PlanError(ValueError):
    """A plan is unreadable or a value in it is wrong. ``str``: ``FILE: WHERE: what``."""

    def __init__(self, path: str | Path, where: str, message: str) -> None:
        self.path = str(path)
        self.where = where
        self.message = message
        super().__init__(f"{self.path}: {where}: {message}" if where else f"{self.path}: {message}")


@dataclass(frozen=True)
class PlanStep:
    """From ``t_s`` (s) on: ``speed_mps`` (m/s), ``yaw_rate_rps`` (rad/s), dead-man ``enable``."""

    t_s: float
    speed_mps: float = 0.0
    yaw_rate_rps: float = 0.0
    enable: bool = True


@dataclass(frozen=True)
class Plan:
    steps: tuple[PlanStep, ...]
    duration_s: float
    name: str = ""
    description: str = ""

    def step_at(self, t_s: float) -> PlanStep | None:
        """The step in force at ``t_s`` (s from the start); None before the first step or from
        ``duration_s`` on (the plan has ended: an input loss)."""
        if t_s >= self.duration_s:
            return None
        cur = None
        for s in self.steps:
            if s.t_s <= t_s + 1e-12:
                cur = s
            else:
                break
        return cur


def _unknown(path: str | Path, where: str, key: str, known: tuple[str, ...]) -> PlanError:
    near = difflib.get_close_matches(key, list(known), n=1, cutoff=0.5)
    hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(known)})"
    return PlanError(path, where, f"unknown key {key!r}{hint}")


def _number(path: str | Path, where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PlanError(path, where, f"must be a finite number, got {value!r}")
    return float(value)


def loads(text: str, path: str | Path = "<plan>") -> Plan:
    """Parse a plan from TOML text; ``path`` names it in errors."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise PlanError(path, "", f"not valid TOML: {e}") from None
    for key in doc:
        if key not in ("plan", "step"):
            raise _unknown(path, "", key, ("plan", "step"))
    head = doc.get("plan")
    if not isinstance(head, dict):
        raise PlanError(path, "plan", "missing [plan] table (with duration_s)")
    for key in head:
        if key not in _PLAN_KEYS:
            raise _unknown(path, "plan", key, _PLAN_KEYS)
    if "duration_s" not in head:
        raise PlanError(path, "plan.duration_s", "missing (the plan's length in s)")
    duration_s = _number(path, "plan.duration_s", head["duration_s"])
    if not 0.0 < duration_s <= MAX_DURATION_S:
        raise PlanError(path, "plan.duration_s", f"must be in (0, {MAX_DURATION_S:g}] s, got {duration_s:g}")
    raw = doc.get("step", [])
    if not isinstance(raw, list) or not raw:
        raise PlanError(path, "step", "a plan needs at least one [[step]]")
    steps: list[PlanStep] = []
    for i, s in enumerate(raw, start=1):
        where = f"step {i}"
        if not isinstance(s, dict):
            raise PlanError(path, where, "must be a table ([[step]])")
        for key in s:
            if key not in _STEP_KEYS:
                raise _unknown(path, where, key, _STEP_KEYS)
        if "t_s" not in s:
            raise PlanError(path, f"{where}.t_s", "missing (the step's time in s)")
        t_s = _number(path, f"{where}.t_s", s["t_s"])
        if t_s < 0.0 or (steps and t_s < steps[-1].t_s):
            raise PlanError(path, f"{where}.t_s", f"times must be >= 0 and non-decreasing, got {t_s:g}")
        if t_s >= duration_s:
            raise PlanError(path, f"{where}.t_s", f"{t_s:g} s is not before the plan's end ({duration_s:g} s)")
        enable = s.get("enable", True)
        if not isinstance(enable, bool):
            raise PlanError(path, f"{where}.enable", f"must be true or false, got {enable!r}")
        steps.append(
            PlanStep(
                t_s=t_s,
                speed_mps=_number(path, f"{where}.speed_mps", s.get("speed_mps", 0.0)),
                yaw_rate_rps=_number(path, f"{where}.yaw_rate_rps", s.get("yaw_rate_rps", 0.0)),
                enable=enable,
            )
        )
    name = head.get("name", "")
    description = head.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise PlanError(path, "plan", "name and description must be strings")
    return Plan(tuple(steps), duration_s, name, description)


def load(path: str | Path) -> Plan:
    """Read and check a plan file (:class:`PlanError` on any problem, one line)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise PlanError(path, "", f"cannot read: {e.strerror or e}") from None
    return loads(text, path)


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def dumps(plan: Plan) -> str:
    """The plan as TOML text that :func:`loads` reads back to an equal plan."""
    out = ["[plan]"]
    if plan.name:
        out.append(f"name = {_toml_str(plan.name)}")
    if plan.description:
        out.append(f"description = {_toml_str(plan.description)}")
    out.append(f"duration_s = {float(plan.duration_s)!r}")
    for s in plan.steps:
        out += [
            "",
            "[[step]]",
            f"t_s = {float(s.t_s)!r}",
            f"speed_mps = {float(s.speed_mps)!r}",
            f"yaw_rate_rps = {float(s.yaw_rate_rps)!r}",
            f"enable = {'true' if s.enable else 'false'}",
        ]
    return "\n".join(out) + "\n"


def check_limits(plan: Plan, max_speed_mps: float, max_yaw_rate_rps: float, path: str | Path = "<plan>") -> None:
    """Refuse a plan that asks for more than the host's limits (m/s, rad/s): :class:`PlanError`."""
    for i, s in enumerate(plan.steps, start=1):
        if abs(s.speed_mps) > max_speed_mps + 1e-9:
            raise PlanError(
                path,
                f"step {i}.speed_mps",
                f"{s.speed_mps:g} m/s at t = {s.t_s:g} s is above the [host] limit "
                f"max_speed_mps = {max_speed_mps:g} m/s",
            )
        if abs(s.yaw_rate_rps) > max_yaw_rate_rps + 1e-9:
            raise PlanError(
                path,
                f"step {i}.yaw_rate_rps",
                f"{s.yaw_rate_rps:g} rad/s at t = {s.t_s:g} s is above the [host] limit "
                f"max_yaw_rate_rps = {max_yaw_rate_rps:g} rad/s",
            )
