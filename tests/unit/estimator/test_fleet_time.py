"""Fleet time on real autopilots: host clock, the autopilot's drift against it, pose timing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.clock import HostClock
from estimator.core.fleet_time import (
    ClockSkew,
    extrapolate_position,
    host_fleet_time,
    host_step,
    observe_skew,
)

EPOCH = 1_700_000_000.0


def test_host_fleet_time_scales_with_the_speedup() -> None:
    assert host_fleet_time(EPOCH + 12.3456, EPOCH, 1.0) == pytest.approx(12.346)
    assert host_fleet_time(EPOCH + 10.0, EPOCH, 4.0) == pytest.approx(40.0)


@given(st.floats(0.0, 1e6, allow_nan=False), st.sampled_from([0.05, 0.1, 0.2]))
def test_host_step_is_the_step_that_has_begun(t: float, dt: float) -> None:
    k = host_step(t, dt)
    assert k * dt <= t + 1e-5 * max(1.0, t)
    assert (k + 1) * dt > t - 1e-5 * max(1.0, t)


def feed(skew: ClockSkew, fleet_s: np.ndarray, boot_s: np.ndarray) -> ClockSkew:
    for t, b in zip(fleet_s, boot_s, strict=True):
        skew = observe_skew(skew, float(t), float(b))
    return skew


def test_an_autopilot_that_keeps_up_has_no_lag() -> None:
    t = np.arange(0.0, 60.0, 0.05)
    jitter = np.random.default_rng(0).uniform(0.0, 0.004, t.size)  # reception delays
    skew = feed(ClockSkew(), t + 100.0, t + 7.0 - jitter)
    assert abs(skew.lag_s) < 0.01
    assert skew.rate == pytest.approx(1.0, abs=1e-3)
    assert 29.5 <= skew.span_s <= 31.0  # the window, not the whole run


def test_an_autopilot_that_cannot_keep_up_lags_at_its_rate() -> None:
    t = np.arange(0.0, 60.0, 0.05)
    skew = feed(ClockSkew(), t, 0.9 * t)  # its simulation runs at 0.9x the fleet clock
    assert skew.rate == pytest.approx(0.9, abs=1e-3)
    assert 0.1 * (skew.span_s - 3.0) <= skew.lag_s <= 0.1 * skew.span_s + 1e-9
    assert skew.lag_s > 2.6


def test_late_receptions_are_not_a_lag() -> None:
    """A busy receiver stamps some messages late (never early): the window's ends take the
    least-delayed sample of their buckets, so a late last message is no lag."""
    t = np.arange(0.0, 20.0, 0.05)
    late = np.zeros(t.size)
    late[-3:] = 0.4  # the newest three arrive 0.4 s late
    late[5] = 0.3
    skew = feed(ClockSkew(), t + late, t)
    assert abs(skew.lag_s) < 1e-9 and skew.rate == pytest.approx(1.0, abs=1e-9)


def test_a_reboot_starts_the_window_again() -> None:
    t = np.arange(0.0, 20.0, 0.5)
    skew = feed(ClockSkew(), t, 0.5 * t + 100.0)
    assert skew.lag_s > 9.0
    skew = observe_skew(skew, 20.5, 0.3)  # boot time back near 0
    assert observe_skew(skew, 20.6, 0.29).reboots == 1  # a few ms out of order: no reboot
    assert skew.reboots == 1 and skew.lag_s == 0.0 and skew.rate == 1.0
    skew = feed(skew, np.arange(21.0, 30.0, 0.5), np.arange(21.0, 30.0, 0.5) - 20.2)
    assert abs(skew.lag_s) < 1e-9


@given(st.lists(st.tuples(st.floats(allow_nan=True), st.floats(allow_nan=True)), max_size=50))
def test_skew_never_raises_and_stays_finite(pairs: list[tuple[float, float]]) -> None:
    skew = ClockSkew()
    for t, b in pairs:
        skew = observe_skew(skew, t, b)
    assert math.isfinite(skew.lag_s) or abs(skew.lag_s) == math.inf
    assert all(math.isfinite(x) for pair in skew.samples for x in pair)


def test_extrapolate_position_is_bounded() -> None:
    p, v = np.array([1.0, 2.0, -20.0]), np.array([2.0, 0.0, 0.0])
    assert np.allclose(extrapolate_position(p, v, 10.0, 10.05, 0.5), [1.1, 2.0, -20.0])
    assert np.allclose(extrapolate_position(p, v, 10.0, 9.95, 0.5), [0.9, 2.0, -20.0])
    assert np.allclose(extrapolate_position(p, v, 10.0, 30.0, 0.5), [2.0, 2.0, -20.0])


def test_host_clock_follows_the_wall_clock_and_measures_skew() -> None:
    now = [EPOCH + 5.0]
    clock = HostClock(None, speedup=2.0, wall=lambda: now[0])
    assert clock.has_time
    assert clock.now_t_s() == pytest.approx(2.0 * (EPOCH + 5.0 - math.floor(EPOCH + 5.0)))
    clock.set_epoch(EPOCH)
    assert clock.now_t_s() == pytest.approx(10.0)
    # The autopilot's boot clock runs at 1.5 sim-s per wall-s while the fleet runs at 2.
    for i in range(200):
        now[0] = EPOCH + 5.0 + 0.1 * i
        assert clock.fleet_time_of_boot_ms(round(1000 * 1.5 * 0.1 * i)) == pytest.approx(
            10.0 + 0.2 * i, abs=1e-3
        )
    assert clock.skew.rate == pytest.approx(0.75, abs=1e-3)
    assert clock.skew.lag_s > 1.0


def test_host_clock_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="speedup"):
        HostClock(EPOCH, speedup=0.0)
    with pytest.raises(ValueError, match="epoch"):
        HostClock(float("nan"))
