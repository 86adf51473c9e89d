"""The pure world: vehicles under demands, the floor, vessels, ranges, truth records."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from estimator.core.rotation import euler_to_rotation, integrate_body_rates
from estimator.core.scenario import VesselConfig, paper_scenario
from vehicle_sim.core.autopilot import Demand, DemandKind
from vehicle_sim.core.kinematics import UnicycleLimits
from vehicle_sim.core.multirotor import MultirotorParams
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_sensor_epoch,
    measure_ranges,
    sensor_rngs,
)
from vehicle_sim.core.world import (
    HOME_SPACING_M,
    body_rates_between,
    build_world,
    demands_to_arrays,
    home_line_ned_m,
    measure,
    step_world,
    truth_record,
)

LIMITS = UnicycleLimits()
MR = MultirotorParams()


def world(n: int = 2, model: str = "unicycle", airborne: bool = True):  # type: ignore[no-untyped-def]
    scenario = paper_scenario("sync", trackers=n)
    home = home_line_ned_m(None, scenario.origin, n)
    return build_world(
        scenario,
        vehicles=n,
        vehicle_model=model,  # type: ignore[arg-type]
        airborne=airborne,
        home_ned_m=home,
        vessel_rng=np.random.default_rng(0),
    )


def step(state, config, demands):  # type: ignore[no-untyped-def]
    n = config.vehicles
    return step_world(
        state, config, demands_to_arrays(demands), limits=[LIMITS] * n, multirotor=[MR] * n
    )


def test_home_line_is_east_of_origin() -> None:
    scenario = paper_scenario("sync")
    home = home_line_ned_m(None, scenario.origin, 3)
    assert home.tolist() == [[0, 0, 0], [0, HOME_SPACING_M, 0], [0, 2 * HOME_SPACING_M, 0]]
    lat = scenario.origin.lat_deg + 0.001  # ≈ 110.9 m north
    shifted = home_line_ned_m(
        (lat, scenario.origin.lon_deg, scenario.origin.alt_m + 5), scenario.origin, 1
    )
    assert shifted[0, 0] == pytest.approx(110.9, abs=0.2) and shifted[0, 2] == pytest.approx(-5.0)


def test_airborne_start_uses_paper_safe() -> None:
    _config, state = world(3)
    # Paper p0 heights 25, −50, −4 → paper_safe max(h, 10): down −25, −10, −10.
    assert state.position_ned_m[:, 2].tolist() == [-25.0, -10.0, -10.0]
    assert state.position_ned_m[0, :2].tolist() == [55.0, -60.0]
    np.testing.assert_allclose(state.attitude_rad[:, :2], 0.0, atol=1e-12)
    assert state.attitude_rad[1, 2] == pytest.approx(math.pi / 2)


def test_ground_start_sits_at_home() -> None:
    config, state = world(2, airborne=False)
    np.testing.assert_array_equal(state.position_ned_m, config.home_ned_m)


def test_rates_demand_is_eq1() -> None:
    config, state = world(2)
    d = Demand(DemandKind.RATES, u=(5.0, 0.0, 0.0, 0.0))
    nxt = step(state, config, [d, d])
    # Vehicle 1 level, yaw 0: 5 m/s north for 0.1 s; vehicle 2 yaw π/2: east.
    np.testing.assert_allclose(
        nxt.position_ned_m[0] - state.position_ned_m[0], [0.5, 0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        nxt.position_ned_m[1] - state.position_ned_m[1], [0, 0.5, 0], atol=1e-12
    )
    assert nxt.k == 1 and nxt.t_s == pytest.approx(0.1)


def test_rates_demand_is_saturated() -> None:
    config, state = world(1)
    nxt = step(state, config, [Demand(DemandKind.RATES, u=(50.0, 0.0, 0.0, 5.0))])
    # v clipped to 10, r to 1: yaw advances 0.1 rad.
    assert nxt.attitude_rad[0, 2] == pytest.approx(0.1)
    assert np.linalg.norm(nxt.position_ned_m[0] - state.position_ned_m[0]) == pytest.approx(1.0)


def test_unicycle_velocity_demand_is_capped_at_surge_limit() -> None:
    config, state = world(1)
    nxt = step(state, config, [Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 30.0, 0.0))])
    np.testing.assert_allclose(
        nxt.position_ned_m[0] - state.position_ned_m[0], [0, 1.0, 0], atol=1e-12
    )


def test_ground_demand_and_floor() -> None:
    config, state = world(1)
    grounded = step(state, config, [Demand(DemandKind.GROUND)])
    assert grounded.position_ned_m[0, 2] == 0.0  # dropped to the home level
    assert grounded.velocity_ned_mps[0].tolist() == [0.0, 0.0, 0.0]
    # Diving into the ground stops at the floor.
    low = dataclasses.replace(state, position_ned_m=np.array([[0.0, 0.0, -0.1]]))
    nxt = step(low, config, [Demand(DemandKind.VELOCITY, velocity_ned_mps=(0.0, 0.0, 5.0))])
    assert nxt.position_ned_m[0, 2] == 0.0


def test_multirotor_follows_velocity_and_tilts() -> None:
    config, state = world(1, model="multirotor")
    d = Demand(DemandKind.VELOCITY, velocity_ned_mps=(2.0, 0.0, 0.0))
    for _ in range(50):  # 5 s ≫ τ = 0.4 s
        state = step(state, config, [d])
    assert state.velocity_ned_mps[0, 0] == pytest.approx(2.0, abs=1e-3)
    d = Demand(DemandKind.VELOCITY, velocity_ned_mps=(-2.0, 0.0, 0.0), yaw_rate_rad_s=0.0)
    braking = step(state, config, [d])
    assert braking.attitude_rad[0, 1] > 0  # decelerating northward: nose up


def test_body_rates_between_inverts_integration() -> None:
    r0 = euler_to_rotation(np.array([[0.1, -0.2, 0.3]]))
    omega = np.array([[0.4, -0.7, 0.9]])
    r1 = integrate_body_rates(r0, omega, 0.1)
    np.testing.assert_allclose(body_rates_between(r0, r1, 0.1), omega, atol=1e-9)


def test_measure_draws_match_the_range_sensor_of_the_seed() -> None:
    _config, state = world(3)
    params = RangeSensorParams()
    noise, uniform = draw_sensor_epoch(sensor_rngs(4), 3, 3)
    got = measure(state, noise, uniform, [params] * 3)
    # Same seed, drawn the way the batch runner does it.
    z, u = sensor_rngs(4)[0].standard_normal((3, 3)), sensor_rngs(4)[1].random((3, 3))
    expected = measure_ranges(state.position_ned_m, state.vessel_position_ned_m, z, u, params)
    np.testing.assert_array_equal(got, expected)
    exact = measure(state, np.zeros((3, 3)), np.ones((3, 3)), [params] * 3)
    d = np.linalg.norm(state.position_ned_m[1] - state.vessel_position_ned_m[2])
    assert exact[1, 2] == pytest.approx(d)


def test_measure_with_per_vehicle_sensor() -> None:
    _config, state = world(2)
    params = [RangeSensorParams(), RangeSensorParams(dropout_probability=0.9)]
    got = measure(state, np.zeros((2, 3)), np.full((2, 3), 0.5), params)
    assert np.all(np.isfinite(got[0])) and np.all(np.isnan(got[1]))


def test_vessels_follow_eq18_sync() -> None:
    config, state = world(1)
    for _ in range(100):
        state = step(state, config, [Demand(DemandKind.VELOCITY)])
    t = 10.0
    # Eq. (18): q1 = [30 sin(0.01 t), 0.1 t, 0].
    np.testing.assert_allclose(
        state.vessel_position_ned_m[0], [30 * math.sin(0.01 * t), 0.1 * t, 0.0], atol=1e-9
    )


def test_constant_velocity_vessel_without_noise_moves_straight() -> None:
    scenario = dataclasses.replace(
        paper_scenario("sync", trackers=1),
        vessels=(
            VesselConfig(
                id=7,
                kind="constant_velocity",
                offset_ned_m=(1.0, 2.0, 0.0),
                velocity_ned_mps=(0.5, -1.0, 0.0),
            ),
        ),
        filter=dataclasses.replace(paper_scenario("sync").filter, prior_mean_ned=((0.0,) * 6,)),
    )
    config, state = build_world(
        scenario,
        vehicles=1,
        vehicle_model="unicycle",
        airborne=True,
        home_ned_m=np.zeros((1, 3)),
        vessel_rng=np.random.default_rng(1),
        steps=20,
    )
    for _ in range(30):  # past the precomputed grid too
        state = step(state, config, [Demand(DemandKind.VELOCITY)])
    np.testing.assert_allclose(state.vessel_position_ned_m[0], [1.0 + 1.5, 2.0 - 3.0, 0.0])
    assert config.vessel_ids == (7,)


def test_truth_record_shape() -> None:
    config, state = world(2)
    record = json.loads(json.dumps(truth_record(state, config)))
    assert record["t_s"] == 0.0
    assert [t["id"] for t in record["targets"]] == [1, 2, 3]
    assert [v["sysid"] for v in record["vehicles"]] == [1, 2]
    assert len(record["vehicles"][0]["attitude_rad"]) == 3
    assert len(record["targets"][0]["velocity_ned_mps"]) == 3


def test_non_finite_demands_rejected() -> None:
    config, state = world(1)
    with pytest.raises(ValueError):
        step(state, config, [Demand(DemandKind.RATES, u=(math.nan, 0.0, 0.0, 0.0))])


def test_interpolate_position_between_extrapolate_and_refuse() -> None:
    from vehicle_sim.core.world import interpolate_position

    t = np.array([0.2, 0.0, 0.1])  # unordered on purpose
    p = np.array([[2.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]])
    v = np.array([[10.0, 0, 0], [10.0, 0, 0], [10.0, 0, 0]])
    got = interpolate_position(0.15, t, p, v, max_extrapolation_s=0.2)
    assert got is not None and got.tolist() == pytest.approx([1.5, 0, 0])
    ahead = interpolate_position(0.3, t, p, v, max_extrapolation_s=0.2)
    assert ahead is not None and ahead[0] == pytest.approx(3.0)
    assert interpolate_position(0.5, t, p, v, max_extrapolation_s=0.2) is None
    assert interpolate_position(-0.1, t, p, v, max_extrapolation_s=0.2) is None
