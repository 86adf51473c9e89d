"""The optional compiled DEKF kernels (estimator.core.compiled) against the numpy reference.

Each dekf function is called twice on the same input, with ``HULLWATCH_COMPILED`` off (numpy,
the reference) and on (numba); the results must agree to 1e-12 and keep numpy's memory layout.
The compiled side is skipped where numba is not importable.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core import compiled, dekf
from estimator.core.models import PAPER_MODEL
from estimator.core.types import FloatArray

pytest.importorskip("numba")

BATCH = (70, 3)  # 210 matrices: past the unrolled path's threshold, over a partial block


def _spd(rng: np.random.Generator, n: int, shape: tuple[int, ...] = BATCH) -> FloatArray:
    x = rng.standard_normal((*shape, n, n))
    return np.asarray(x @ np.swapaxes(x, -1, -2) + 0.5 * np.eye(n))


def _both(
    monkeypatch: pytest.MonkeyPatch, fn: Callable[..., Any], *args: Any
) -> tuple[tuple[FloatArray, ...], tuple[FloatArray, ...]]:
    out = []
    for flag in ("0", "1"):
        monkeypatch.setenv("HULLWATCH_COMPILED", flag)
        result = fn(*args)
        out.append(result if isinstance(result, tuple) else (result,))
    return out[0], out[1]


def _assert_same(reference: tuple[FloatArray, ...], fast: tuple[FloatArray, ...]) -> None:
    for a, b in zip(reference, fast, strict=True):
        assert a.shape == b.shape
        assert a.strides == b.strides  # numpy's layout: later products take the same paths
        np.testing.assert_allclose(b, a, rtol=0.0, atol=1e-12)


def test_the_kernels_load_and_the_environment_turns_them_off(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HULLWATCH_COMPILED", "1")
    assert compiled.kernels() is not None
    monkeypatch.setenv("HULLWATCH_COMPILED", "off")
    assert compiled.kernels() is None


@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([4, 6]))
def test_inverse_information_and_state_form_equal_numpy(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    P = _spd(rng, n)
    x = rng.standard_normal((*BATCH, n))
    with pytest.MonkeyPatch.context() as mp:
        _assert_same(*_both(mp, dekf.inverse_spd, P))
        _assert_same(*_both(mp, dekf.information_form, x, P))
        # state_form as the filter calls it: Ω fused in C order, and Ω straight from an inverse
        _assert_same(*_both(mp, dekf.state_form, x, P))
        mp.setenv("HULLWATCH_COMPILED", "0")
        strided = dekf.inverse_spd(P)
        _assert_same(*_both(mp, dekf.state_form, x, strided))


@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), axes=st.sampled_from([2, 3]))
def test_constant_velocity_prediction_equals_numpy(seed: int, axes: int) -> None:
    rng = np.random.default_rng(seed)
    n = 2 * axes
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HULLWATCH_COMPILED", "0")
        P = dekf.inverse_spd(_spd(rng, n))  # the layout a posterior has
        Q = _spd(rng, n, ())
        x = rng.standard_normal((*BATCH, n))
        _assert_same(*_both(mp, dekf.predict_constant_velocity, x, P, 0.1, axes, Q))
        contiguous = np.ascontiguousarray(P)
        _assert_same(*_both(mp, dekf.predict_constant_velocity, x, contiguous, 0.1, axes, Q))


def test_a_matrix_that_is_not_positive_definite_gives_nan_only_for_itself(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(7)
    P = _spd(rng, 6)
    P[5, 1] = -np.eye(6)
    P[9, 2, 0, 0] = np.nan
    reference, fast = _both(monkeypatch, dekf.inverse_spd, P)
    assert np.isnan(fast[0][5, 1]).all() and np.isnan(fast[0][9, 2]).all()
    assert np.isfinite(np.delete(fast[0].reshape(-1, 36), [16, 29], axis=0)).all()
    np.testing.assert_array_equal(np.isnan(fast[0]), np.isnan(reference[0]))
    ok = ~np.isnan(reference[0])
    np.testing.assert_allclose(fast[0][ok], reference[0][ok], rtol=0.0, atol=1e-12)


@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), robust=st.booleans())
def test_correction_equals_numpy(seed: int, robust: bool) -> None:
    """Lines 6–11 with some ranges missing, with and without robust weights."""
    rng = np.random.default_rng(seed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HULLWATCH_COMPILED", "0")
        P = dekf.predict_constant_velocity(
            rng.standard_normal((*BATCH, 6)), dekf.inverse_spd(_spd(rng, 6)), 0.1, 3, np.eye(6)
        )[1]
        x = 50.0 * rng.standard_normal((*BATCH, 6))
        position = 50.0 * rng.standard_normal((BATCH[0], 3))
        ranges = np.abs(100.0 + 10.0 * rng.standard_normal(BATCH))
        ranges[rng.random(BATCH) < 0.3] = np.nan
        weight = rng.random(BATCH) if robust else None
        _assert_same(*_both(mp, dekf.correct, PAPER_MODEL, x, P, ranges, position, 10.0, weight))


def test_correction_without_ranges_and_with_a_bad_covariance_equals_numpy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The fused kernel's other branches: no range at all (the information form alone, in C
    order), and a covariance that is not positive definite (NaN for that filter only)."""
    rng = np.random.default_rng(3)
    P = _spd(rng, 6)
    x = 50.0 * rng.standard_normal((*BATCH, 6))
    position = 50.0 * rng.standard_normal((BATCH[0], 3))
    none = np.full(BATCH, np.nan)
    _assert_same(*_both(monkeypatch, dekf.correct, PAPER_MODEL, x, P, none, position, 10.0))
    bad = P.copy()
    bad[4, 1] = -np.eye(6)
    ranges = np.abs(100.0 + 10.0 * rng.standard_normal(BATCH))
    reference, fast = _both(monkeypatch, dekf.correct, PAPER_MODEL, x, bad, ranges, position, 10.0)
    for a, b in zip(reference, fast, strict=True):
        assert np.isnan(b[4, 1]).all()
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(b[~np.isnan(a)], a[~np.isnan(a)], rtol=0.0, atol=1e-12)
