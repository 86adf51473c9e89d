"""The simulator's options: :class:`SimOptions`, everything a run needs, built by the CLI.

A frozen value shared read-only by every part of the running simulator
(:mod:`vehicle_sim.runtime`) and by ``--targets-only`` (:mod:`vehicle_sim.targets_only`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from estimator.core.scenario import Scenario
from estimator.peer_bus import ZenohOptions
from vehicle_sim.core.pose_check import DEFAULT_MAX_POSE_DISTANCE_M
from vehicle_sim.mavlink_endpoint import EndpointConfig

__all__ = ["SimOptions"]


@dataclass(frozen=True, slots=True, kw_only=True)
class SimOptions:
    """Everything the simulator needs (the CLI builds it).

    Attributes
    ----------
    scenario : Scenario
    vehicles : int
    vehicle_model : "unicycle" or "multirotor"
    speedup : float
        Sim seconds per wall second (ignored with ``lockstep``).
    lockstep : bool
    duration_s : float or None
        Stop after this much sim time (None: run until stopped).
    start : "ground" or "airborne"
    home_ned_m : array (N, 3)
        Homes in the fleet frame.
    seed : int
    record_dir : Path or None
    endpoint : EndpointConfig
    zenoh : ZenohOptions or None
        None: no Zenoh (MAVLink only; lockstep impossible).
    lockstep_wait_s : float
        Wall bound on waiting for the companions before step 0.
    lockstep_step_timeout_s : float
        Wall bound on waiting for one step's ACKs (then the step goes ahead, counted).
    lockstep_setpoint_wait_s : float
        Wall bound on waiting for the setpoint an ACK names once the ACK is in: a lost
        setpoint datagram then leaves the previous setpoint held (counted in
        ``lockstep_setpoints_lost``) instead of stalling the step until the timeout.
    substeps : int
    readiness_delay_s : float
    max_pose_distance_m : float
        ``--targets-only``: poses farther from the fleet origin (horizontally) are dropped, m.
    """

    scenario: Scenario
    vehicles: int
    vehicle_model: Literal["unicycle", "multirotor"] = "unicycle"
    speedup: float = 1.0
    lockstep: bool = False
    duration_s: float | None = None
    start: Literal["ground", "airborne"] = "ground"
    home_ned_m: Any = None
    seed: int = 0
    record_dir: Path | None = None
    endpoint: EndpointConfig | None = None
    zenoh: ZenohOptions | None = None
    lockstep_wait_s: float = 30.0
    lockstep_step_timeout_s: float = 10.0
    lockstep_setpoint_wait_s: float = 0.25
    substeps: int = 1
    readiness_delay_s: float = 0.0
    max_pose_distance_m: float = DEFAULT_MAX_POSE_DISTANCE_M
