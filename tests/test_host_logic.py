"""twip host's logic (tools/host/logic.py) as a table: enable edge, E-stop latch and its deliberate
release, FaultReset with Enable 0, dead-man with its braking ramp, limits, input loss."""

from __future__ import annotations

import pytest

from tools.host.logic import HostLimits, HostLogic

T = 0.02  # the DriveCmd cycle, s


def run(lg: HostLogic, t0: float, t1: float, feed=None) -> list:
    """Cycles from t0 to t1 (s); ``feed``: (speed, yaw, deadman) fed before each cycle."""
    out = []
    n = int(round((t1 - t0) / T))
    for i in range(n):
        t = t0 + i * T
        if feed is not None:
            lg.feed(t, *feed)
        out.append(lg.step(t))
    return out


def enabled_logic(limits: HostLimits | None = None) -> HostLogic:
    lg = HostLogic(limits)
    lg.step(0.0)
    lg.request_enable(0.0)
    lg.confirm(0.1)
    lg.step(0.2 - T)  # cycles on time from here
    return lg


def test_GIVEN_a_fresh_host_WHEN_enabled_THEN_one_Enable_0_goes_out_before_Enable_1():
    lg = HostLogic()
    lg.enable_now()  # before any cycle
    first, second = lg.step(0.0), lg.step(T)
    assert (first.enable, second.enable) == (False, True)  # the 0 -> 1 edge "edge" needs


def test_GIVEN_an_enable_request_WHEN_not_confirmed_in_time_THEN_it_stays_disabled():
    lg = HostLogic()
    lg.step(0.0)
    lg.request_enable(0.0)
    lg.step(2.5)
    lg.confirm(2.6)
    assert not lg.step(2.7).enable
    lg.request_enable(3.0)
    lg.confirm(3.5)
    assert lg.step(3.6).enable


def test_GIVEN_a_confirm_alone_THEN_nothing_is_enabled():
    lg = HostLogic()
    lg.step(0.0)
    lg.confirm(0.1)
    assert not lg.step(0.2).enable


def test_GIVEN_driving_WHEN_estop_THEN_latched_zero_at_once_and_released_only_by_request_and_confirm():
    lg = enabled_logic()
    run(lg, 0.2, 2.2, (1.0, 0.5, True))
    lg.estop()
    c = lg.step(2.2)
    assert c.estop and not c.enable and c.v_ref_mps == 0.0 and c.yaw_rate_ref_rps == 0.0
    # still latched whatever the input does, and an enable alone is refused
    lg.request_enable(2.3)
    lg.confirm(2.4)
    lg.enable_now()
    assert all(c.estop and not c.enable for c in run(lg, 2.3, 3.0, (1.0, 0.0, True)))
    lg.confirm(3.0)  # a confirm without a request releases nothing
    assert lg.step(3.0).estop
    lg.request_release(3.1)
    assert lg.step(3.12).estop  # the request alone releases nothing
    lg.confirm(3.2)
    c = lg.step(3.22)
    assert not c.estop and not c.enable  # released: Enable 0 (firmware ESTOP -> READY)
    lg.request_enable(3.3)
    lg.confirm(3.4)
    assert lg.step(3.42).enable


def test_GIVEN_a_fault_WHEN_reset_THEN_FaultReset_goes_with_Enable_0_for_its_cycles_then_stops():
    lg = enabled_logic()
    run(lg, 0.2, 0.4, (0.0, 0.0, True))
    lg.fault_reset()
    cs = run(lg, 0.4, 0.6, (0.0, 0.0, True))
    assert [c.fault_reset for c in cs[:4]] == [True, True, True, False]
    assert not any(c.enable for c in cs)


@pytest.mark.parametrize("speed, yaw", [(1.5, 0.0), (-1.0, 1.0), (0.5, -2.0)])
def test_GIVEN_driving_WHEN_the_deadman_is_released_THEN_the_references_ramp_to_zero_at_the_braking_limit(speed, yaw):
    lim = HostLimits()
    lg = enabled_logic(lim)
    run(lg, 0.2, 5.2, (speed, yaw, True))
    assert lg.v_ref_mps == pytest.approx(speed) and lg.yaw_rate_ref_rps == pytest.approx(yaw)
    cs = run(lg, 5.2, 8.2, (speed, yaw, False))
    assert all(c.enable for c in cs)  # still balancing
    v = [abs(c.v_ref_mps) for c in cs]
    assert all(b <= a + 1e-12 for a, b in zip(v, v[1:]))
    assert all(a - b <= lim.max_decel_mps2 * T + 1e-9 for a, b in zip([abs(speed)] + v, v))
    t_zero = next(i for i, x in enumerate(v) if x == 0.0) * T
    assert t_zero == pytest.approx(abs(speed) / lim.max_decel_mps2, abs=2 * T)
    assert cs[-1].yaw_rate_ref_rps == 0.0


@pytest.mark.parametrize("asked", [(10.0, 0.0), (-10.0, 9.0), (1e9, -1e9), (float("nan"), float("inf"))])
def test_GIVEN_any_input_THEN_the_references_never_exceed_the_limits_nor_the_acceleration_limits(asked):
    lim = HostLimits(max_speed_mps=1.2, max_yaw_rate_rps=0.8)
    lg = enabled_logic(lim)
    cs = run(lg, 0.2, 6.2, (asked[0], asked[1], True))
    v = [0.0] + [c.v_ref_mps for c in cs]
    q = [0.0] + [c.yaw_rate_ref_rps for c in cs]
    assert max(abs(x) for x in v) <= 1.2 and max(abs(x) for x in q) <= 0.8
    assert max(abs(b - a) for a, b in zip(v, v[1:])) <= lim.max_accel_mps2 * T + 1e-9
    assert max(abs(b - a) for a, b in zip(q, q[1:])) <= lim.max_yaw_accel_rps2 * T + 1e-9


def test_GIVEN_a_reversal_THEN_it_brakes_at_the_braking_limit_then_speeds_up_at_the_acceleration_limit():
    lim = HostLimits(max_accel_mps2=0.5, max_decel_mps2=2.0)
    lg = enabled_logic(lim)
    run(lg, 0.2, 4.2, (1.0, 0.0, True))
    cs = run(lg, 4.2, 4.7, (-1.0, 0.0, True))
    assert cs[0].v_ref_mps == pytest.approx(1.0 - 2.0 * T)  # braking
    cs = run(lg, 4.7, 5.7, (-1.0, 0.0, True))
    assert cs[-1].v_ref_mps < 0.0 and cs[-1].v_ref_mps - cs[-2].v_ref_mps == pytest.approx(-0.5 * T)


def test_GIVEN_driving_WHEN_the_input_stops_THEN_references_are_zero_within_the_stated_bound():
    lim = HostLimits()
    lg = enabled_logic(lim)
    run(lg, 0.2, 4.2, (2.0, 2.0, True))  # full speed, full turn
    last_input = 4.2 - T
    cs = run(lg, 4.2, 9.2)  # nothing fed: the input is lost
    zero_at = next(4.2 + i * T for i, c in enumerate(cs) if c.v_ref_mps == 0.0 and c.yaw_rate_ref_rps == 0.0)
    # the stated bound, to the cycle: the loss seen at most one cycle after the timeout, the ramp in
    # whole cycles from there (0.25 s + 67 x 20 ms = 1.59 s)
    assert lim.loss_bound_s() == pytest.approx(1.59)
    assert lim.loss_bound_s() - T < zero_at - last_input <= lim.loss_bound_s() + 1e-9
    assert lg.input_lost and all(c.enable for c in cs)
    assert cs[int(lim.input_timeout_s / T) - 2].v_ref_mps == pytest.approx(2.0)  # not before the timeout


def test_GIVEN_no_deadman_THEN_an_enabled_host_sends_zero():
    lg = enabled_logic()
    assert all(c.v_ref_mps == 0.0 for c in run(lg, 0.2, 1.2, (1.0, 1.0, False)))


def test_the_limits_are_checked():
    with pytest.raises(ValueError, match="max_decel_mps2"):
        HostLimits(max_decel_mps2=0.0)
    assert HostLimits.from_host_table({"max_speed_mps": 1.0, "enable": "edge"}).max_speed_mps == 1.0


def test_GIVEN_a_stalled_cycle_THEN_the_next_step_is_at_most_MAX_STEP_S_of_ramp():
    from tools.host.logic import MAX_STEP_S

    lim = HostLimits()
    lg = enabled_logic(lim)
    run(lg, 0.2, 0.3, (2.0, 0.0, True))
    v0 = lg.v_ref_mps
    lg.feed(1.0, 2.0, 0.0, True)
    assert lg.step(1.0).v_ref_mps - v0 == pytest.approx(lim.max_accel_mps2 * MAX_STEP_S)


def test_GIVEN_a_balancing_firmware_adopted_THEN_nothing_is_sent_until_the_operator_enables():
    lg = HostLogic()
    lg.adopt()
    assert not any(c.send for c in run(lg, 0.0, 1.0, (1.0, 0.0, True)))
    lg.request_enable(1.0)
    lg.confirm(1.1)
    c = lg.step(1.1)
    assert c.send and c.enable  # Enable 1 at once: no Enable 0 that would drop a balancing robot


def test_GIVEN_a_balancing_firmware_adopted_WHEN_estop_THEN_it_is_sent():
    lg = HostLogic()
    lg.adopt()
    lg.step(0.0)
    lg.estop()
    c = lg.step(T)
    assert c.send and c.estop
