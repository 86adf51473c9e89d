"""What the companion says about itself: the status body, clock and loop figures, and the
one-line warnings when the autopilot's or a peer's clock disagrees with the fleet clock.

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.clock import HostClock
from estimator.companion.state import _LOG, CompanionState
from estimator.wire import StatusMessage, WireError, encode

_PEER_OFFSET_WARN_STEPS = 2.0  # a peer whose messages run this many steps off: clocks disagree
#: Seconds of autopilot clock samples before the skew warning: its rate figure (and the speedup
#: it suggests) rests on the fit over this span, not on the first few noisy samples.
_SKEW_WARN_MIN_SPAN_S = 2.0


class StatusReport(CompanionState):
    """Status body, clock figures and warnings, loop figures."""

    def status_body(self) -> dict[str, Any]:
        """The status object published at ≥ 2 Hz (and printed by the GCS)."""
        diag = self._last_diag
        live = self.live()
        members = self.members(live)
        body: dict[str, Any] = {
            "sysid": self.sysid,
            "engagement": self.engagement,
            "reason": self.engagement_reason,
            "stack": None if self.stack is None else self.stack.value,
            "profile": self.profile,
            "target_model": self.scenario.filter.target_model,
            "mode": self._mode,
            "armed": self._armed,
            "link_stale": self.link.stale,
            "k": self._last_k,
            # The vehicle's latest pose in the fleet frame (the monitor's top view).
            "position_ned_m": None
            if self._pose.position_ned_m is None
            else [float(x) for x in self._pose.position_ned_m],
            "live": list(live),
            "members": list(members),
            "neighbours": list(self.neighbours(live)),
            "dropped": self.dropped(),
            "counters": dict(self.counters),
            "link_counters": dict(self.link.counters),
            "min_separation_m": self._min_separation_m,
            "loop": self._loop_figures(),
            "setpoint": self._last_setpoint,
            "clock": self.clock_figures(),
            "zenoh": self._zenoh_figures(),
        }
        if diag is not None:
            body.update(
                centre_ned_m=diag.centre_ned_m.tolist(),
                radius_m=float(diag.radius_m),
                slot_rad=self._slot(members),
                gamma_rad=float(self.state.gamma_rad),
                estimates=[
                    {
                        "id": int(tid),
                        "position_ned_m": diag.estimate_position_ned_m[j].tolist(),
                        "velocity_ned_mps": diag.estimate_velocity_ned_mps[j].tolist(),
                        "sigma_position_m": float(diag.sigma_position_m[j]),
                        # Horizontal position covariance [P_nn, P_ne, P_ee] (m²): the
                        # monitor's 2σ ellipses.
                        "covariance_ne_m2": [
                            float(diag.estimate_covariance[j][0, 0]),
                            float(diag.estimate_covariance[j][0, 1]),
                            float(diag.estimate_covariance[j][1, 1]),
                        ],
                    }
                    for j, tid in enumerate(self.target_ids)
                ],
            )
        return body

    def clock_figures(self) -> dict[str, Any]:
        """Where fleet time comes from and how far the autopilot's and the peers' clocks are off."""
        clock = self.fleet_clock
        out: dict[str, Any] = {
            "source": self.clock_source,
            "speedup": self.options.speedup if self.clock_source == "host" else None,
            "epoch_unix_s": None if clock is None else clock.epoch_unix_s,
            "jumps": 0 if clock is None else clock.jumps,
            "autopilot_lag_s": None,
            "autopilot_rate": None,
            "peer_step_offset": {str(s): round(v, 2) for s, v in sorted(self._peer_offset.items())},
        }
        if isinstance(clock, HostClock) and clock.skew.span_s > 0:
            out["autopilot_lag_s"] = round(clock.skew.lag_s, 3)
            out["autopilot_rate"] = round(clock.skew.rate, 4)
        return out

    def _check_clocks(self) -> None:
        """One warning line (each) when the autopilot's clock or a peer's steps disagree with
        the fleet clock by more than a step, with the figure and the remedy."""
        dt = self.params.dt_s
        clock = self.fleet_clock
        if isinstance(clock, HostClock) and not self._skew_warned:
            skew = clock.skew
            if abs(skew.lag_s) > dt and skew.span_s >= _SKEW_WARN_MIN_SPAN_S:
                behind = skew.lag_s > 0
                remedy = (
                    "lower --speedup (of the autopilots and the companions), or give the "
                    "autopilot more CPU"
                    if behind
                    else f"give the companions the autopilots' speedup (--speedup "
                    f"{clock.speedup * skew.rate:.3g}?)"
                )
                _LOG.warning(
                    "sysid %d: autopilot clock %.2f s %s the fleet clock over %.0f s (it runs "
                    "at %.3fx fleet time, speedup %g): %s",
                    self.sysid, abs(skew.lag_s), "behind" if behind else "ahead of",
                    skew.span_s, skew.rate, clock.speedup, remedy,
                )  # fmt: skip
                self._skew_warned = True
                self._count("clock_warnings")
        for peer, offset in list(self._peer_offset.items()):
            if abs(offset) < _PEER_OFFSET_WARN_STEPS or peer in self._peer_offset_warned:
                continue
            self._peer_offset_warned.add(peer)
            self._count("clock_warnings")
            side = "ahead of" if offset > 0 else "behind"
            remedy = (
                "sync the companion computers' clocks (NTP/chrony) or check their --speedup"
                if self.clock_source == "host"
                else "fly on one fleet clock: --clock host (the default on ArduPilot and PX4)"
            )
            _LOG.warning(
                "sysid %d: sysid %d steps %.0f steps (%.1f s) %s ours: fleet clocks disagree, "
                "its messages cannot be fused; %s",
                self.sysid, peer, abs(offset), abs(offset) * dt, side, remedy,
            )  # fmt: skip

    def _zenoh_figures(self) -> dict[str, Any]:
        """This session's zenoh id and the sessions it has a transport to now: which vehicle
        lost which link, when status arrives but commands do not."""
        try:
            sessions = [zid for zid, _ in self.bus.connected_sessions()]
            return {"zid": self.bus.zid, "sessions": sessions}
        except Exception:  # a closing session: no figures, the status still goes out
            return {}

    def _loop_figures(self) -> dict[str, float]:
        # Over the last 2000 steps / ticks: one conversion each (status goes out at 2.5 Hz).
        latency = np.asarray(self.latency_s[-2000:])
        busy = np.asarray(self._loop_busy_s[-2000:])
        lat50, lat99 = np.percentile(latency, (50, 99)) if latency.size else (0.0, 0.0)
        return {
            "step_wall_s": self._step_wall_s,
            "latency_p50_s": float(lat50),
            "latency_p99_s": float(lat99),
            "zenoh_bytes_per_step": self.zenoh_bytes / max(1, self.counters.get("steps", 1)),
            "busy_p50_s": float(np.median(busy)) if busy.size else 0.0,
            "busy_max_s": float(busy.max()) if busy.size else 0.0,
        }

    def _publish_status(self) -> None:
        k = self._last_k or 0
        t = k * self.params.dt_s
        try:
            msg = StatusMessage(sender=self.sysid, k=k, t_s=t, body=self.status_body())
            self._put(self._pub_status, encode(msg, self.fleet))
        except WireError as exc:
            self._count("status_errors")
            _LOG.debug("status not sent: %s", exc)
