"""Vessels and estimates as ADSB_VEHICLE content (gcs.traffic): positions that map back to the
fleet frame, one distinct address per report, malformed estimates skipped."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.core.frames import DEFAULT_ORIGIN, GeodeticOrigin, geodetic_to_ned
from gcs import traffic

ORIGIN = GeodeticOrigin(lat_deg=43.5, lon_deg=-8.25, alt_m=12.0)


def _back(r: traffic.TrafficReport, origin: GeodeticOrigin = ORIGIN) -> np.ndarray:
    return geodetic_to_ned(r.lat_deg, r.lon_deg, r.altitude_m, origin)


def test_truth_reports_map_back_to_the_vessels_with_course_and_speed() -> None:
    positions = np.array([[100.0, -50.0, 0.0], [-20.0, 300.0, 0.0]])
    velocities = np.array([[0.0, 2.0, 0.0], [-1.0, 0.0, 0.5]])
    reports = traffic.truth_reports([3, 7], positions, velocities, ORIGIN)
    assert [r.callsign for r in reports] == ["VSL3", "VSL7"]
    assert [r.icao_address for r in reports] == [0x480003, 0x480007]
    for r, p in zip(reports, positions, strict=True):
        np.testing.assert_allclose(_back(r), p, atol=1e-6)
    assert reports[0].heading_deg == pytest.approx(90.0)  # due east
    assert reports[1].heading_deg == pytest.approx(180.0)  # due south
    assert reports[0].speed_mps == pytest.approx(2.0)
    assert reports[1].climb_mps == pytest.approx(-0.5)  # down is positive in NED
    assert all(r.flags & 64 for r in reports)  # flagged simulated


def test_estimate_reports_one_per_companion_and_vessel_with_distinct_addresses() -> None:
    statuses = {
        1: {"estimates": [{"id": 1, "position_ned_m": [10.0, 20.0, 0.0]},
                          {"id": 2, "position_ned_m": [-5.0, 0.0, 0.0],
                           "velocity_ned_mps": [1.0, 0.0, 0.0]}]},
        3: {"estimates": [{"id": 1, "position_ned_m": [11.0, 19.0, 0.0]}]},
    }  # fmt: skip
    reports = traffic.estimate_reports(statuses, ORIGIN)
    assert [r.callsign for r in reports] == ["E1V1", "E1V2", "E3V1"]
    addresses = [r.icao_address for r in reports]
    assert len(set(addresses)) == 3
    truth = traffic.truth_reports([1, 2], np.zeros((2, 3)), np.zeros((2, 3)), ORIGIN)
    assert not {r.icao_address for r in truth} & set(addresses)
    # MAVProxy keeps the emitter type only for real ADS-B addresses, 0x004000–0x9FFFFF.
    assert all(0x004000 <= a <= 0x9FFFFF for a in [*addresses, *(r.icao_address for r in truth)])
    np.testing.assert_allclose(_back(reports[2]), [11.0, 19.0, 0.0], atol=1e-6)
    assert reports[0].flags & 8 == 0 and reports[1].flags & 8  # velocity valid only when known
    assert all(len(r.callsign) <= 8 for r in reports)


@pytest.mark.parametrize(
    "estimate",
    [
        {"position_ned_m": [1.0, 2.0, 0.0]},  # no id
        {"id": "1", "position_ned_m": [1.0, 2.0, 0.0]},
        {"id": 1, "position_ned_m": [1.0, 2.0]},
        {"id": 1, "position_ned_m": [float("nan"), 2.0, 0.0]},
        {"id": 1, "position_ned_m": [1.0, "x", 0.0]},
        {"id": 256, "position_ned_m": [1.0, 2.0, 0.0]},  # outside the address's byte
        {"id": 1},
        "not a dict",
    ],
)
def test_a_malformed_estimate_is_skipped_not_sent(estimate: object) -> None:
    good = {"id": 2, "position_ned_m": [0.0, 0.0, 0.0]}
    reports = traffic.estimate_reports({1: {"estimates": [estimate, good]}}, ORIGIN)
    assert [r.callsign for r in reports] == ["E1V2"]


def test_statuses_without_estimates_or_with_a_bad_sysid_give_nothing() -> None:
    assert traffic.estimate_reports({1: {}, 2: {"estimates": None}}, ORIGIN) == []
    est = {"estimates": [{"id": 1, "position_ned_m": [0.0, 0.0, 0.0]}]}
    assert traffic.estimate_reports({0: est, 256: est}, ORIGIN) == []
    assert len(traffic.estimate_reports({255: est}, ORIGIN)) == 1


finite = st.floats(-5000.0, 5000.0, allow_nan=False)


@given(north=finite, east=finite, up=st.floats(-100.0, 500.0), vn=finite, ve=finite)
def test_property_a_report_maps_back_to_its_position(
    north: float, east: float, up: float, vn: float, ve: float
) -> None:
    p = np.array([north, east, -up])
    (r,) = traffic.truth_reports([1], p[None], np.array([[vn, ve, 0.0]]), DEFAULT_ORIGIN)
    np.testing.assert_allclose(_back(r, DEFAULT_ORIGIN), p, atol=1e-6)
    assert 0.0 <= r.heading_deg < 360.0
    assert r.speed_mps == pytest.approx(math.hypot(vn, ve))
