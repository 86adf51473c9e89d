"""The monitor's top view (gcs.top_view): 2σ ellipses from the published covariances, slot
points on the circle (eq. 9), malformed status fields skipped, an atomically replaced PNG."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs import top_view


def test_axis_aligned_covariance_gives_2_sigma_half_axes_along_north_and_east() -> None:
    e = top_view.ellipse_2sigma(5.0, -3.0, [9.0, 0.0, 4.0])  # σ_n = 3, σ_e = 2
    assert e is not None
    assert (e.north_m, e.east_m) == (5.0, -3.0)
    assert e.major_m == pytest.approx(6.0) and e.minor_m == pytest.approx(4.0)
    assert abs(math.sin(e.angle_rad)) == pytest.approx(0.0, abs=1e-12)  # major along north


def test_correlated_covariance_tilts_the_major_axis_north_east() -> None:
    e = top_view.ellipse_2sigma(0.0, 0.0, [5.0, 4.0, 5.0])  # eigenvalues 9 and 1, at 45°
    assert e is not None
    assert e.major_m == pytest.approx(6.0) and e.minor_m == pytest.approx(2.0)
    assert math.cos(2 * e.angle_rad) == pytest.approx(0.0, abs=1e-9)
    assert math.sin(2 * e.angle_rad) == pytest.approx(1.0)  # +45° (north towards east)


@pytest.mark.parametrize(
    "cov", [[1.0, 3.0, 1.0], [float("nan"), 0.0, 1.0], [1.0, 0.0], [-1.0, 0.0, 1.0]]
)
def test_no_ellipse_for_a_covariance_that_is_not_one(cov: list[float]) -> None:
    assert top_view.ellipse_2sigma(0.0, 0.0, cov) is None


@given(a=st.floats(0.0, 1e4), b=st.floats(0.0, 1e4), theta=st.floats(-math.pi, math.pi))
def test_property_the_half_axes_are_twice_the_principal_sigmas(
    a: float, b: float, theta: float
) -> None:
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    P = R @ np.diag([a, b]) @ R.T
    e = top_view.ellipse_2sigma(0.0, 0.0, [P[0, 0], P[0, 1], P[1, 1]])
    assert e is not None
    big, small = max(a, b), min(a, b)
    assert e.major_m == pytest.approx(2 * math.sqrt(big), rel=1e-6, abs=1e-6)
    # An eigenvalue carries a rounding error of ~eps·big, its square root ~sqrt(eps·big).
    rounding_m = 4.0 * math.sqrt(1e-15 * big)
    assert e.minor_m == pytest.approx(2 * math.sqrt(small), rel=1e-6, abs=1e-6 + rounding_m)


def _status(**over: object) -> dict[str, object]:
    body: dict[str, object] = {
        "position_ned_m": [1.0, 2.0, -20.0],
        "centre_ned_m": [10.0, 20.0, 0.0],
        "radius_m": 50.0,
        "gamma_rad": 0.25,
        "slot_rad": math.pi / 2,
        "estimates": [
            {"id": 1, "position_ned_m": [9.0, 21.0, 0.0], "covariance_ne_m2": [4.0, 0.0, 1.0]}
        ],
    }
    body.update(over)
    return body


def test_scene_places_the_slot_on_the_circle_at_gamma_plus_slot() -> None:
    view = top_view.scene({2: _status()})
    n, e = view.slots[2]
    assert n == pytest.approx(10.0 + 50.0 * math.cos(0.25 + math.pi / 2))
    assert e == pytest.approx(20.0 + 50.0 * math.sin(0.25 + math.pi / 2))
    assert view.circles[2] == (10.0, 20.0, 50.0)
    assert view.uavs[2] == (1.0, 2.0)
    ((sysid, tid, el),) = view.estimates
    assert (sysid, tid, el.major_m, el.minor_m) == (2, 1, pytest.approx(4.0), pytest.approx(2.0))


def test_truth_positions_win_over_status_positions() -> None:
    view = top_view.scene(
        {2: _status()}, truth_t_s=3.0, truth_vessels={1: [0.0, 5.0, 0.0]},
        truth_uavs={2: [7.0, 8.0, -20.0]},
    )  # fmt: skip
    assert view.uavs[2] == (7.0, 8.0) and view.vessels == {1: (0.0, 5.0)}


@pytest.mark.parametrize(
    "over",
    [
        {"centre_ned_m": None},
        {"radius_m": float("inf")},
        {"radius_m": -1.0},
        {"radius_m": True},
        {"gamma_rad": "x"},
        {"estimates": [{"id": 1, "position_ned_m": [0.0, 0.0, 0.0]}]},  # no covariance
        {"estimates": [{"id": 1, "position_ned_m": [0.0], "covariance_ne_m2": [1, 0, 1]}]},
        {"estimates": [{"id": 1, "position_ned_m": [0, 0, 0], "covariance_ne_m2": ["a", 0, 1]}]},
        {"estimates": "nope"},
        {"position_ned_m": [float("nan"), 0.0, 0.0]},
    ],
)
def test_a_malformed_field_drops_only_its_own_drawing(over: dict[str, object]) -> None:
    view = top_view.scene({1: _status(**over), 2: _status()})
    assert 2 in view.circles and 2 in view.slots and 2 in view.uavs
    assert any(s == 2 for s, _t, _e in view.estimates)
    field = next(iter(over))
    if field in ("centre_ned_m", "radius_m"):
        assert 1 not in view.circles and 1 not in view.slots
    elif field == "gamma_rad":
        assert 1 in view.circles and 1 not in view.slots
    elif field == "estimates":
        assert not any(s == 1 for s, _t, _e in view.estimates)
    else:
        assert 1 not in view.uavs


def test_write_png_replaces_the_file_atomically(tmp_path: Path) -> None:
    target = tmp_path / "run" / "top_view.png"
    view = top_view.scene({1: _status()}, truth_t_s=1.0, truth_vessels={1: [0.0, 0.0, 0.0]})
    top_view.write_png(view, target)
    first = target.read_bytes()
    assert first[:8] == b"\x89PNG\r\n\x1a\n"
    top_view.write_png(top_view.scene({}), target)
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and target.read_bytes() != first
    assert [p.name for p in target.parent.iterdir()] == ["top_view.png"]  # no temporary left
