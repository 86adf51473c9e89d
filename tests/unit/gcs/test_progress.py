"""``up``'s progress line and step figures, from status bodies and truth (pure parts)."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.wire import StatusMessage, TruthMessage, encode, key_status, key_truth
from gcs import progress


def _status(k: int, engagement: str = "streaming", **counters: int) -> dict[str, object]:
    return {"k": k, "engagement": engagement, "counters": counters}


def test_companion_steps_and_the_summary() -> None:
    steps = progress.companion_steps(
        {2: _status(999, missed_steps=100, fused_partial=7), 1: _status(999)}
    )
    assert [(c.sysid, c.steps, c.missed_steps, c.fused_partial) for c in steps] == [
        (1, 1000, 0, 0),
        (2, 1000, 100, 7),
    ]
    assert steps[1].as_json() == {
        "steps": 1000, "missed_steps": 100, "missed_fraction": 0.1, "fused_partial": 7,
    }  # fmt: skip
    line = progress.steps_summary(steps)
    assert "1: 1000 steps, missed 0 (0.0%)" in line and "2: 1000 steps, missed 100 (10.0%)" in line
    assert "fused without every peer 7" in line
    assert progress.steps_summary([]) == "companions: no status heard"


def test_bad_counters_count_as_zero() -> None:
    (c,) = progress.companion_steps({1: {"k": "x", "counters": {"missed_steps": -3}}})
    assert (c.steps, c.missed_steps, c.missed_fraction) == (0, 0, 0.0)


@pytest.mark.parametrize(("missed", "warned"), [(50, False), (51, True), (0, False)])
def test_speed_warning_above_five_percent(missed: int, warned: bool) -> None:
    steps = progress.companion_steps({1: _status(999, missed_steps=missed), 2: _status(999)})
    warning = progress.speed_warning(steps, "speedup 8")
    assert (warning is not None) == warned
    if warning:
        assert f"companion 1 missed {missed} of 1000 steps (5.1%)" in warning
        assert "speedup 8 is more than this machine sustains" in warning


def test_progress_line() -> None:
    status = {1: _status(400), 3: _status(400, "waiting")}
    line = progress.progress_line("up", 40.0, status, 3, 4.2)
    assert line == "up: t 40 s; engaged 1/3 (1:streaming 2:— 3:waiting); RMSE so far 4.20 m"
    assert progress.progress_line("up", 0.0, {}, 1, None).endswith("RMSE so far —")


def test_rmse_so_far_from_status_and_truth() -> None:
    feed = progress.FleetFeed("f")
    truth = TruthMessage(
        k=10, t_s=1.0, target_ids=np.array([1, 2]),
        target_position_ned_m=np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]),
        target_velocity_ned_mps=np.zeros((2, 3)), vehicle_sysids=np.array([1]),
        vehicle_position_ned_m=np.zeros((1, 3)), vehicle_attitude_rad=np.zeros((1, 3)),
    )  # fmt: skip
    feed.on_truth(key_truth("f"), encode(truth, "f"))
    body = {"k": 10, "estimates": [{"id": 1, "position_ned_m": [3.0, 4.0, 0.0]},
                                   {"id": 2, "position_ned_m": [10.0, 0.0, 0.0]}]}  # fmt: skip
    status = StatusMessage(k=10, t_s=1.0, body=body, sender=1)
    feed.on_status(key_status("f", 1), encode(status, "f"))
    feed.on_status(key_status("f", 1), b"garbage")
    rmse = progress.RmseAccumulator()
    rmse.add(feed)
    rmse.add(feed)  # the same step is counted once
    assert rmse.samples == 2 and rmse.rmse_m == pytest.approx(np.sqrt(25 / 2))
    assert feed.invalid == 1
    assert progress.RmseAccumulator().rmse_m is None


def test_duration_counts_fleet_seconds_once_heard() -> None:
    clock = progress.FleetDuration(10.0, wall_start_s=100.0)
    assert not clock.done(105.0) and clock.elapsed_s(105.0) == 5.0  # wall stands in
    clock.see(None, 105.0)
    assert clock.elapsed_s(106.0) == 6.0
    clock.see(50.0, 106.0)  # fleet time from now on: 6 s went before it
    clock.see(52.0, 107.0)
    assert clock.elapsed_s(500.0) == 8.0 and not clock.done(500.0)  # a stalled fleet: no end
    clock.see(51.0, 501.0)  # an older sample does not go back
    clock.see(54.0, 502.0)
    assert clock.done(502.0)
    fast = progress.FleetDuration(10.0, wall_start_s=0.0)
    fast.see(0.0, 0.0)
    fast.see(10.0, 1.0)  # speedup 10: 10 fleet seconds in 1 wall second
    assert fast.done(1.0)
    assert not progress.FleetDuration(None, wall_start_s=0.0).done(1e9)
