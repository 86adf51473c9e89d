"""Vessels and estimates as air traffic: what the monitor sends as ADSB_VEHICLE (pure).

Ground stations already draw ADS-B traffic on their maps (QGroundControl, MAVProxy's ``adsb``
module), so the monitor forwards every vessel's true position (from the simulator's truth) and
every companion's estimate of every vessel as one ADSB_VEHICLE each. A report is addressed by a
24-bit ICAO address inside the range MAVProxy treats as real ADS-B (0x004000–0x9FFFFF, so it
keeps the emitter type) and named by its callsign (at most 8 characters):

- a vessel's truth: ICAO ``0x480000 + id``, callsign ``VSL<id>``;
- companion ``s``'s estimate of vessel ``id``: ICAO ``0x490000 + 256·s + id``, callsign
  ``E<s>V<id>``.

Positions go through the fleet frame's flat-earth map
(:func:`estimator.core.frames.ned_to_geodetic`) about the fleet origin; the emitter type is
"surface vehicle – service" (18) and the reports carry the ADS-B "simulated" flag, so no one
mistakes them for transponders.

Ground stations take ADSB_VEHICLE from a vehicle they know (an ADS-B receiver on board reports
through its autopilot; MAVProxy's ``adsb`` module listens to its target vehicle, QGroundControl
to every vehicle it has), so each report is sent as from a vehicle: an estimate from the
companion's own vehicle, the truth from the lowest vehicle sysid heard.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from estimator.core.frames import GeodeticOrigin, ned_to_geodetic

__all__ = [
    "ESTIMATE_ICAO_BASE",
    "TRUTH_ICAO_BASE",
    "TrafficReport",
    "estimate_reports",
    "truth_reports",
]

TRUTH_ICAO_BASE: Final = 0x480000
ESTIMATE_ICAO_BASE: Final = 0x490000
EMITTER_SERVICE_SURFACE: Final = 18  # ADSB_EMITTER_TYPE_SERVICE_SURFACE
ALTITUDE_GEOMETRIC: Final = 1  # ADSB_ALTITUDE_TYPE_GEOMETRIC
# ADSB_FLAGS: VALID_COORDS | VALID_ALTITUDE | VALID_HEADING | VALID_VELOCITY | VALID_CALLSIGN
# | SIMULATED
FLAGS_POSITION_ONLY: Final = 1 | 2 | 16 | 64
FLAGS_WITH_VELOCITY: Final = FLAGS_POSITION_ONLY | 4 | 8
_MAX_ID: Final = 255  # one byte of the ICAO address per vessel id
_MAX_SYSID: Final = 255


@dataclass(frozen=True, slots=True, kw_only=True)
class TrafficReport:
    """One ADSB_VEHICLE's content, in SI units (the adapter scales to the wire's integers)."""

    icao_address: int
    callsign: str
    lat_deg: float
    lon_deg: float
    altitude_m: float  # AMSL, geometric
    heading_deg: float  # course over ground, [0, 360)
    speed_mps: float  # horizontal
    climb_mps: float  # up positive
    flags: int
    source_sysid: int  # the vehicle it is reported as coming from


def _velocity(v: Sequence[float] | None) -> tuple[float, float, float, bool]:
    """(heading °, horizontal speed, climb, known) from an NED velocity."""
    if v is None or len(v) < 3 or not all(math.isfinite(x) for x in v[:3]):
        return 0.0, 0.0, 0.0, False
    heading = math.degrees(math.atan2(v[1], v[0])) % 360.0
    if heading >= 360.0:  # −1e-300 % 360 rounds to 360.0
        heading = 0.0
    return heading, math.hypot(v[0], v[1]), -float(v[2]), True


def _report(
    icao: int,
    callsign: str,
    position_ned_m: Sequence[float],
    velocity_ned_mps: Sequence[float] | None,
    origin: GeodeticOrigin,
    source_sysid: int,
) -> TrafficReport | None:
    p = np.asarray(position_ned_m, dtype=np.float64)
    if p.shape != (3,) or not np.isfinite(p).all():
        return None
    lat, lon, alt = ned_to_geodetic(p, origin)
    heading, speed, climb, known = _velocity(velocity_ned_mps)
    return TrafficReport(
        icao_address=icao,
        callsign=callsign,
        lat_deg=float(lat),
        lon_deg=float(lon),
        altitude_m=float(alt),
        heading_deg=heading,
        speed_mps=speed,
        climb_mps=climb,
        flags=FLAGS_WITH_VELOCITY if known else FLAGS_POSITION_ONLY,
        source_sysid=source_sysid,
    )


def truth_reports(
    target_ids: Sequence[int],
    position_ned_m: Any,
    velocity_ned_mps: Any,
    origin: GeodeticOrigin,
    source_sysid: int = 1,
) -> list[TrafficReport]:
    """One report per vessel of a truth message ((M,) ids, (M, 3) positions and velocities),
    reported as coming from vehicle ``source_sysid``."""
    out = []
    positions = np.asarray(position_ned_m, dtype=np.float64).reshape(-1, 3)
    velocities = np.asarray(velocity_ned_mps, dtype=np.float64).reshape(-1, 3)
    for j, tid in enumerate(target_ids):
        if not 0 <= int(tid) <= _MAX_ID or j >= len(positions):
            continue
        v = velocities[j].tolist() if j < len(velocities) else None
        icao = TRUTH_ICAO_BASE + int(tid)
        r = _report(icao, f"VSL{int(tid)}", positions[j], v, origin, source_sysid)
        if r is not None:
            out.append(r)
    return out


def estimate_reports(
    statuses: Mapping[int, Mapping[str, Any]], origin: GeodeticOrigin
) -> list[TrafficReport]:
    """One report per (companion, estimated vessel) in the companions' status bodies, each
    reported as coming from the companion's vehicle.

    A malformed estimate (missing id, non-finite or wrongly shaped position, id or sysid out
    of the address's byte) is skipped, not sent.
    """
    out = []
    for sysid in sorted(statuses):
        if not 1 <= sysid <= _MAX_SYSID:
            continue
        estimates = statuses[sysid].get("estimates")
        if not isinstance(estimates, list):
            continue
        for est in estimates:
            if not isinstance(est, Mapping):
                continue
            tid = est.get("id")
            pos = est.get("position_ned_m")
            if not isinstance(tid, int) or not 0 <= tid <= _MAX_ID or not isinstance(pos, list):
                continue
            if len(pos) != 3 or not all(isinstance(x, int | float) for x in pos):
                continue
            vel = est.get("velocity_ned_mps")
            v = (
                vel
                if isinstance(vel, list) and all(isinstance(x, int | float) for x in vel)
                else None
            )
            icao = ESTIMATE_ICAO_BASE + 256 * sysid + tid
            r = _report(icao, f"E{sysid}V{tid}", pos, v, origin, sysid)
            if r is not None:
                out.append(r)
    return out
