"""Tests of vehicle_sim.core.range_sensor: eq. (4), epochs, dropout and the shared noise streams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.core.types import NonFiniteInputError
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_sensor_epoch,
    draw_sensor_epochs,
    is_measurement_step,
    measure_ranges,
    sensor_rngs,
)

PARAMS = RangeSensorParams()


def test_hand_values() -> None:
    # 3-4-5 triangle; σ = 10 m, so a unit noise adds 10 m.
    ranges = measure_ranges(
        [[0.0, 0.0, 0.0]], [[3.0, 4.0, 0.0], [0.0, 0.0, -12.0]], [[0.0, 1.0]], [[0.5, 0.5]], PARAMS
    )
    np.testing.assert_allclose(ranges, [[5.0, 22.0]])


def test_noise_statistics() -> None:
    n = 200_000
    noise_rng, dropout_rng = sensor_rngs(0)
    noise = noise_rng.standard_normal((n, 1, 1))
    uniform = dropout_rng.random((n, 1, 1))
    ranges = measure_ranges(
        np.zeros((n, 1, 3)),
        np.broadcast_to([[600.0, 800.0, 0.0]], (n, 1, 3)),
        noise,
        uniform,
        PARAMS,
    )
    error = ranges.ravel() - 1000.0
    assert abs(error.mean()) < 4 * PARAMS.sigma_m / math.sqrt(n)
    assert error.std() == pytest.approx(PARAMS.sigma_m, rel=0.01)


def test_dropout_fraction() -> None:
    params = RangeSensorParams(dropout_probability=0.3)
    _, dropout_rng = sensor_rngs(1)
    uniform = dropout_rng.random((100_000, 1))
    ranges = measure_ranges(
        np.zeros((1, 3)), np.ones((1, 3)), np.zeros_like(uniform)[:, :], uniform, params
    )
    assert np.isnan(ranges).mean() == pytest.approx(0.3, abs=0.006)
    # Without dropout nothing is missing, whatever the uniform draw.
    assert not np.any(
        np.isnan(
            measure_ranges(
                np.zeros((1, 3)), np.ones((1, 3)), np.zeros((100_000, 1)), uniform, PARAMS
            )
        )
    )


def test_max_range() -> None:
    params = RangeSensorParams(max_range_m=100.0)
    targets = [[50.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 150.0, 0.0]]
    # The cut is on the true range: a noise that would push 50 m past 100 m is kept.
    ranges = measure_ranges(
        np.zeros((1, 3)), targets, [[6.0, 0.0, -10.0]], np.ones((1, 3)) * 0.9, params
    )
    np.testing.assert_allclose(ranges[0, :2], [110.0, 100.0])
    assert np.isnan(ranges[0, 2])


def test_batched_layout_tracker_by_target() -> None:
    trackers = np.array([[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]] * 4)  # (S=4, N=2, 3)
    targets = np.array([[[0.0, 0.0, 0.0], [0.0, 20.0, 0.0], [10.0, 0.0, -5.0]]] * 4)  # (4, M=3, 3)
    ranges = measure_ranges(trackers, targets, np.zeros((4, 2, 3)), np.ones((4, 2, 3)), PARAMS)
    assert ranges.shape == (4, 2, 3)
    np.testing.assert_allclose(
        ranges[0], [[0.0, 20.0, math.sqrt(125.0)], [10.0, math.sqrt(500.0), 5.0]]
    )


def test_sensor_rngs_definition_and_reproducibility() -> None:
    noise_rng, dropout_rng = sensor_rngs(42)
    np.testing.assert_array_equal(
        noise_rng.standard_normal(5), np.random.default_rng([42, 0]).standard_normal(5)
    )
    np.testing.assert_array_equal(dropout_rng.random(5), np.random.default_rng([42, 1]).random(5))
    a = draw_sensor_epoch(sensor_rngs(3), 3, 3)
    b = draw_sensor_epoch(sensor_rngs(3), 3, 3)
    c = draw_sensor_epoch(sensor_rngs(4), 3, 3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    noise_rng, dropout_rng = sensor_rngs(3)
    assert not np.array_equal(noise_rng.random(4), dropout_rng.random(4))  # independent streams


def test_epoch_by_epoch_equals_the_batch_layout() -> None:
    epochs, n, m = 100, 3, 4
    rngs = sensor_rngs(7)
    one_by_one = [draw_sensor_epoch(rngs, n, m) for _ in range(epochs)]
    noise_batch, uniform_batch = draw_sensor_epochs(sensor_rngs(7), epochs, n, m)
    assert noise_batch.shape == uniform_batch.shape == (epochs, n, m)
    np.testing.assert_array_equal(np.stack([e[0] for e in one_by_one]), noise_batch)
    np.testing.assert_array_equal(np.stack([e[1] for e in one_by_one]), uniform_batch)
    # And both equal the raw generator calls of the contract.
    noise_rng, dropout_rng = sensor_rngs(7)
    np.testing.assert_array_equal(noise_rng.standard_normal((epochs, n, m)), noise_batch)
    np.testing.assert_array_equal(dropout_rng.random((epochs, n, m)), uniform_batch)


def test_is_measurement_step() -> None:
    assert is_measurement_step(0, 0.1, 2.0)
    assert is_measurement_step(20, 0.1, 2.0)
    assert not is_measurement_step(19, 0.1, 2.0)
    assert not is_measurement_step(21, 0.1, 2.0)
    np.testing.assert_array_equal(
        is_measurement_step(np.arange(41), 0.1, 2.0), np.isin(np.arange(41), [0, 20, 40])
    )
    # 0.3 / 0.1 = 2.9999999999999996 in floating point: still every 3rd step.
    assert is_measurement_step(3, 0.1, 0.3) and not is_measurement_step(2, 0.1, 0.3)
    assert all(is_measurement_step(k, 0.1, 0.1) for k in range(5))


@pytest.mark.parametrize(("dt", "interval"), [(0.1, 0.05), (0.1, 0.25), (0.1, 2.05), (0.0, 2.0)])
def test_is_measurement_step_rejects_bad_intervals(dt: float, interval: float) -> None:
    with pytest.raises(ValueError):
        is_measurement_step(0, dt, interval)


@pytest.mark.parametrize("bad", ["tracker", "target", "noise", "uniform"])
def test_non_finite_inputs_raise(bad: str) -> None:
    args = {
        "tracker": np.zeros((1, 3)),
        "target": np.ones((2, 3)),
        "noise": np.zeros((1, 2)),
        "uniform": np.ones((1, 2)) * 0.5,
    }
    args[bad] = args[bad].copy()
    args[bad].flat[0] = np.nan
    with pytest.raises(NonFiniteInputError):
        measure_ranges(args["tracker"], args["target"], args["noise"], args["uniform"], PARAMS)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sigma_m", 0.0),
        ("sigma_m", -1.0),
        ("sigma_m", math.nan),
        ("interval_s", 0.0),
        ("dropout_probability", 1.0),
        ("dropout_probability", -0.1),
        ("max_range_m", 0.0),
        ("max_range_m", math.nan),
    ],
)
def test_params_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        RangeSensorParams(**{field: value})


def test_sensor_rngs_rejects_bad_seed() -> None:
    with pytest.raises(ValueError, match="seed"):
        sensor_rngs(-1)
