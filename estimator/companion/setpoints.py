"""The law's output u as the autopilot's setpoint, capped at the geofence.

``velocity``: a NED velocity and a yaw rate from the virtual attitude (integrated here);
``rates``: body rates and a thrust. Only while commanding, or a hold answering a lockstep STEP.

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.companion.state import _LOG, CompanionState
from estimator.core.engagement import Phase, SetpointSent
from estimator.core.engagement import commanding as is_commanding
from estimator.core.fence import cap_body_rates, cap_velocity
from estimator.core.rotation import euler_rates, reorthonormalize, rotation_to_euler, so3_exp
from estimator.core.types import FloatArray


class Setpoints(CompanionState):
    """Setpoint profiles, virtual attitude, fence caps."""

    def _send_setpoint(
        self, u: FloatArray, law_rotation: FloatArray
    ) -> tuple[dict[str, Any], int | None]:
        """The setpoint of this step, if commanding (or a hold answering a lockstep STEP)."""
        dt = self.params.dt_s
        v = float(u[0])
        rates = (float(u[1]), float(u[2]), float(u[3]))
        streaming = is_commanding(self._eng)
        stale = self._link_stale()
        if stale and streaming and not self._stale_reported:
            _LOG.warning("sysid %d: autopilot link stale: not commanding", self.sysid)
        self._stale_reported = stale
        commanding = streaming and not stale
        hold = self._eng.phase is Phase.HOLD or (self.options.lockstep and not commanding)
        seq: int | None = None
        setpoint: dict[str, Any] = {}
        can_send = self.link.can_send() and (not stale or self.options.lockstep)
        if self.profile == "velocity":
            # v_NED = R_virtual [v, 0, 0]ᵀ, yaw rate = ψ̇ of the virtual attitude.
            velocity = law_rotation[:, 0] * v
            yaw_rate = float(euler_rates(rotation_to_euler(law_rotation), np.asarray(rates))[2])
            half = so3_exp(np.asarray(rates) * (0.5 * dt))
            self._virtual_rotation = reorthonormalize(law_rotation @ half @ half)
            velocity = self._fence_velocity(velocity)
            if commanding:
                setpoint = {"velocity_ned_mps": velocity.tolist(), "yaw_rate_rad_s": yaw_rate}
                if can_send:
                    seq = self.link.send_velocity(
                        (float(velocity[0]), float(velocity[1]), float(velocity[2])), yaw_rate
                    )
            elif hold and can_send:
                setpoint = {"velocity_ned_mps": [0.0, 0.0, 0.0], "yaw_rate_rad_s": 0.0}
                seq = self.link.send_velocity((0.0, 0.0, 0.0), 0.0)
        else:
            lo, hi = self.params.u_min[0], self.params.u_max[0]
            thrust = min(1.0, max(0.0, (v - lo) / (hi - lo))) if hi > lo else 0.0
            if commanding:
                rates = self._fence_rates(v, rates, law_rotation)
                setpoint = {"surge_mps": v, "body_rates_rad_s": list(rates), "thrust": thrust}
                if can_send:
                    seq = self.link.send_rates(rates, thrust)
            elif hold and can_send:
                setpoint = {"surge_mps": lo, "body_rates_rad_s": [0.0, 0.0, 0.0], "thrust": 0.0}
                seq = self.link.send_rates((0.0, 0.0, 0.0), 0.0)
        if seq is not None:
            setpoint["mavlink_seq"] = seq
            setpoint["hold"] = not commanding
            self._count("setpoints")
        self._last_setpoint = setpoint
        if commanding and seq is not None:
            self._engage([SetpointSent()])  # PX4's OFFBOARD clock starts at the first one
        return setpoint, seq

    def _fence_velocity(self, velocity: FloatArray) -> FloatArray:
        """Cap a velocity setpoint at the geofence cylinder (no motion further outside)."""
        pos = self._pose.position_ned_m
        if pos is None:
            return velocity
        capped = cap_velocity(self._fence, pos, velocity)
        if not np.array_equal(capped, velocity):
            self._count("fence_caps")
        return capped

    def _fence_rates(
        self, surge_mps: float, rates: tuple[float, float, float], rotation: FloatArray
    ) -> tuple[float, float, float]:
        """Cap the rates profile's body rates at the geofence (no turn further outside)."""
        pos = self._pose.position_ned_m
        if pos is None:
            return rates
        law = np.asarray(rates)
        capped = cap_body_rates(
            self._fence, pos, rotation, surge_mps, law, self.params.dt_s,
            self.params.u_min[1:], self.params.u_max[1:],
        )  # fmt: skip
        if np.array_equal(capped, law):
            return rates
        self._count("fence_caps")
        return (float(capped[0]), float(capped[1]), float(capped[2]))
