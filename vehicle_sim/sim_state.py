"""The running simulator's shared state: the world, the autopilots, the links and the counters.

:class:`SimState` is the one mutable object the parts of the simulator share by reference
(composition, not inheritance): the step loop (:mod:`vehicle_sim.runtime`) replaces ``world``
each step and updates ``busy_fraction`` and ``polls``; the MAVLink handling
(:mod:`vehicle_sim.mavlink_handling`) changes the autopilots' states, tables and stream
schedules; telemetry (:mod:`vehicle_sim.telemetry`) and lockstep (:mod:`vehicle_sim.lockstep`)
read them. They are shared because every one of them acts on the same vehicles at the same
step, all from the simulator's one thread (Zenoh callbacks only fill the Zenoh side's mailboxes).
The helpers here are the few actions every part takes: count, drop, STATUSTEXT, COMMAND_ACK.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vehicle_sim.core import autopilot as ap
from vehicle_sim.core.kinematics import UnicycleLimits
from vehicle_sim.core.multirotor import MultirotorParams
from vehicle_sim.core.range_sensor import RangeSensorParams
from vehicle_sim.core.world import WorldConfig, WorldState
from vehicle_sim.drops import warn_once
from vehicle_sim.mavlink_endpoint import Endpoint, Incoming, LinkId, LinkKind, StreamSchedule
from vehicle_sim.options import SimOptions
from vehicle_sim.zenoh_side import ZenohSide

__all__ = ["SimState", "SimVehicle"]

logger = logging.getLogger("vehicle_sim.runtime")  # the simulator's one log name (CLI quiets it)


@dataclass
class SimVehicle:
    """One simulated vehicle's autopilot: its state, parameters and streams per link kind."""

    index: int
    sysid: int
    state: ap.AutopilotState
    table: ap.ParameterTable
    schedules: dict[LinkKind, StreamSchedule]
    setpoint_seqs: set[int] = field(default_factory=set)

    def limits(self) -> UnicycleLimits:
        """Surge and body-rate limits from the parameter table."""
        t = self.table
        return UnicycleLimits(
            u_min=(t["HW_V_MIN"], t["HW_P_MIN"], t["HW_Q_MIN"], t["HW_R_MIN"]),
            u_max=(t["HW_V_MAX"], t["HW_P_MAX"], t["HW_Q_MAX"], t["HW_R_MAX"]),
        )

    def multirotor(self) -> MultirotorParams:
        """Multirotor response from the parameter table."""
        t = self.table
        return MultirotorParams(
            time_constant_s=t["HW_MR_TAU"],
            max_horizontal_speed_mps=t["HW_MR_SPD_XY"],
            max_vertical_speed_mps=t["HW_MR_SPD_Z"],
            max_acceleration_mps2=t["HW_MR_ACC"],
            max_yaw_rate_rad_s=t["HW_MR_YAW_RATE"],
        )

    def sensor(self) -> RangeSensorParams:
        """Range sensor from the parameter table (HW_RNG_MAX ≤ 0: unlimited)."""
        t = self.table
        return RangeSensorParams(
            sigma_m=t["HW_RNG_SIGMA"],
            interval_s=t["HW_RNG_INTVL"],
            dropout_probability=t["HW_RNG_DROP"],
            max_range_m=t["HW_RNG_MAX"] if t["HW_RNG_MAX"] > 0 else math.inf,
        )


class SimState:
    """What the simulator's parts share (see the module docstring for who writes what).

    Parameters
    ----------
    options : SimOptions
    config : WorldConfig
    world : WorldState
        The world at the current step k (replaced by the step loop).
    vehicles : list of SimVehicle
    endpoint : Endpoint
    clock : callable
        Wall monotonic clock.
    """

    def __init__(
        self,
        *,
        options: SimOptions,
        config: WorldConfig,
        world: WorldState,
        vehicles: list[SimVehicle],
        endpoint: Endpoint,
        clock: Callable[[], float],
    ) -> None:
        self.options = options
        self.config = config
        self.world = world
        self.vehicles = vehicles
        self.endpoint = endpoint
        self.clock = clock
        self.zenoh: ZenohSide | None = None
        self.counters: dict[str, int] = {}
        self.stop_event = threading.Event()
        self.busy_fraction = 0.0
        self.polls = 0  # pump calls (each reads every socket once)
        self.body_rates = np.zeros((len(vehicles), 3))
        self._warned: set[tuple[int, str]] = set()

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def drop(self, sysid: int, key: str, detail: str, n: int = 1) -> None:
        self.count(key, n)
        warn_once(self._warned, sysid, key, detail)

    def local(self, i: int) -> Any:
        return self.world.position_ned_m[i] - self.config.home_ned_m[i]

    def yaw(self, i: int) -> float:
        r = self.world.rotation[i]
        return math.atan2(float(r[1, 0]), float(r[0, 0]))

    def links(self, i: int) -> list[LinkId]:
        return [LinkId(i, kind) for kind in self.vehicles[i].schedules]

    def send_texts(self, i: int, texts: tuple[ap.StatusText, ...]) -> None:
        for text in texts:
            logger.info("sysid %d: %s", i + 1, text.text)
            for link in self.links(i):
                self.endpoint.send(
                    link, "STATUSTEXT", severity=int(text.severity), text=text.text.encode()
                )

    def ack(self, msg: Incoming, i: int, command: int, result: ap.Result) -> None:
        self.endpoint.send(
            LinkId(i, msg.link.kind),
            "COMMAND_ACK",
            command=command,
            result=int(result),
            target_system=msg.src_system,
            target_component=msg.src_component,
        )
