"""The batch runner with ``filter.prior = "none"``: search circle, initialised tracks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from estimator.core.scenario import paper_scenario, search_radius_flown_m
from gcs.batch import BatchConfig, run_batch

CENTRE_NE_M = (120.0, -90.0)  # the vessels are about 150 m from the disc's centre


def test_tracks_are_initialised_from_own_ranges_and_the_error_falls() -> None:
    sc = paper_scenario("spread", 3)
    f = replace(sc.filter, prior="none", search_centre_ne_m=CENTRE_NE_M, search_radius_m=300.0)
    sc = replace(sc, duration_s=40.0, filter=f)
    (run,), _ = run_batch([BatchConfig(scenario=sc, seeds=2)])
    error = np.linalg.norm(
        run.estimate_position_ned_m - run.target_position_ned_m[:, :, None], axis=-1
    )  # (S, T, N, M)
    # t = 0: the placeholder at the disc's centre, far from every vessel.
    assert error[:, 0].min() > 100.0
    # Every tracker holds every track (own fit or fused) well before the end ...
    fixed = run.sigma_position_m < sc.filter.search_radius_m
    assert fixed[:, -1].all()
    first = fixed.all(axis=(2, 3)).argmax(axis=1)
    assert (run.t_s[first] < 30.0).all()
    # ... and the error has fallen to a tracking error.
    assert error[:, -1].max() < 30.0
    # The trackers flew the search circle before the tracks were found.
    assert np.allclose(run.radius_m[:, 0], search_radius_flown_m(sc))
    np.testing.assert_allclose(
        run.centre_ned_m[:, 0, :, :2], np.broadcast_to(CENTRE_NE_M, (2, 3, 2))
    )


def test_given_prior_is_unchanged_by_the_initialiser_fields() -> None:
    sc = replace(paper_scenario("spread", 2), duration_s=4.0)
    moved = replace(sc, filter=replace(sc.filter, search_radius_m=123.0))  # prior = "given"
    (a,), _ = run_batch([BatchConfig(scenario=sc, seeds=1)])
    (b,), _ = run_batch([BatchConfig(scenario=moved, seeds=1)])
    np.testing.assert_array_equal(a.estimate_position_ned_m, b.estimate_position_ned_m)
