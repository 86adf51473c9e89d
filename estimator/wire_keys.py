"""Zenoh key expressions of a fleet (docs/design.md §5) and fleet names and ids.

Every key lives under ``hullwatch/<fleet>/``: per-vehicle keys ``…/uav/<sysid>/<kind>``, the
fleet-wide ``…/truth`` and ``…/clock``, liveliness tokens ``…/alive/uav/<sysid>``, and the
wildcards subscribers use. :func:`parse_key` reads a concrete key back. Pure string handling.
"""

from __future__ import annotations

import functools
import re
import zlib
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from estimator.wire_layout import FLEET_NAME_PATTERN

_U16_MAX: Final = 2**16 - 1
_FLEET_RE: Final = re.compile(FLEET_NAME_PATTERN)


def validate_fleet(fleet: str) -> str:
    """Return ``fleet`` if it is 1–32 characters of ``[A-Za-z0-9_-]``, else raise ValueError."""
    if not isinstance(fleet, str) or _FLEET_RE.fullmatch(fleet) is None:
        raise ValueError(f"fleet name {fleet!r} must be 1-32 characters of [A-Za-z0-9_-]")
    return fleet


def fleet_id(fleet: str) -> int:
    """The u32 fleet id carried in every header: ``zlib.crc32`` of the ASCII fleet name."""
    if type(fleet) is str:  # the usual case, once per payload: remembered
        return _fleet_id_of(fleet)
    return zlib.crc32(validate_fleet(fleet).encode("ascii"))


@functools.lru_cache(maxsize=64)
def _fleet_id_of(fleet: str) -> int:
    return zlib.crc32(validate_fleet(fleet).encode("ascii"))


KEY_PREFIX: Final = "hullwatch"
KeyKind = Literal["dekf", "gamma", "pose", "status", "ranges", "cmd", "clock"]
KEY_KINDS: Final[tuple[KeyKind, ...]] = (
    "dekf", "gamma", "pose", "status", "ranges", "cmd", "clock"
)  # fmt: skip


def _sysid(sysid: int) -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int | np.integer):
        raise ValueError(f"sysid {sysid!r} must be an integer")
    if not 1 <= int(sysid) <= _U16_MAX:
        raise ValueError(f"sysid {sysid} must be in [1, {_U16_MAX}]")
    return int(sysid)


def _uav_key(fleet: str, sysid: int, kind: KeyKind) -> str:
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/uav/{_sysid(sysid)}/{kind}"


def key_dekf(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/dekf``."""
    return _uav_key(fleet, sysid, "dekf")


def key_gamma(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/gamma``."""
    return _uav_key(fleet, sysid, "gamma")


def key_pose(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/pose``."""
    return _uav_key(fleet, sysid, "pose")


def key_status(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/status``."""
    return _uav_key(fleet, sysid, "status")


def key_ranges(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/ranges``."""
    return _uav_key(fleet, sysid, "ranges")


def key_cmd(fleet: str, sysid: int) -> str:
    """``hullwatch/<fleet>/uav/<sysid>/cmd`` (a queryable)."""
    return _uav_key(fleet, sysid, "cmd")


def key_truth(fleet: str) -> str:
    """``hullwatch/<fleet>/truth``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/truth"


def key_clock(fleet: str) -> str:
    """``hullwatch/<fleet>/clock``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/clock"


def key_clock_uav(fleet: str, sysid: int) -> str:
    """A companion's own clock key: its lockstep ACKs and the epochs it announces.

    Only the simulator (sender 0) publishes on :func:`key_clock`; with one key per sender an
    access-control policy can let companions speak on the clock without letting them STEP.
    """
    return _uav_key(fleet, sysid, "clock")


def key_alive(fleet: str, sysid: int) -> str:
    """Liveliness token ``hullwatch/<fleet>/alive/uav/<sysid>``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/alive/uav/{_sysid(sysid)}"


def key_all(fleet: str, kind: KeyKind) -> str:
    """Wildcard over all vehicles, e.g. ``hullwatch/<fleet>/uav/*/dekf``."""
    if kind not in KEY_KINDS:
        raise ValueError(f"key kind {kind!r} must be one of {', '.join(KEY_KINDS)}")
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/uav/*/{kind}"


def key_alive_all(fleet: str) -> str:
    """Wildcard over all liveliness tokens, ``hullwatch/<fleet>/alive/uav/*``."""
    return f"{KEY_PREFIX}/{validate_fleet(fleet)}/alive/uav/*"


@dataclass(frozen=True, slots=True, kw_only=True)
class KeyInfo:
    """A parsed Hullwatch key: ``kind`` is a :data:`KEY_KINDS` entry, "alive", "truth" or
    "clock"; ``sysid`` is None for fleet-wide keys."""

    fleet: str
    kind: str
    sysid: int | None


def _parse_sysid(text: str) -> int | None:
    if not text.isascii() or not text.isdigit() or str(int(text)) != text:
        return None
    value = int(text)
    return value if 1 <= value <= _U16_MAX else None


def parse_key(key: str) -> KeyInfo | None:
    """Parse a concrete Hullwatch key; None for anything else (never raises)."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != KEY_PREFIX or _FLEET_RE.fullmatch(parts[1]) is None:
        return None
    fleet = parts[1]
    if len(parts) == 3 and parts[2] in ("truth", "clock"):
        return KeyInfo(fleet=fleet, kind=parts[2], sysid=None)
    if len(parts) == 5 and parts[2] == "uav" and parts[4] in KEY_KINDS:
        sysid = _parse_sysid(parts[3])
        return None if sysid is None else KeyInfo(fleet=fleet, kind=parts[4], sysid=sysid)
    if len(parts) == 5 and parts[2] == "alive" and parts[3] == "uav":
        sysid = _parse_sysid(parts[4])
        return None if sysid is None else KeyInfo(fleet=fleet, kind="alive", sysid=sysid)
    return None


def sysid_from_key(key: str) -> int | None:
    """The vehicle sysid a key names (``…/uav/<sysid>/…`` or ``…/alive/uav/<sysid>``), else None."""
    info = parse_key(key)
    return None if info is None else info.sysid
