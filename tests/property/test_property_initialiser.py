"""Hypothesis properties of the no-prior initialiser: noise-free ranges along an arc of the
search circle give the vessel's position, wherever it is in the disc."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core.initialiser import InitialiserParams, append_epoch, empty_window, fit_window

PARAMS = InitialiserParams(
    search_centre_ne_m=(40.0, -30.0), search_radius_m=300.0, range_sigma_m=10.0
)


@settings(max_examples=25, deadline=None)
@given(
    radius_share=st.floats(0.0, 1.0),
    bearing=st.floats(-math.pi, math.pi),
    start=st.floats(-math.pi, math.pi),
    arc=st.floats(1.2, 2.5),
)
def test_noise_free_arc_recovers_a_still_vessel(
    radius_share: float, bearing: float, start: float, arc: float
) -> None:
    centre = np.asarray(PARAMS.search_centre_ne_m)
    target = centre + PARAMS.search_radius_m * math.sqrt(radius_share) * np.array(
        [math.cos(bearing), math.sin(bearing)]
    )
    window = empty_window((), PARAMS.window_epochs, 1)
    for k, ang in enumerate(np.linspace(start, start + arc, 25)):
        x = np.array([*(centre + 310.0 * np.array([math.cos(ang), math.sin(ang)])), -20.0])
        r = math.sqrt(float(((target - x[:2]) ** 2).sum()) + 400.0)
        window = append_epoch(window, 2.0 * k, x, np.array([r]))
    fit = fit_window(PARAMS, window)
    assert not fit.ambiguous[0]
    np.testing.assert_allclose(fit.position_ne_m[0], target, atol=0.5)
    assert fit.cost[0] < 1e-3
