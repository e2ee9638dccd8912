"""The input rules (``kernels._admit``), the same compiled code for the node and the batch: bad
values dropped and counted, stamps that do not advance placed by the receive times, jumps that
restart the filter, ``constant_dt``, slow IMUs integrated whole; and sample by sample (the node's
path) equal to a whole-log run (the batch's) on any input, however messy."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from imu_replay_node.sensor import quaternion as quat
from ukf_orientation_node.core.parameters import FilterConfig
from ukf_orientation_node.core.ukf import (DROPPED_NONFINITE, DROPPED_OUT_OF_ORDER, DROPPED_OUT_OF_RANGE,
                                           DROPPED_REPEATED_STAMP, USED, USED_AFTER_RESTART, USED_RECEIVE_SPACING,
                                           QuaternionUKF, run_filter)

LEVEL = np.array([0.0, 0.0, 9.81])


def _still(n: int, rate: float = 200.0):
    t = np.arange(n) / rate
    return t, np.zeros((n, 3)), np.tile(LEVEL, (n, 1))


def _yaw(q: np.ndarray) -> float:
    return float(quat.to_euler_zyx(q)[2])


def test_bad_values_are_dropped_counted_and_change_nothing():
    t, gyro, accel = _still(100)
    accel[10] = np.nan
    accel[20] = [1e200, 0.0, 0.0]           # a flipped exponent: beyond max_acceleration
    gyro[30] = [200.0, 0.0, 0.0]            # beyond max_angular_rate
    out = run_filter(t, gyro, accel)
    assert out.outcome[10] == DROPPED_NONFINITE and out.outcome[20] == out.outcome[30] == DROPPED_OUT_OF_RANGE
    assert (out.status.dropped_nonfinite, out.status.dropped_out_of_range) == (1, 2)
    assert np.all(np.isfinite(out.q)) and np.all(np.isfinite(out.covariance))
    clean = run_filter(np.delete(t, [10, 20, 30]), np.delete(gyro, [10, 20, 30], 0), np.delete(accel, [10, 20, 30], 0))
    np.testing.assert_array_equal(out.q[out.used], clean.q)            # as if they never came
    np.testing.assert_array_equal(out.q[10], out.q[9])                  # a dropped row holds the estimate


def test_with_the_range_checks_off_absurd_values_are_still_dropped():
    """``max_angular_rate: inf`` ("off") once let a 1e200 rad/s reading in, and the state was NaN
    from then on; values beyond any sensor (``kernels.INPUT_CEILING``) are dropped whatever the limit."""
    t, gyro, accel = _still(100)
    gyro[30] = [1e200, 0.0, 0.0]
    accel[40] = [0.0, -1e200, 0.0]
    gyro[50] = [500.0, 0.0, 0.0]            # beyond the default limit, used with the checks off
    config = FilterConfig(max_angular_rate=math.inf, max_acceleration=math.inf)
    out = run_filter(t, gyro, accel, config)
    assert out.outcome[30] == out.outcome[40] == DROPPED_OUT_OF_RANGE and out.outcome[50] == USED
    assert np.all(np.isfinite(out.q)) and np.all(np.isfinite(out.covariance))


def test_zero_stamps_are_placed_by_the_receive_times():
    """A driver that stamps every message 0 at 200 Hz: every message but the first is placed by the
    receive times' spacing, and a turn about z comes out whole; without receive times they are dropped."""
    n, rate = 400, 200.0
    gyro = np.tile([0.0, 0.0, 0.5], (n, 1))
    received = 1000.0 + np.arange(n) / rate
    out = run_filter(np.zeros(n), gyro, np.tile(LEVEL, (n, 1)), received=received)
    assert out.outcome[0] == USED and np.all(out.outcome[1:] == USED_RECEIVE_SPACING)
    assert out.status.stamps_not_advancing == n - 1
    assert _yaw(out.q[-1]) == pytest.approx(0.5 * (n - 1) / rate, abs=0.02)
    blind = run_filter(np.zeros(n), gyro, np.tile(LEVEL, (n, 1)))
    assert np.all(blind.outcome[1:] == DROPPED_REPEATED_STAMP) and blind.status.dropped_repeated_stamp == n - 1


def test_constant_dt_ignores_the_stamps():
    n = 300
    gyro = np.tile([0.0, 0.0, 0.4], (n, 1))
    stamps = np.zeros(n)
    stamps[100:] = 5.0                      # even a jump: ignored
    out = run_filter(stamps, gyro, np.tile(LEVEL, (n, 1)), FilterConfig(constant_dt=0.01))
    assert np.all(out.outcome == USED)
    assert _yaw(out.q[-1]) == pytest.approx(0.4 * (n - 1) * 0.01, abs=0.02)


@pytest.mark.parametrize("jump", [+60.0, -5.0])
def test_a_clock_jump_restarts_the_filter(jump):
    """A stamp far ahead (a clock set after boot) or behind by more than a gap (a looped replay):
    the filter restarts from that sample (heading 0 again) instead of bridging or resetting on
    every message after it."""
    t, gyro, accel = _still(400)
    gyro[:, 2] = 0.5
    t = t + 10.0
    t[200:] += jump
    out = run_filter(t, gyro, accel)
    assert out.outcome[200] == USED_AFTER_RESTART and out.status.time_jump_resets == 1
    assert np.all(out.used)
    assert _yaw(out.q[200]) == pytest.approx(0.0, abs=1e-6)                 # initialised again
    assert _yaw(out.q[-1]) == pytest.approx(0.5 * 199 / 200, abs=0.02)


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("part", ["_q", "_v"])
def test_a_state_that_is_not_finite_restarts_the_filter(part, smooth):
    """Defence in depth: should a step ever leave the estimate not finite (here injected: a NaN in the
    orientation or in the rate and bias, as a numerical failure would leave it), the filter restarts
    from the next sample (counted, outcome USED_AFTER_RESTART) instead of giving NaN from then on;
    the smoother starts a new stretch there. (A covariance that is not finite is already replaced
    by the identity where it is factorised, ``kernels._make_pd``.)"""
    t, gyro, accel = _still(400)
    gyro[:, 2] = 0.5
    ukf = QuaternionUKF(FilterConfig())
    first = ukf.run(t[:200], gyro[:200], accel[:200])
    assert first.status.state_resets == 0 and np.all(np.isfinite(first.q))
    getattr(ukf, part)[1] = np.nan
    out = ukf.run(t[200:], gyro[200:], accel[200:], smooth=smooth)
    assert out.outcome[0] == USED_AFTER_RESTART and np.all(out.outcome[1:] == USED)
    assert out.status.state_resets == 1 and out.status.time_jump_resets == 0
    assert np.all(np.isfinite(out.q)) and np.all(np.isfinite(out.covariance)) and np.all(np.isfinite(out.omega))
    assert _yaw(out.q[0]) == pytest.approx(0.0, abs=1e-6)                   # initialised again
    assert _yaw(out.q[-1]) == pytest.approx(0.5 * 199 / 200, abs=0.02)       # and integrating


def test_a_slightly_older_stamp_is_dropped_and_a_small_gap_bridged():
    t, gyro, accel = _still(200)
    t[50], t[51] = t[51], t[50]              # neighbours swapped by the transport
    t[120:] += 0.5                          # a 0.5 s gap: lost data, bridged
    out = run_filter(t, gyro, accel)
    assert out.outcome[51] == DROPPED_OUT_OF_ORDER and out.status.dropped_out_of_order == 1
    assert out.status.clamped_steps == 1 and out.status.time_jump_resets == 0


@pytest.mark.parametrize("rate", [5.0, 20.0, 1000.0])
def test_an_imu_at_any_rate_is_integrated_whole(rate):
    """5 Hz at 0.5 rad/s for 20 s is 10 rad of yaw: steps of 0.2 s are no gaps for an IMU that
    slow (the gap bound follows the typical step), so none is clamped. (Much slower, at 2 Hz, the
    generic process noise, a hand's angular accelerations, spreads the sigma points over most of a
    radian per step: a profile for such a sensor needs a smaller rate noise.)"""
    n = int(20 * rate) + 1
    t = np.arange(n) / rate
    gyro = np.tile([0.0, 0.0, 0.5], (n, 1))
    out = run_filter(t, gyro, np.tile(LEVEL, (n, 1)), FilterConfig(rest_seconds=0.0))
    assert out.status.clamped_steps == 0
    total = np.unwrap([_yaw(q) for q in out.q])[-1]
    assert total == pytest.approx(10.0, rel=0.015)


# -- node == batch on any input ------------------------------------------------------------------------------
_messy = st.lists(st.tuples(st.sampled_from(["ok", "ok", "ok", "repeat", "back", "far_back", "jump", "nan", "huge"]),
                            st.floats(-3.0, 3.0)), min_size=2, max_size=120)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=_messy, with_received=st.booleans(), constant=st.sampled_from([0.0, 0.005]))
def test_sample_by_sample_equals_the_whole_log_on_any_input(events, with_received, constant):
    """The node's per-message path (``step``) and the batch's (``run``) are one compiled rule: the
    same outcomes and estimates on random streams of repeated, older, far older, jumping,
    non-finite and huge samples, with or without receive times."""
    t_last, t, gyro, accel = 100.0, [], [], []
    for kind, rate in events:
        step = {"ok": 0.005, "repeat": 0.0, "back": -0.003, "far_back": -4.0, "jump": 30.0}.get(kind, 0.005)
        t_last += step
        t.append(t_last)
        g, a = [0.0, 0.0, rate], list(LEVEL)
        if kind == "nan":
            g[0] = math.nan
        if kind == "huge":
            a[1] = 1e9
        gyro.append(g)
        accel.append(a)
    t, gyro, accel = np.array(t), np.array(gyro), np.array(accel)
    received = 50.0 + 0.005 * np.arange(t.size) if with_received else None
    config = FilterConfig(constant_dt=constant)
    whole = QuaternionUKF(config).run(t, gyro, accel, received=received)
    one = QuaternionUKF(config)
    for k in range(t.size):
        outcome = one.advance(t[k], gyro[k], accel[k], None, math.nan if received is None else received[k])
        assert outcome == whole.outcome[k]
        np.testing.assert_array_equal(one.q, whole.q[k])
        np.testing.assert_array_equal(one.covariance, whole.covariance[k])
    assert repr(one.status) == repr(whole.status)          # (repr: NaN equals NaN)
