"""Hypothesis properties of the robust range weights (estimator.core.consistency)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from estimator.core.consistency import robust_weights

innovations = st.floats(-1e4, 1e4, allow_nan=False)
variances = st.floats(1e-2, 1e6)
gates = st.floats(0.1, 100.0)
ks = st.floats(0.1, 10.0)


@given(innovations, variances, gates, ks)
def test_weights_are_in_0_1_and_missing_ranges_weigh_nothing(
    nu: float, s: float, gate: float, k: float
) -> None:
    for method in ("none", "gate", "huber"):
        w = robust_weights(method, np.array([nu, np.nan]), np.array([s, s]), gate, k)  # type: ignore[arg-type]
        assert 0.0 <= w[0] <= 1.0
        assert w[1] == 0.0


@given(innovations, variances, gates)
def test_gate_keeps_exactly_the_ranges_within_the_gate(nu: float, s: float, gate: float) -> None:
    w = robust_weights("gate", np.array([nu]), np.array([s]), gate, 1.0)[0]
    nis = nu * nu / s
    if abs(nis - gate) > 1e-9 * max(1.0, gate):
        assert w == (1.0 if nis <= gate else 0.0)


@given(innovations, innovations, variances, ks)
def test_huber_is_one_inside_k_non_increasing_and_bounds_the_influence(
    a: float, b: float, s: float, k: float
) -> None:
    nu = np.array([a, b])
    w = robust_weights("huber", nu, np.array([s, s]), 9.0, k)
    r = np.abs(nu) / np.sqrt(s)
    for wi, ri in zip(w, r, strict=True):
        if ri <= k:
            assert wi == 1.0
        assert wi * ri <= k * (1 + 1e-12) or ri <= k  # influence w·r never exceeds k
    if r[0] <= r[1]:
        assert w[0] >= w[1] - 1e-12
