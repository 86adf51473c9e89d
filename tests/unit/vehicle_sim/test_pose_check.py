"""Tests of vehicle_sim.core.pose_check: which received poses ``--targets-only`` may use."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core.frames import DEFAULT_ORIGIN, geodetic_to_ned
from estimator.wire import MAX_RANGE_M, RangesMessage
from vehicle_sim.core.pose_check import (
    LIMIT_MAX_DOWN_M,
    LIMIT_MAX_POSE_DISTANCE_M,
    PoseBounds,
    check_pose,
)
from vehicle_sim.core.range_sensor import RangeSensorParams, measure_ranges
from vehicle_sim.core.vessel import paper_case_vessels, vessel_state_at

BOUNDS = PoseBounds()
STILL = (0.0, 0.0, 0.0)


def reason(*args: object, **kwargs: object) -> str | None:
    verdict = check_pose(*args, **kwargs)  # type: ignore[arg-type]
    return None if verdict is None else verdict.reason


def test_a_sane_pose_is_accepted() -> None:
    assert check_pose(12.3, (150.0, -40.0, -30.0), (5.0, 1.0, -0.5), BOUNDS) is None
    assert (
        check_pose(
            12.3,
            np.array([150.0, -40.0, -30.0]),
            np.array([5.0, 1.0, -0.5]),
            BOUNDS,
            fleet_newest_t_s=12.2,
            step_t_s=12.0,
        )
        is None
    )


def test_a_home_truncated_to_zero_zero_is_far() -> None:
    # The observed bug: PX4 home 0°, 0° instead of the fleet origin (CMAC).
    far = geodetic_to_ned(0.0, 0.0, 0.0, DEFAULT_ORIGIN)
    assert math.hypot(far[0], far[1]) > 1e7
    verdict = check_pose(5.0, far, STILL, BOUNDS)
    assert verdict is not None and verdict.reason == "far"
    assert "km from the fleet origin" in verdict.detail


def test_horizontal_and_vertical_bounds() -> None:
    assert reason(0.0, (100_000.0, 0.0, 0.0), STILL, BOUNDS) is None  # on the bound
    assert reason(0.0, (70_800.0, 70_800.0, 0.0), STILL, BOUNDS) == "far"  # 100.1 km
    assert reason(0.0, (0.0, 0.0, -10_000.0), STILL, BOUNDS) is None
    assert reason(0.0, (0.0, 0.0, 10_001.0), STILL, BOUNDS) == "far"
    assert reason(0.0, (0.0, 0.0, -10_001.0), STILL, BOUNDS) == "far"
    small = PoseBounds(max_horizontal_m=500.0)
    assert reason(0.0, (400.0, 400.0, 0.0), STILL, small) == "far"


def test_speed_bound() -> None:
    assert reason(0.0, STILL, (120.0, 160.0, 0.0), BOUNDS) is None  # 200 m/s
    assert reason(0.0, STILL, (0.0, 0.0, 200.5), BOUNDS) == "speed"
    verdict = check_pose(0.0, STILL, (3000.0, 0.0, 0.0), BOUNDS)
    assert verdict is not None and "3000 m/s" in verdict.detail


def test_time_bounds() -> None:
    assert reason(70.0, STILL, STILL, BOUNDS) is None  # nothing to compare with yet
    assert reason(70.0, STILL, STILL, BOUNDS, fleet_newest_t_s=10.0) is None  # 60 s ahead
    assert reason(70.1, STILL, STILL, BOUNDS, fleet_newest_t_s=10.0) == "time"
    assert reason(1e12, STILL, STILL, BOUNDS, fleet_newest_t_s=10.0) == "time"
    assert reason(40.0, STILL, STILL, BOUNDS, step_t_s=50.0) is None  # 10 s behind
    assert reason(39.9, STILL, STILL, BOUNDS, step_t_s=50.0) == "time"
    assert reason(-1e12, STILL, STILL, BOUNDS, step_t_s=50.0) == "time"
    # Behind the fleet's newest is fine (a slower vehicle), only the step matters.
    assert reason(5.0, STILL, STILL, BOUNDS, fleet_newest_t_s=50.0, step_t_s=6.0) is None


@pytest.mark.parametrize(
    ("t", "p", "v"),
    [
        (math.nan, STILL, STILL),
        (math.inf, STILL, STILL),
        (0.0, (math.nan, 0.0, 0.0), STILL),
        (0.0, STILL, (0.0, -math.inf, 0.0)),
        (0.0, (1.0, 2.0), STILL),
        (0.0, STILL, (1.0, 2.0, 3.0, 4.0)),
        (0.0, "abc", STILL),
        (0.0, STILL, None),
        ("soon", STILL, STILL),
        (10**400, STILL, STILL),
    ],
)
def test_invalid_inputs_are_rejected_not_raised(t: object, p: object, v: object) -> None:
    assert reason(t, p, v, BOUNDS) == "invalid"


def test_which_check_wins_is_stable() -> None:
    # Far and fast and late: the first failing check names the reason.
    assert reason(1e9, (1e8, 0.0, 0.0), (1e4, 0.0, 0.0), BOUNDS, fleet_newest_t_s=0.0) == "far"
    assert reason(1e9, STILL, (1e4, 0.0, 0.0), BOUNDS, fleet_newest_t_s=0.0) == "speed"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_horizontal_m": 0.0},
        {"max_horizontal_m": -1.0},
        {"max_horizontal_m": math.nan},
        {"max_horizontal_m": LIMIT_MAX_POSE_DISTANCE_M * 1.01},
        {"max_down_m": LIMIT_MAX_DOWN_M * 2},
        {"max_speed_mps": math.inf},
        {"max_ahead_s": True},
        {"max_behind_s": "10"},
    ],
)
def test_bounds_are_validated(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        PoseBounds(**kwargs)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- properties

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
# Mostly near the fleet (so that many poses are accepted), sometimes anything at all.
COORD = st.one_of(st.floats(-2e5, 2e5), st.floats(-2e4, 2e4), ANY_FLOAT)
VELOCITY = st.one_of(st.floats(-150.0, 150.0), ANY_FLOAT)
VECTOR = st.tuples(COORD, COORD, COORD)
BOUNDS_ST = st.builds(
    PoseBounds,
    max_horizontal_m=st.floats(1.0, LIMIT_MAX_POSE_DISTANCE_M),
    max_down_m=st.floats(1.0, LIMIT_MAX_DOWN_M),
    max_speed_mps=st.floats(1.0, 1e4),
    max_ahead_s=st.floats(0.1, 1e6),
    max_behind_s=st.floats(0.1, 1e6),
)


@settings(max_examples=400, deadline=None)
@given(
    t=ANY_FLOAT,
    p=VECTOR,
    v=st.tuples(VELOCITY, VELOCITY, VELOCITY),
    bounds=st.one_of(st.just(BOUNDS), BOUNDS_ST),
    newest=st.one_of(st.none(), ANY_FLOAT),
    step=st.one_of(st.none(), ANY_FLOAT),
)
def test_any_floats_never_raise(
    t: float,
    p: tuple[float, float, float],
    v: tuple[float, float, float],
    bounds: PoseBounds,
    newest: float | None,
    step: float | None,
) -> None:
    verdict = check_pose(t, p, v, bounds, fleet_newest_t_s=newest, step_t_s=step)
    if verdict is None:
        assert all(math.isfinite(x) for x in (t, *p, *v))
        assert math.hypot(p[0], p[1]) <= bounds.max_horizontal_m
        assert abs(p[2]) <= bounds.max_down_m
    else:
        assert verdict.reason in ("invalid", "far", "speed", "time")
        assert verdict.detail


@settings(max_examples=300, deadline=None)
@given(
    p=VECTOR,
    bounds=st.one_of(st.just(BOUNDS), BOUNDS_ST),
    case=st.sampled_from(["sync", "spread"]),
    t=st.floats(0.0, 3600.0),
    noise=st.lists(st.floats(-8.0, 8.0), min_size=3, max_size=3),
)
def test_an_accepted_pose_gives_ranges_the_wire_carries(
    p: tuple[float, float, float],
    bounds: PoseBounds,
    case: str,
    t: float,
    noise: list[float],
) -> None:
    """Ranges from an accepted pose to the scenario's vessels, with the sensor's noise (|z| ≤ 8σ)
    and the negative ones clipped to 0 as the simulator does, always fit a RANGES message."""
    if check_pose(t, p, STILL, bounds) is not None:
        return
    q, _ = vessel_state_at(paper_case_vessels(case), t)  # type: ignore[arg-type]
    ranges = measure_ranges(
        np.array([p]), q, np.array([noise]), np.ones((1, 3)), RangeSensorParams()
    )[0]
    ranges = np.maximum(ranges, 0.0)
    assert np.all(np.isfinite(ranges)) and np.all(ranges <= MAX_RANGE_M)
    RangesMessage(sender=1, k=0, t_s=t, target_ids=np.arange(1, 4), range_m=ranges)
