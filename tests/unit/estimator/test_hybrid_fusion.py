"""Hybrid fusion (``[filter] fusion = "hybrid"``) and the iterated correction in the tracker:
the own ranges' information × N, so that one fusion round on a complete graph is the
centralised correction; ``iterations`` > 1 routes the correction through the iterated EKF."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core import dekf
from estimator.core.models import SURFACE_MODEL
from estimator.core.scenario import (
    FilterConfig,
    ScenarioError,
    measurement_scale,
    paper_scenario,
    tracker_params,
)
from estimator.core.tracker import correct_with_check, initial_tracker_state, make_tracker_params
from estimator.core.types import FloatArray


def _state_and_ranges(seed: int, n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    rng = np.random.default_rng(seed)
    mean = np.array([[5.0, 0.0, 0.2, 0.2], [15.0, 10.0, 0.2, 0.2]]) + rng.normal(0, 3, (2, 4))
    cov = np.broadcast_to(np.diag([100.0, 100.0, 1.0, 1.0]), (2, 4, 4)).copy()
    positions = np.column_stack(
        [rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), np.full(n, -20.0)]
    )
    ranges = rng.uniform(20.0, 80.0, (n, 2))
    return mean, cov, positions, ranges


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5))
def test_complete_graph_hybrid_round_is_the_centralised_correction(seed: int, n: int) -> None:
    mean, cov, positions, ranges = _state_and_ranges(seed, n)
    params = make_tracker_params(model=SURFACE_MODEL, measurement_scale=float(n))
    state = initial_tracker_state(params, mean, cov, np.zeros(n))
    _, msg, _ = correct_with_check(params, state, ranges, positions)
    weights = dekf.metropolis_weights(~np.eye(n, dtype=bool))  # complete graph: 1/N each
    z, omega = dekf.fuse(weights, msg.information_vector, msg.information_matrix)
    # centralised: the prior once, every tracker's range once
    z0, omega0 = dekf.information_form(mean, cov)
    z_c, omega_c = z0.copy(), omega0.copy()
    for i in range(n):
        zi, oi = dekf.correct(SURFACE_MODEL, mean, cov, ranges[i], positions[i], 10.0)
        z_c += zi - z0
        omega_c += oi - omega0
    for i in range(n):
        np.testing.assert_allclose(omega[i], omega_c, rtol=1e-10)
        np.testing.assert_allclose(z[i], z_c, rtol=1e-10, atol=1e-9)


def test_scale_override_per_agent_equals_the_params_scale() -> None:
    mean, cov, positions, ranges = _state_and_ranges(4, 3)
    base = make_tracker_params(model=SURFACE_MODEL)
    scaled = make_tracker_params(model=SURFACE_MODEL, measurement_scale=3.0)
    state = initial_tracker_state(base, mean, cov, np.zeros(3))
    _, by_params, _ = correct_with_check(scaled, state, ranges, positions)
    _, by_arg, _ = correct_with_check(base, state, ranges, positions, np.full((3, 1), 3.0))
    np.testing.assert_array_equal(by_params.information_matrix, by_arg.information_matrix)
    _, plain, _ = correct_with_check(base, state, ranges, positions)
    assert not np.allclose(plain.information_matrix, by_arg.information_matrix)
    # a companion's call (no leading axes, ω from its scenario's N) gives the batch's row
    one = initial_tracker_state(scaled, mean, cov, np.asarray(0.0))
    _, row, _ = correct_with_check(scaled, one, ranges[1], positions[1])
    np.testing.assert_allclose(row.information_matrix, by_arg.information_matrix[1], rtol=1e-13)
    np.testing.assert_allclose(row.information_vector, by_arg.information_vector[1], rtol=1e-13)


def test_iterations_route_through_the_iterated_correction() -> None:
    mean, cov, positions, ranges = _state_and_ranges(7, 2)
    one = make_tracker_params(model=SURFACE_MODEL)
    three = make_tracker_params(model=SURFACE_MODEL, iterations=3)
    state = initial_tracker_state(one, mean, cov, np.zeros(2))
    _, m1, c1 = correct_with_check(one, state, ranges, positions)
    _, m3, c3 = correct_with_check(three, state, ranges, positions)
    assert not np.allclose(m1.information_vector, m3.information_vector)
    np.testing.assert_array_equal(c1.nis, c3.nis)  # the check is against the prediction


def test_scenario_fields_reach_the_tracker_params() -> None:
    sc = paper_scenario("sync", trackers=3)
    assert measurement_scale(sc) == 1.0
    hybrid = paper_scenario("sync", trackers=3, filter=FilterConfig(fusion="hybrid", iterations=2))
    params = tracker_params(hybrid)
    assert params.measurement_scale == 3.0
    assert params.iterations == 2


@pytest.mark.parametrize(
    ("kwargs", "key"), [({"fusion": "star"}, "filter.fusion"), ({"iterations": 0}, "iterations")]
)
def test_bad_filter_values_name_the_key(kwargs: dict[str, object], key: str) -> None:
    with pytest.raises(ScenarioError, match=key):
        FilterConfig(**kwargs)  # type: ignore[arg-type]


def test_make_tracker_params_rejects_bad_scale_and_iterations() -> None:
    with pytest.raises(ValueError, match="measurement_scale"):
        make_tracker_params(model=SURFACE_MODEL, measurement_scale=0.0)
    with pytest.raises(ValueError, match="iterations"):
        make_tracker_params(model=SURFACE_MODEL, iterations=0)
