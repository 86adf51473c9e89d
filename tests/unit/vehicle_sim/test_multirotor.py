"""Tests of vehicle_sim.core.multirotor: the velocity-setpoint multirotor."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.core.rotation import euler_to_rotation
from estimator.core.types import NonFiniteInputError
from vehicle_sim.core.multirotor import (
    MultirotorParams,
    MultirotorStep,
    multirotor_step,
    wrap_angle_rad,
)

PARAMS = MultirotorParams()


def fly(
    setpoint: list[float], seconds: float, dt: float, params: MultirotorParams = PARAMS
) -> MultirotorStep:
    position, velocity, yaw = np.zeros(3), np.zeros(3), np.zeros(())
    state = None
    for _ in range(round(seconds / dt)):
        state = multirotor_step(position, velocity, yaw, setpoint, 0.0, dt, params)
        position, velocity, yaw = state.position_ned_m, state.velocity_ned_mps, state.yaw_rad
    assert state is not None
    return state


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.2])
def test_reaches_63_percent_after_one_time_constant(dt: float) -> None:
    # 1 m/s north from rest: the largest acceleration, 1/τ·(…) ≈ 2.5 m/s², is below the limit.
    state = fly([1.0, 0.0, 0.0], PARAMS.time_constant_s, dt)
    assert state.velocity_ned_mps[0] == pytest.approx(1.0 - math.exp(-1.0), abs=1e-12)
    np.testing.assert_allclose(state.velocity_ned_mps[1:], 0.0, atol=1e-15)


def test_converges_to_a_constant_setpoint() -> None:
    state = fly([2.0, -1.0, 0.5], 6.0, 0.1)  # 15 τ
    np.testing.assert_allclose(state.velocity_ned_mps, [2.0, -1.0, 0.5], atol=1e-5)
    np.testing.assert_allclose(state.acceleration_ned_mps2, 0.0, atol=1e-4)


def test_acceleration_limit_gives_constant_acceleration() -> None:
    # 10 m/s from rest would need 22 m/s² at first: clipped to 5 m/s² for the whole first second
    # (the lag asks for less than 5 m/s² only once v > 7.7 m/s).
    state = fly([10.0, 0.0, 0.0], 1.0, 0.1)
    assert state.velocity_ned_mps[0] == pytest.approx(5.0, abs=1e-12)
    assert state.position_ned_m[0] == pytest.approx(0.5 * 5.0 * 1.0**2, abs=1e-12)
    assert np.linalg.norm(state.acceleration_ned_mps2) == pytest.approx(5.0)


def test_setpoint_is_clipped_to_the_speed_limits() -> None:
    # Horizontal [30, 40] has norm 50 → scaled to norm 10: [6, 8]; vertical 10 → 3.
    state = fly([30.0, 40.0, 10.0], 20.0, 0.1)
    np.testing.assert_allclose(state.velocity_ned_mps, [6.0, 8.0, 3.0], atol=1e-6)


def test_yaw_rate_is_clipped_and_yaw_wrapped() -> None:
    state = multirotor_step(np.zeros(3), np.zeros(3), 3.1, np.zeros(3), 5.0, 0.1, PARAMS)
    assert state.yaw_rad == pytest.approx(3.2 - 2 * math.pi)  # rate clipped to 1 rad/s


def test_wrap_angle_interval() -> None:
    np.testing.assert_allclose(
        wrap_angle_rad([math.pi, -math.pi, 3 * math.pi, 0.5, -0.5 - 2 * math.pi]),
        [math.pi, math.pi, math.pi, 0.5, -0.5],
        atol=1e-12,
    )


@pytest.mark.parametrize(
    ("yaw", "setpoint", "roll_sign", "pitch_sign"),
    [
        (0.0, [5.0, 0.0, 0.0], 0, -1),  # facing north, accelerate north: nose down
        (0.0, [-5.0, 0.0, 0.0], 0, 1),  # brake / accelerate backwards: nose up
        (0.0, [0.0, 5.0, 0.0], 1, 0),  # facing north, accelerate east = right: right wing down
        (math.pi / 2, [0.0, 5.0, 0.0], 0, -1),  # facing east, accelerate east: nose down
        (math.pi / 2, [5.0, 0.0, 0.0], -1, 0),  # facing east, north is to the left
    ],
)
def test_tilt_signs(yaw: float, setpoint: list[float], roll_sign: int, pitch_sign: int) -> None:
    state = multirotor_step(np.zeros(3), np.zeros(3), yaw, setpoint, 0.0, 0.1, PARAMS)
    for value, sign in ((state.roll_rad, roll_sign), (state.pitch_rad, pitch_sign)):
        if sign == 0:
            assert abs(value) < 1e-12
        else:
            assert np.sign(value) == sign and abs(value) > 0.1


@settings(max_examples=50, deadline=None)
@given(
    yaw=st.floats(min_value=-math.pi, max_value=math.pi),
    setpoint=st.lists(st.floats(min_value=-20, max_value=20), min_size=2, max_size=2),
)
def test_tilt_makes_thrust_produce_the_horizontal_acceleration(
    yaw: float, setpoint: list[float]
) -> None:
    state = multirotor_step(np.zeros(3), np.zeros(3), yaw, [*setpoint, 0.0], 0.0, 0.1, PARAMS)
    R = euler_to_rotation([state.roll_rad, state.pitch_rad, state.yaw_rad])
    thrust_direction = -R[:, 2]  # thrust along −z_body
    # Vertical thrust balances gravity; the horizontal part is then the acceleration.
    thrust = PARAMS.gravity_mps2 / -thrust_direction[2]
    np.testing.assert_allclose(
        thrust * thrust_direction[:2], state.acceleration_ned_mps2[:2], atol=1e-9
    )


speed = st.floats(min_value=-50.0, max_value=50.0)


@settings(max_examples=200, deadline=None)
@given(
    v0=st.lists(st.floats(min_value=-7.0, max_value=7.0), min_size=2, max_size=2),
    vz0=st.floats(min_value=-3.0, max_value=3.0),
    setpoint=st.lists(speed, min_size=3, max_size=3),
    yaw=st.floats(min_value=-10.0, max_value=10.0),
    yaw_rate=speed,
    dt=st.floats(min_value=0.01, max_value=0.5),
)
def test_limits_always_hold(
    v0: list[float], vz0: float, setpoint: list[float], yaw: float, yaw_rate: float, dt: float
) -> None:
    velocity = np.array([*v0, vz0])
    state = multirotor_step(np.zeros(3), velocity, yaw, setpoint, yaw_rate, dt, PARAMS)
    eps = 1e-9
    assert np.linalg.norm(state.acceleration_ned_mps2) <= PARAMS.max_acceleration_mps2 + eps
    assert np.linalg.norm(state.velocity_ned_mps[:2]) <= PARAMS.max_horizontal_speed_mps + eps
    assert abs(state.velocity_ned_mps[2]) <= PARAMS.max_vertical_speed_mps + eps
    assert -math.pi < state.yaw_rad <= math.pi
    turned = wrap_angle_rad(state.yaw_rad - yaw)
    assert abs(turned) <= PARAMS.max_yaw_rate_rad_s * dt + eps
    assert abs(state.pitch_rad) < math.pi / 2 and abs(state.roll_rad) < math.pi / 2


def test_batched_over_leading_axes() -> None:
    rng = np.random.default_rng(0)
    shape = (5, 3)
    state = multirotor_step(
        rng.normal(size=(*shape, 3)),
        rng.normal(size=(*shape, 3)),
        rng.uniform(-3, 3, size=shape),
        rng.normal(scale=10, size=(*shape, 3)),
        rng.normal(size=shape),
        0.1,
        PARAMS,
    )
    assert state.position_ned_m.shape == (*shape, 3)
    assert state.yaw_rad.shape == state.roll_rad.shape == state.pitch_rad.shape == shape


@pytest.mark.parametrize("bad", ["position", "velocity", "yaw", "setpoint", "rate"])
def test_non_finite_inputs_raise(bad: str) -> None:
    args: dict[str, Any] = {
        "position": np.zeros(3),
        "velocity": np.zeros(3),
        "yaw": 0.0,
        "setpoint": np.ones(3),
        "rate": 0.0,
    }
    args[bad] = np.full_like(np.asarray(args[bad], dtype=float), np.nan)
    with pytest.raises(NonFiniteInputError):
        multirotor_step(
            args["position"],
            args["velocity"],
            args["yaw"],
            args["setpoint"],
            args["rate"],
            0.1,
            PARAMS,
        )


def test_bad_dt_is_rejected() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        multirotor_step(np.zeros(3), np.zeros(3), 0.0, np.zeros(3), 0.0, -0.1, PARAMS)


@pytest.mark.parametrize(
    "field",
    [
        "time_constant_s",
        "max_horizontal_speed_mps",
        "max_vertical_speed_mps",
        "max_acceleration_mps2",
        "max_yaw_rate_rad_s",
        "gravity_mps2",
    ],
)
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_params_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        MultirotorParams(**{field: value})
