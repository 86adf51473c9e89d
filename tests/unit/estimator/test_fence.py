"""The geofence caps both setpoint profiles."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.core.fence import Geofence, cap_body_rates, cap_velocity, home_refusal, outside
from estimator.core.rotation import euler_to_rotation, so3_exp

FENCE = Geofence(radius_m=100.0, min_height_m=10.0, max_height_m=120.0)
LO, HI = np.full(3, -1.0), np.full(3, 1.0)
DT = 0.1


def fly(position: np.ndarray, rotation: np.ndarray, rates: np.ndarray, surge: float, steps: int):
    """Eq. (1) with the fence in the loop: the law keeps asking for ``rates``."""
    for _ in range(steps):
        capped = cap_body_rates(FENCE, position, rotation, surge, rates, DT, LO, HI)
        rotation = rotation @ so3_exp(capped * DT)
        position = position + surge * DT * rotation[:, 0]
    return position, rotation


def test_inside_nothing_changes() -> None:
    position = np.array([10.0, 20.0, -50.0])
    velocity = np.array([3.0, -4.0, 1.0])
    assert np.array_equal(cap_velocity(FENCE, position, velocity), velocity)
    rotation = euler_to_rotation(np.array([0.1, -0.4, 1.0]))
    rates = np.array([0.2, -0.3, 0.5])
    assert np.array_equal(cap_body_rates(FENCE, position, rotation, 5.0, rates, DT, LO, HI), rates)
    assert not outside(FENCE, position)


@pytest.mark.parametrize(
    ("position", "velocity", "expected"),
    [
        ([0.0, 0.0, -5.0], [1.0, 2.0, 3.0], [1.0, 2.0, -1.25]),  # below: climb back at 0.25/s
        ([0.0, 0.0, -5.0], [1.0, 2.0, -3.0], [1.0, 2.0, -3.0]),  # below: a faster climb is fine
        ([0.0, 0.0, -12.0], [1.0, 2.0, 3.0], [1.0, 2.0, 0.5]),  # near the floor: braking
        ([0.0, 0.0, -130.0], [1.0, 2.0, -3.0], [1.0, 2.0, 2.5]),  # above: back down
        ([0.0, 0.0, -119.0], [1.0, 2.0, -3.0], [1.0, 2.0, -0.25]),  # near the ceiling: braking
        ([200.0, 0.0, -50.0], [4.0, 3.0, 0.0], [0.0, 3.0, 0.0]),  # beyond: no outward part
        ([200.0, 0.0, -50.0], [-4.0, 3.0, 0.0], [-4.0, 3.0, 0.0]),  # beyond: inward is fine
    ],
)
def test_cap_velocity(position: list[float], velocity: list[float], expected: list[float]) -> None:
    out = cap_velocity(FENCE, np.array(position), np.array(velocity))
    assert np.allclose(out, expected, atol=1e-12)


def test_rates_below_the_floor_pull_the_nose_up() -> None:
    # Pitched 30° down at 5 m height, and the law keeps pitching down at its limit.
    rotation = euler_to_rotation(np.array([0.0, -np.pi / 6, 0.3]))
    position = np.array([0.0, 0.0, -5.0])
    law = np.array([0.0, -1.0, 0.0])
    capped = cap_body_rates(FENCE, position, rotation, 5.0, law, DT, LO, HI)
    assert np.all(capped >= LO) and np.all(capped <= HI)
    assert capped[0] == pytest.approx(0.0, abs=1e-12)  # the turn axis is normal to body x
    after = rotation @ so3_exp(capped * DT)
    assert after[2, 0] < rotation[2, 0]  # less descent (NED z down) than before
    # In the loop the descent stops within a few seconds and the vehicle stays above ~0 m.
    end, rot = fly(position, rotation, law, 5.0, 50)
    assert rot[2, 0] <= 1e-6 and -end[2] > 0.0


def test_rates_beyond_the_radius_turn_back_or_along() -> None:
    # Heading straight out at 120 m from the origin, the law asks for nothing.
    position = np.array([120.0, 0.0, -50.0])
    rotation = euler_to_rotation(np.array([0.0, 0.0, 0.0]))  # body x = north = outward
    end, rot = fly(position, rotation, np.zeros(3), 5.0, 30)
    radial = end[:2] / np.linalg.norm(end[:2])
    # It turns onto the circle and follows it: the heading is tangent to within one step's
    # turn, and it went out no further than its turn radius v/r_max = 5 m (straight on: 15 m).
    assert float(rot[:2, 0] @ radial) <= 0.01
    assert np.linalg.norm(end[:2]) < 120.0 + 5.0 / 1.0 + 0.5


def test_rates_that_already_turn_inward_are_kept() -> None:
    position = np.array([120.0, 0.0, -50.0])
    rotation = euler_to_rotation(np.array([0.0, 0.0, np.pi]))  # heading inward (south)
    law = np.array([0.0, 0.0, 0.4])
    assert np.array_equal(cap_body_rates(FENCE, position, rotation, 5.0, law, DT, LO, HI), law)


def test_bad_fences_are_refused() -> None:
    with pytest.raises(ValueError, match="radius"):
        Geofence(0.0, 10.0, 120.0)
    with pytest.raises(ValueError, match="min_height_m must be <"):
        Geofence(100.0, 50.0, 20.0)


def test_velocity_loop_never_goes_below_the_floor() -> None:
    """A first-order velocity loop (time constant 1 s, like an autopilot's) descending at the law's
    full 3 m/s toward the floor: the braking band keeps it above the floor."""
    position = np.array([0.0, 0.0, -40.0])
    velocity = np.zeros(3)
    lowest = 40.0
    for _ in range(2000):
        wanted = cap_velocity(FENCE, position, np.array([0.0, 0.0, 3.0]))
        velocity = velocity + (wanted - velocity) * DT / 1.0
        position = position + velocity * DT
        lowest = min(lowest, -position[2])
    assert FENCE.min_height_m <= lowest < FENCE.min_height_m + 0.5


def test_home_refusal() -> None:
    assert home_refusal(FENCE, np.array([30.0, -40.0, 5.0])) == ""
    far = home_refusal(FENCE, np.array([14_000e3, 0.0, 0.0]))
    assert "14000.0 km from the fleet origin" in far and "--origin" in far and "[origin]" in far
    assert "150 m from" in home_refusal(FENCE, np.array([90.0, 120.0, 0.0]))
    below = home_refusal(FENCE, np.array([0.0, 0.0, 552.0]))
    assert "552 m below" in below and "--origin" in below
    assert "120 m above" in home_refusal(FENCE, np.array([0.0, 0.0, -120.0]))
    assert home_refusal(FENCE, np.array([0.0, 0.0, 99.0])) == ""
    assert "not finite" in home_refusal(FENCE, np.array([np.nan, 0.0, 0.0]))
