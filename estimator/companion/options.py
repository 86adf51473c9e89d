"""What a companion is told: :class:`CompanionOptions` (the CLI builds it) and its choices.

Also the two scenario tweaks the options imply (the target model, a tracker index beyond the
scenario's trackers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from estimator.core.engagement import Phase
from estimator.core.scenario import Scenario
from estimator.peer_bus import ZenohOptions

Profile = Literal["rates", "velocity"]
ProfileChoice = Literal["auto", "rates", "velocity"]
ClockChoice = Literal["auto", "host", "autopilot"]
TargetModelChoice = Literal["auto", "paper", "surface"]
PeerPosesChoice = Literal["auto", "all", "neighbours"]

#: ``peer_poses = "auto"`` receives only the graph neighbours' poses above this many trackers.
POSE_FANOUT_TRACKERS = 10


Engagement = Phase  # engagement phases (the machine is estimator.core.engagement)


@dataclass(frozen=True, slots=True, kw_only=True)
class CompanionOptions:
    """Everything a companion needs (the CLI builds it).

    Attributes
    ----------
    sysid : int
        The vehicle's (and this companion's) MAVLink system id; tracker index sysid − 1.
    mavlink_url, baud : str, int
        pymavlink connection string and serial baud rate.
    scenario : Scenario
        Filter, control, targets' priors, fleet name, epoch, origin.
    zenoh : ZenohOptions
    profile : "auto", "rates" or "velocity"
        "auto": ``rates`` on the Hullwatch simulator's unicycle, ``velocity`` on anything else.
    clock : "auto", "host" or "autopilot"
        Where fleet time comes from: the autopilot's SYSTEM_TIME, or this computer's clock
        (t = speedup · (Unix − epoch)). "auto": the autopilot on the Hullwatch simulator (it is
        the world's clock), the host on ArduPilot, PX4 and others (their clocks drift apart).
    speedup : float
        ``clock`` host: fleet seconds per wall second (a SITL fleet run faster than real time).
    target_model : "auto", "paper" or "surface"
        "auto": the scenario's on the Hullwatch simulator, ``surface`` (vessels on the sea) on
        real autopilots.
    autostart : bool
        Engage without waiting for ``track start``.
    lockstep : bool
        Answer the simulator's STEP k with an ACK; fuse every live peer's message, no deadline.
    epoch : "auto", "scenario" or a Unix time
        "auto": the scenario's epoch with the Hullwatch simulator, else the fleet's (…/clock) or
        the first Unix time seen.
    signing_key : bytes or None
    record_dir : Path or None
    takeoff_height_m : float or None
        NAV_TAKEOFF height above home (None: the tracker's ``paper_safe`` start height).
    fence_radius_m, fence_min_height_m, fence_max_height_m : float
        Geofence cylinder about the fleet origin (heights above the origin).
    height_offset_m : float
        Added to this tracker's flying height (the law sees the vehicle that much lower).
    min_separation_m : float
        Warn when a peer is closer.
    peer_poses : str
        Whose poses to receive (the separation watch): ``all`` peers, the graph
        ``neighbours`` only, or ``auto``: the neighbours on a sparse graph of more than
        :data:`POSE_FANOUT_TRACKERS` trackers (on a ring, the UAVs beside it on the circle),
        else all. A pose costs every receiver a callback each step: N − 1 of them per step
        is what limits a 20-UAV fleet on 2 cores.
    fusion_deadline_fraction : float
        Free running: fuse what arrived after this fraction of a step's wall duration.
    lockstep_peer_wait_s : float
        Lockstep: wall bound on waiting for one step's peer messages (a lost one is fused
        without, counted in ``fused_partial``).
    lockstep_pose_wait_s : float
        Lockstep: wall bound on waiting for the telemetry of the simulator's STEP k; a lost
        datagram then steps on the previous pose (counted in ``stale_pose_steps``).
    """

    sysid: int
    mavlink_url: str
    scenario: Scenario
    zenoh: ZenohOptions
    baud: int = 115200
    profile: ProfileChoice = "auto"
    clock: ClockChoice = "auto"
    speedup: float = 1.0
    target_model: TargetModelChoice = "auto"
    autostart: bool = False
    lockstep: bool = False
    epoch: str | float = "auto"
    signing_key: bytes | None = None
    record_dir: Path | None = None
    takeoff_height_m: float | None = None
    fence_radius_m: float = 1000.0
    fence_min_height_m: float = 10.0
    fence_max_height_m: float = 120.0
    height_offset_m: float = 0.0
    min_separation_m: float = 5.0
    peer_poses: PeerPosesChoice = "auto"
    fusion_deadline_fraction: float = 0.5
    lockstep_peer_wait_s: float = 5.0
    lockstep_pose_wait_s: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 250:
            raise ValueError(f"sysid {self.sysid} must be in [1, 250]")
        if self.profile not in ("auto", "rates", "velocity"):
            raise ValueError(f"profile {self.profile!r} must be auto, rates or velocity")
        if self.clock not in ("auto", "host", "autopilot"):
            raise ValueError(f"clock {self.clock!r} must be auto, host or autopilot")
        if self.peer_poses not in ("auto", "all", "neighbours"):
            raise ValueError(f"peer_poses {self.peer_poses!r} must be auto, all or neighbours")
        if self.target_model not in ("auto", "paper", "surface"):
            raise ValueError(f"target_model {self.target_model!r} must be auto, paper or surface")
        if not (math.isfinite(self.speedup) and self.speedup > 0):
            raise ValueError("speedup must be finite and > 0")
        if self.lockstep and self.clock == "host":
            raise ValueError("lockstep steps on the simulator's clock: drop --clock host")
        if not (0.0 < self.fusion_deadline_fraction <= 1.0):
            raise ValueError("fusion_deadline_fraction must be in (0, 1]")
        if not self.fence_min_height_m < self.fence_max_height_m:
            raise ValueError("fence_min_height_m must be < fence_max_height_m")
        for name in (
            "fence_radius_m",
            "min_separation_m",
            "lockstep_peer_wait_s",
            "lockstep_pose_wait_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0")
        if not math.isfinite(self.height_offset_m):
            raise ValueError("height_offset_m must be finite")
        if isinstance(self.epoch, str) and self.epoch not in ("auto", "scenario"):
            raise ValueError("epoch must be 'auto', 'scenario' or a Unix time")


def _with_target_model(scenario: Scenario, model: Literal["paper", "surface"]) -> Scenario:
    import dataclasses

    return dataclasses.replace(
        scenario, filter=dataclasses.replace(scenario.filter, target_model=model)
    )


def _with_trackers(scenario: Scenario, trackers: int) -> Scenario:
    import dataclasses

    return dataclasses.replace(scenario, trackers=trackers)
