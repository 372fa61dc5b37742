"""hal.plan: the plan file's format, its errors and the host-limit check."""

from __future__ import annotations

import pytest

from hal import plan as hplan

GOOD = """
[plan]
name = "climb"
duration_s = 10.0

[[step]]
t_s = 0.0

[[step]]
t_s = 2.0
speed_mps = 1.5
yaw_rate_rps = -0.25

[[step]]
t_s = 8.0
enable = false
"""


def test_a_plan_reads_and_gives_the_step_in_force():
    p = hplan.loads(GOOD)
    assert p.name == "climb" and p.duration_s == 10.0 and len(p.steps) == 3
    assert p.step_at(1.0) == hplan.PlanStep(0.0)
    assert p.step_at(2.0) == hplan.PlanStep(2.0, 1.5, -0.25, True)
    assert p.step_at(9.99).enable is False
    assert p.step_at(10.0) is None  # ended: an input loss
    assert hplan.loads(hplan.dumps(p)) == p


@pytest.mark.parametrize(
    "text, where",
    [
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nspeed = 1\n", "step 1"),  # did you mean speed_mps
        ("[plan]\n[[step]]\nt_s = 0\n", "plan.duration_s"),
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 2\n[[step]]\nt_s = 1\n", "step 2.t_s"),
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 6\n", "step 1.t_s"),
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nspeed_mps = nan\n", "step 1.speed_mps"),
        ("[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nenable = 1\n", "step 1.enable"),
        ("[plan]\nduration_s = 5\n", "step"),
        ("[plan\n", ""),
    ],
)
def test_a_bad_plan_is_one_line_naming_where(text, where):
    with pytest.raises(hplan.PlanError) as e:
        hplan.loads(text, "p.toml")
    assert e.value.where == where and "\n" not in str(e.value)
    assert str(e.value).startswith("p.toml: ")


def test_did_you_mean():
    with pytest.raises(hplan.PlanError, match="did you mean 'speed_mps'"):
        hplan.loads("[plan]\nduration_s = 5\n[[step]]\nt_s = 0\nspeed = 1\n")


def test_limits_refuse_a_plan_above_the_host_limits():
    p = hplan.loads(GOOD)
    hplan.check_limits(p, 1.5, 0.25)  # at the limits: accepted
    with pytest.raises(hplan.PlanError, match="above the \\[host\\] limit max_speed_mps = 1"):
        hplan.check_limits(p, 1.0, 1.0)
    with pytest.raises(hplan.PlanError, match="max_yaw_rate_rps"):
        hplan.check_limits(p, 2.0, 0.2)


def test_a_scenario_driven_by_a_plan_keeps_its_world_and_takes_the_plan_commands():
    from sim_bus import scenarios

    sc = scenarios.build("ramp-climb")
    p = hplan.loads(GOOD)
    out = scenarios.with_plan(sc, p)
    assert out.terrain == sc.terrain and out.duration_s == 10.0
    assert out.command_at(1.0).v_ref_mps == 0.0
    assert out.command_at(3.0).v_ref_mps == 1.5 and out.command_at(3.0).yaw_rate_ref_rps == -0.25
    assert out.command_at(8.5).v_ref_mps == 0.0  # dead-man released
