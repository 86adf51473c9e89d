"""What ``up`` tells while a run goes and at its end, for both launchers (the Hullwatch
simulator and real autopilots): a progress line every 10 s of fleet time (t, vehicles engaged,
RMSE so far) and each companion's step figures (steps done, missed, fused without every peer),
from the companions' Zenoh status and the simulator's truth.

:class:`FleetFeed` only stores what arrives (zenoh threads); the figures are pure functions of
its snapshots, so they are tested without processes.
"""

from __future__ import annotations

import ast
import math
import re
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from estimator.wire import StatusMessage, TruthMessage, WireError, decode_sample

__all__ = [
    "MISSED_WARN_FRACTION",
    "PROGRESS_EVERY_S",
    "CompanionSteps",
    "FleetFeed",
    "RmseAccumulator",
    "companion_logs",
    "companion_steps",
    "final_steps",
    "progress_line",
    "speed_warning",
]

PROGRESS_EVERY_S = 10.0  # fleet seconds between progress lines
#: ``up`` warns when a companion missed more than this fraction of its steps.
MISSED_WARN_FRACTION = 0.05
_TRUTH_KEPT = 600  # truth samples kept by k (60 s of fleet time at Δt 0.1 s)


class FleetFeed:
    """The companions' latest status bodies and the simulator's recent truth, by k."""

    def __init__(self, fleet: str) -> None:
        self.fleet = fleet
        self._lock = threading.Lock()
        self._status: dict[int, dict[str, Any]] = {}
        self._truth: OrderedDict[int, dict[int, tuple[float, float, float]]] = OrderedDict()
        self.invalid = 0

    def on_status(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=StatusMessage)
        except WireError:
            with self._lock:
                self.invalid += 1
            return
        with self._lock:
            self._status[msg.sender] = dict(msg.body)

    def on_truth(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet=self.fleet, expected_type=TruthMessage)
        except WireError:
            with self._lock:
                self.invalid += 1
            return
        positions = {
            int(tid): (float(p[0]), float(p[1]), float(p[2]))
            for tid, p in zip(msg.target_ids, msg.target_position_ned_m, strict=True)
        }
        with self._lock:
            self._truth[msg.k] = positions
            while len(self._truth) > _TRUTH_KEPT:
                self._truth.popitem(last=False)

    def status(self) -> dict[int, dict[str, Any]]:
        """The latest status body of each companion (by sysid)."""
        with self._lock:
            return dict(self._status)

    def truth_at(self, k: int) -> dict[int, tuple[float, float, float]] | None:
        """The vessels' true NED positions at step k, if still kept."""
        with self._lock:
            return self._truth.get(k)


@dataclass(slots=True)
class RmseAccumulator:
    """Position RMSE over (companion, vessel, step) samples, each (sysid, k) counted once."""

    squared_sum_m2: float = 0.0
    samples: int = 0
    _seen: set[tuple[int, int]] | None = None

    def add(self, feed: FleetFeed) -> None:
        """Add every companion's latest estimates whose step has truth and is new."""
        if self._seen is None:
            self._seen = set()
        for sysid, body in feed.status().items():
            k = body.get("k")
            estimates = body.get("estimates")
            if not isinstance(k, int) or not isinstance(estimates, list):
                continue
            if (sysid, k) in self._seen:
                continue
            truth = feed.truth_at(k)
            if truth is None:
                continue
            self._seen.add((sysid, k))
            for e in estimates:
                tid = e.get("id") if isinstance(e, Mapping) else None
                true = truth.get(tid) if isinstance(tid, int) else None
                p = e.get("position_ned_m") if isinstance(e, Mapping) else None
                if true is None or not isinstance(p, list) or len(p) != 3:
                    continue
                d2 = sum((float(a) - b) ** 2 for a, b in zip(p, true, strict=True))
                if math.isfinite(d2):
                    self.squared_sum_m2 += d2
                    self.samples += 1

    @property
    def rmse_m(self) -> float | None:
        return math.sqrt(self.squared_sum_m2 / self.samples) if self.samples else None


def progress_line(
    prog: str,
    t_s: float,
    status: Mapping[int, Mapping[str, Any]],
    n: int,
    rmse_m: float | None,
    *,
    since_engaged_s: float | None = None,
    lag_s: float | None = None,
) -> str:
    """``up: t 40 s; engaged 3/3 (1:streaming 2:streaming 3:streaming); RMSE so far 4.21 m``."""
    states = " ".join(
        f"{s}:{'—' if status.get(s) is None else status[s].get('engagement')}"
        for s in range(1, n + 1)
    )
    engaged = sum(1 for b in status.values() if b.get("engagement") == "streaming")
    since = "" if since_engaged_s is None else f", tracking {since_engaged_s:.0f} s"
    rmse = "—" if rmse_m is None else f"{rmse_m:.2f} m"
    lag = "" if lag_s is None else f"; autopilot clock lag ≤ {lag_s:.2f} s"
    return (
        f"{prog}: t {t_s:.0f} s{since}; engaged {engaged}/{n} ({states}); RMSE so far {rmse}{lag}"
    )


@dataclass(frozen=True, slots=True)
class CompanionSteps:
    """One companion's step figures from its last status: steps run (k + 1), steps missed
    (fleet time moved on before the step could run: predicted over), steps fused without
    every neighbour's message."""

    sysid: int
    steps: int
    missed_steps: int
    fused_partial: int

    @property
    def missed_fraction(self) -> float:
        return self.missed_steps / self.steps if self.steps else 0.0

    def as_json(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "missed_steps": self.missed_steps,
            "missed_fraction": round(self.missed_fraction, 4),
            "fused_partial": self.fused_partial,
        }


def companion_steps(status: Mapping[int, Mapping[str, Any]]) -> list[CompanionSteps]:
    """The step figures of every companion heard (sorted by sysid)."""
    out = []
    for sysid in sorted(status):
        body = status[sysid]
        counters = body.get("counters")
        counters = counters if isinstance(counters, Mapping) else {}
        k = body.get("k")

        def count(name: str, c: Mapping[str, Any] = counters) -> int:
            value = c.get(name, 0)
            return value if isinstance(value, int) and value >= 0 else 0

        out.append(
            CompanionSteps(
                sysid=sysid,
                steps=k + 1 if isinstance(k, int) and k >= 0 else 0,
                missed_steps=count("missed_steps"),
                fused_partial=count("fused_partial"),
            )
        )
    return out


_STOP_LINE = re.compile(
    r"stopped at k = (?P<k>\d+|None); dropped \{[^}]*\}; counters (?P<counters>\{[^}]*\})\s*$"
)


def companion_logs(directory: Path, vehicles: int) -> dict[int, str]:
    """Each companion's log in a run folder (``companion-<sysid>.log``; missing ones left out)."""
    logs = {}
    for sysid in range(1, vehicles + 1):
        try:
            logs[sysid] = (directory / f"companion-{sysid}.log").read_text(errors="replace")
        except OSError:
            continue
    return logs


def final_steps(figures: list[CompanionSteps], logs: Mapping[int, str]) -> list[CompanionSteps]:
    """The step figures from each companion's own last line (``stopped at k = …; counters
    {…}``, printed as it exits), where its log has one: the last status heard lags the end of
    the run by up to a status period, tens of steps in lockstep. Others keep their status."""
    by_sysid = {f.sysid: f for f in figures}
    for sysid, text in logs.items():
        found = [m for line in text.splitlines() if (m := _STOP_LINE.search(line))]
        if not found or found[-1].group("k") == "None":
            continue
        try:
            counters = ast.literal_eval(found[-1].group("counters"))
        except (ValueError, SyntaxError):
            continue
        if not isinstance(counters, dict):
            continue

        def count(name: str, c: dict[Any, Any] = counters) -> int:
            value = c.get(name, 0)
            return value if isinstance(value, int) and value >= 0 else 0

        by_sysid[sysid] = CompanionSteps(
            sysid=sysid,
            steps=int(found[-1].group("k")) + 1,
            missed_steps=count("missed_steps"),
            fused_partial=count("fused_partial"),
        )
    return [by_sysid[s] for s in sorted(by_sysid)]


def steps_summary(figures: list[CompanionSteps]) -> str:
    """``companions: 1: 2001 steps, missed 0 (0.0%), fused without every peer 3; 2: …``."""
    if not figures:
        return "companions: no status heard"
    parts = [
        f"{c.sysid}: {c.steps} steps, missed {c.missed_steps} ({100 * c.missed_fraction:.1f}%), "
        f"fused without every peer {c.fused_partial}"
        for c in figures
    ]
    return "companions: " + "; ".join(parts)


def speed_warning(figures: list[CompanionSteps], pace: str) -> str | None:
    """A warning when a companion missed more than :data:`MISSED_WARN_FRACTION` of its steps
    (the pace is more than the machine sustains), with the figure; else None."""
    worst = max(figures, key=lambda c: c.missed_fraction, default=None)
    if worst is None or worst.missed_fraction <= MISSED_WARN_FRACTION:
        return None
    return (
        f"warning: companion {worst.sysid} missed {worst.missed_steps} of {worst.steps} steps "
        f"({100 * worst.missed_fraction:.1f}%): {pace} is more than this machine sustains; "
        "lower --speedup or use --lockstep"
    )


@dataclass(slots=True)
class FleetDuration:
    """``--duration S`` of the monitor and the recorder: S seconds of fleet time, counted from
    the first fleet time heard (the companions' status, the simulator's truth); while none has
    been heard (``--no-zenoh``, nothing running yet), wall seconds stand in for it."""

    duration_s: float | None
    wall_start_s: float
    first_fleet_s: float | None = None
    last_fleet_s: float | None = None
    wall_at_first_fleet_s: float | None = None

    def see(self, fleet_t_s: float | None, wall_now_s: float) -> None:
        """Note the latest fleet time heard (None: none)."""
        if fleet_t_s is None or not math.isfinite(fleet_t_s):
            return
        if self.first_fleet_s is None:
            self.first_fleet_s = fleet_t_s
            self.wall_at_first_fleet_s = wall_now_s
        self.last_fleet_s = max(fleet_t_s, self.last_fleet_s or fleet_t_s)

    def elapsed_s(self, wall_now_s: float) -> float:
        """Seconds counted so far: wall seconds until fleet time is heard, then fleet seconds
        added to the wall seconds that went before."""
        if self.first_fleet_s is None or self.last_fleet_s is None:
            return wall_now_s - self.wall_start_s
        assert self.wall_at_first_fleet_s is not None
        before = self.wall_at_first_fleet_s - self.wall_start_s
        return before + (self.last_fleet_s - self.first_fleet_s)

    def done(self, wall_now_s: float) -> bool:
        return self.duration_s is not None and self.elapsed_s(wall_now_s) >= self.duration_s
