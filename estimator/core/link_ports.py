"""Which loopback UDP port carries each vehicle's companion link (pure).

Vehicle i (0-based) of the built-in simulator talks to its companion on ``base + i`` like PX4
SITL's API links (14540 + i), but a fleet of more than ten would put vehicle 11 on 14550, the
port every vehicle's ground-station stream goes to: that companion would read the whole
fleet's telemetry as its own autopilot's. So the GCS port is skipped: with the defaults vehicles
1-10 are on 14540-14549 and vehicles 11, 12, … on 14551, 14552, …
"""

from __future__ import annotations

from typing import Final

__all__ = ["DEFAULT_COMPANION_BASE_PORT", "DEFAULT_GCS_PORT", "companion_link_port"]

DEFAULT_COMPANION_BASE_PORT: Final = 14540
DEFAULT_GCS_PORT: Final = 14550


def companion_link_port(base: int, index: int, skip: int | None = DEFAULT_GCS_PORT) -> int:
    """The UDP port of vehicle ``index`` (0-based): the index-th port from ``base`` that is not
    ``skip`` (the GCS port; None skips nothing)."""
    if index < 0:
        raise ValueError(f"vehicle index must be >= 0, got {index}")
    port = base + index
    if skip is not None and base <= skip <= port:
        port += 1
    return port
