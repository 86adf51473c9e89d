"""Dropped-input accounting shared by the simulator and ``--targets-only``.

Bad input is dropped and counted, never raised: one warning per (sysid, counter), a summary
every :data:`DROP_REPORT_S`; ranges the wire cannot carry are left out and counted
(``dropped_range_bound``). Both runtimes log under ``vehicle_sim.runtime`` (the name the CLI
quiets without ``--verbose``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from estimator.wire import MAX_RANGE_M
from vehicle_sim.zenoh_side import ZenohSide

__all__ = ["DROP_REPORT_S", "publish_ranges_guarded", "warn_once"]

logger = logging.getLogger("vehicle_sim.runtime")

# Sim seconds between reports of dropped input (STATUSTEXT + log) when there were new drops
# (--targets-only: wall seconds; its steps follow the poses).
DROP_REPORT_S = 5.0


def warn_once(warned: set[tuple[int, str]], sysid: int, key: str, detail: str) -> None:
    """One warning per (sysid, counter); the rest are only counted."""
    if (sysid, key) in warned:
        return
    warned.add((sysid, key))
    logger.warning("sysid %d: %s; counted as %s (not logged again)", sysid, detail, key)


def publish_ranges_guarded(
    zenoh: ZenohSide,
    drop: Callable[..., None],
    sysid: int,
    k: int,
    t: float,
    target_ids: Any,
    ranges: Any,
) -> None:
    """One vehicle's ranges on Zenoh; what the wire cannot carry is dropped and counted
    (``dropped_range_bound``), never raised."""
    try:
        left_out = zenoh.publish_ranges(sysid, k=k, t_s=t, target_ids=target_ids, range_m=ranges)
    except ValueError as exc:  # WireError included
        drop(sysid, "dropped_range_bound", f"ranges at k = {k} not published: {exc}")
        return
    if left_out:
        drop(
            sysid,
            "dropped_range_bound",
            f"{left_out} range(s) at k = {k} beyond {MAX_RANGE_M:g} m left out",
            left_out,
        )
