"""Fleet time from SYSTEM_TIME and the epoch; the deadline rate limiter and its overruns."""

from __future__ import annotations

import pytest

from estimator.clock import FleetClock, HostClock, RateLimiter, step_of

EPOCH = 1_767_225_600.0


def test_fleet_time_is_unix_minus_epoch_and_stamps_follow_boot_time() -> None:
    clock = FleetClock(EPOCH)
    assert not clock.has_time
    assert clock.fleet_time_of_boot_ms(5000) is None
    # Unix time epoch + 12.3 s when the autopilot had been up 2.0 s.
    assert clock.on_system_time(round((EPOCH + 12.3) * 1e6), 2000)
    assert clock.has_time
    assert clock.latest_t_s == pytest.approx(12.3)
    assert clock.fleet_time_of_boot_ms(2000) == pytest.approx(12.3)
    assert clock.fleet_time_of_boot_ms(2100) == pytest.approx(12.4)
    assert step_of(clock.fleet_time_of_boot_ms(2100) or 0.0, 0.1) == 124


def test_no_unix_time_means_no_fleet_time() -> None:
    clock = FleetClock(EPOCH)
    assert not clock.on_system_time(0, 1234)  # ArduPilot without GPS time
    assert not clock.has_time


def test_auto_epoch_is_the_first_unix_second_seen() -> None:
    clock = FleetClock(None)
    assert clock.on_system_time(1_800_000_123_250_000, 0)
    assert clock.epoch_unix_s == 1_800_000_123.0
    assert clock.latest_t_s == pytest.approx(0.25)


def test_adopting_the_fleet_epoch_shifts_fleet_time() -> None:
    clock = FleetClock(None)
    clock.on_system_time(round((EPOCH + 100.0) * 1e6), 0)
    clock.set_epoch(EPOCH)
    assert clock.fleet_time_of_boot_ms(500) == pytest.approx(100.5)


def test_a_time_jump_is_followed_and_counted() -> None:
    clock = FleetClock(EPOCH)
    clock.on_system_time(round((EPOCH + 10.0) * 1e6), 10_000)
    clock.on_system_time(round((EPOCH + 50.0) * 1e6), 11_000)  # GPS time stepped 39 s
    assert clock.jumps == 1
    assert clock.fleet_time_of_boot_ms(11_000) == pytest.approx(50.0)
    assert clock.last_jump_s == pytest.approx(39.0)


def test_on_the_host_clock_a_system_time_jump_is_counted_but_not_followed() -> None:
    clock = HostClock(EPOCH, wall=lambda: EPOCH + 20.0)
    clock.on_system_time(round((EPOCH + 10.0) * 1e6), 10_000)
    clock.on_system_time(round((EPOCH + 11.3) * 1e6), 11_000)  # 0.3 s: jitter, not a jump
    assert clock.jumps == 0
    clock.on_system_time(round((EPOCH + 2.0) * 1e6), 12_000)  # stepped back 10 s
    assert clock.jumps == 1 and clock.last_jump_s == pytest.approx(-10.0, abs=0.31)
    assert clock.now_t_s() == pytest.approx(20.0)


def test_invalid_epochs_are_rejected() -> None:
    with pytest.raises(ValueError, match="epoch"):
        FleetClock(float("nan"))
    with pytest.raises(ValueError, match="epoch"):
        FleetClock(None).set_epoch(-1.0)


def test_rate_limiter_keeps_absolute_deadlines() -> None:
    now = [0.0]
    limiter = RateLimiter(0.1, clock=lambda: now[0])
    assert limiter.due()  # the first deadline is now
    assert not limiter.due()
    now[0] = 0.099
    assert not limiter.due()
    assert limiter.remaining_s() == pytest.approx(0.001)
    now[0] = 0.105  # 5 ms late: the next deadline stays at 0.2 (no drift)
    assert limiter.due()
    assert limiter.next_deadline_s == pytest.approx(0.2)
    assert limiter.overruns == 0


def test_rate_limiter_counts_an_overrun_and_rephases_without_a_burst() -> None:
    now = [0.0]
    limiter = RateLimiter(0.1, clock=lambda: now[0])
    limiter.due()
    now[0] = 0.45  # more than a period late
    assert limiter.due()
    assert limiter.overruns == 1
    assert limiter.next_deadline_s == pytest.approx(0.55)
    assert not limiter.due()  # no catch-up burst
    assert limiter.ticks == 2


def test_rate_limiter_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="period_s"):
        RateLimiter(0.0)
