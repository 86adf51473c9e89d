"""The autopilot seen through its telemetry: pose, mode, clock, identity, reboots.

MAVLink messages are turned into the fleet-frame pose (:class:`_Pose`), the mode and arming
state, and the fleet clock's SYSTEM_TIME; a bad field drops its message (counted). Once the
autopilot is identified, the ``auto`` profile, clock and target model are resolved, the fleet
clock is made and the streams requested; a reboot or a reconnect starts that over.

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

import math

import numpy as np

from estimator.clock import FleetClock, HostClock
from estimator.companion.options import _with_target_model
from estimator.companion.state import _LOG, CompanionState, _Pose
from estimator.core.engagement import Reconnected, boot_went_back, telemetry_events
from estimator.core.frames import GeodeticOrigin, geodetic_to_ned
from estimator.mavlink_link import LinkMessage, Stack

_FLAG_ARMED = 128
# What the loop reads, no more: every MAVLink message parsed costs ~40 µs of the companion's CPU.
_STREAM_RATES_HZ = {
    "SYSTEM_TIME": 2.0,  # the boot→Unix offset only: it is constant while the autopilot runs
    "GPS_RAW_INT": 0.0,  # off on this link (unused; the GCS link keeps its own rate)
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "SYS_STATUS": 1.0,
}
# Asked of real autopilots only (the simulator has none): landed_state decides "airborne".
_AUTOPILOT_RATES_HZ = {"EXTENDED_SYS_STATE": 2.0}
_POSE_MESSAGES = ("GPS_GLOBAL_ORIGIN", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
_EPOCH_LISTEN_S = 1.5  # "auto": listen this long for a fleet epoch before announcing our own
_MAV_TYPE_FIXED_WING = 1  # what the Hullwatch simulator's unicycle says it is


class AutopilotTelemetry(CompanionState):
    """Telemetry into the pose; identification; reboots and reconnects."""

    def _watch_autopilot(self, messages: list[LinkMessage]) -> None:
        """Engagement events from the telemetry; a reboot (time_boot_ms back, or a HEARTBEAT
        after the link was found silent) is handled as a reconnect."""
        if not messages:
            last = self.link.last_message_s
            if (
                not self.options.lockstep  # lockstep: the simulator sets the pace
                and last is not None
                and self._clock() - last >= self.link.reconnect_after_s
            ):
                self._silent = True
            return
        events = self._eng_events
        for msg in messages:
            f = msg.fields
            name = msg.name
            boot_ms = f.get("time_boot_ms")
            if boot_ms is not None:
                if boot_went_back(self._boot_ms, int(boot_ms)):
                    self._autopilot_restarted(
                        f"autopilot rebooted (time_boot_ms {self._boot_ms} → {boot_ms})"
                    )
                self._boot_ms = int(boot_ms)
            if name == "HEARTBEAT" and self._silent:
                self._autopilot_restarted("autopilot back after a silence")
            events.extend(telemetry_events(name, f))

    def _autopilot_restarted(self, why: str) -> None:
        """A reconnect or a reboot: identify again, new streams and clock; engagement IDLE."""
        _LOG.warning("sysid %d: %s", self.sysid, why)
        self._streams_requested = False
        self.stack = None
        self._last_system_time = None  # the old boot's: would misplace the new boot's poses
        clock = self.fleet_clock
        if clock is not None:
            epoch, heard = clock.epoch_unix_s, self._clock_epoch_heard
            if epoch is not None and (heard is None or epoch < heard):
                # --epoch auto: the clock made anew keeps the epoch flown on, else k would
                # start again from 0 and no step would run until it passed the last one.
                self._clock_epoch_heard = epoch
            clock.reset()
            self.fleet_clock = None
        self._silent = False
        self._boot_ms = None
        self._eng_events.append(Reconnected(reason=why))

    def _on_telemetry(self, messages: list[LinkMessage]) -> None:
        pose = self._pose
        origin = self.scenario.origin
        for msg in messages:
            try:
                self._on_message(msg, pose, origin)
            except (ValueError, TypeError, KeyError) as exc:
                # A field out of its domain (a latitude of 214°, a NaN): dropped and counted.
                self.drops.add("invalid")
                self.drops.add("telemetry_value")
                _LOG.debug("sysid %d: %s dropped: %s", self.sysid, msg.name, exc)

    def _on_message(self, msg: LinkMessage, pose: _Pose, origin: GeodeticOrigin) -> None:
        """One autopilot message into the pose, mode and clock (raises on a bad value)."""
        f = msg.fields
        name = msg.name
        if name in _POSE_MESSAGES:
            self._last_raw[name] = msg  # replayed once the fleet clock exists
        if name == "HEARTBEAT":
            self._mode = int(f["custom_mode"])
            self._armed = bool(int(f["base_mode"]) & _FLAG_ARMED)
        elif name == "SYSTEM_TIME":
            self._last_system_time = (int(f["time_unix_usec"]), int(f["time_boot_ms"]))
            clock = self.fleet_clock
            if clock is not None:
                jumps = clock.jumps
                clock.on_system_time(*self._last_system_time)
                if clock.jumps > jumps and clock.last_jump_s is not None:
                    follows = "fleet time follows it" if isinstance(clock, FleetClock) else (
                        "fleet time stays on this computer's clock")  # fmt: skip
                    _LOG.warning("sysid %d: the autopilot's Unix time (SYSTEM_TIME) jumped "
                                 "%+.1f s against its boot time; %s", self.sysid,
                                 clock.last_jump_s, follows)  # fmt: skip
        elif name == "GPS_GLOBAL_ORIGIN":
            if f["latitude"] == 0 and f["longitude"] == 0:
                return  # not set yet
            pose.local_origin_ned_m = geodetic_to_ned(
                f["latitude"] * 1e-7, f["longitude"] * 1e-7, f["altitude"] * 1e-3, origin
            )
        elif name == "ATTITUDE":
            t = self._fleet_t(f["time_boot_ms"])
            if t is not None:
                pose.attitude_rad = np.array([f["roll"], f["pitch"], f["yaw"]], dtype=np.float64)
                pose.attitude_t_s = t
        elif name == "LOCAL_POSITION_NED":
            t = self._fleet_t(f["time_boot_ms"])
            pose.velocity_ned_mps = np.array([f["vx"], f["vy"], f["vz"]], dtype=np.float64)
            if t is not None and pose.local_origin_ned_m is not None:
                local = np.array([f["x"], f["y"], f["z"]], dtype=np.float64)
                pose.position_ned_m = pose.local_origin_ned_m + local
                pose.position_t_s = t
        elif name == "GLOBAL_POSITION_INT":
            if f["lat"] == 0 and f["lon"] == 0:
                return  # no position fix yet (ArduPilot and PX4 send zeros until then)
            pose.relative_height_m = f["relative_alt"] * 1e-3
            pose.home_ned_m = geodetic_to_ned(
                f["lat"] * 1e-7, f["lon"] * 1e-7, (f["alt"] - f["relative_alt"]) * 1e-3, origin
            )
            t = self._fleet_t(f["time_boot_ms"])
            if t is not None and pose.local_origin_ned_m is None:
                pose.position_ned_m = geodetic_to_ned(
                    f["lat"] * 1e-7, f["lon"] * 1e-7, f["alt"] * 1e-3, origin
                )
                pose.velocity_ned_mps = (
                    np.array([f["vx"], f["vy"], f["vz"]], dtype=np.float64) * 0.01
                )
                pose.position_t_s = t
        elif name == "STATUSTEXT":
            text = f["text"]
            if isinstance(text, bytes):
                text = text.decode("utf-8", "replace")
            text = str(text).rstrip("\x00")
            now = self._clock()
            # An autopilot repeats its pre-arm failures at every arming attempt: once per 10 s.
            if now - self._statustext_seen.get(text, -math.inf) >= 10.0:
                _LOG.info("sysid %d autopilot: %s", self.sysid, text)
                self._statustext_seen[text] = now

    def _fleet_t(self, time_boot_ms: int) -> float | None:
        if self.fleet_clock is None:
            return None
        return self.fleet_clock.fleet_time_of_boot_ms(int(time_boot_ms))

    def _identify(self) -> None:
        if self.stack is not None:
            return
        stack = self.link.identify()
        if stack is None:
            return
        self.stack = stack
        _LOG.info("sysid %d: autopilot is %s", self.sysid, stack.value)
        self._resolve_auto(stack)
        epoch = self.options.epoch
        host = self.clock_source == "host"
        clock: FleetClock | HostClock
        if isinstance(epoch, float | int):
            clock = (
                HostClock(float(epoch), speedup=self.options.speedup)
                if host
                else FleetClock(float(epoch))
            )
        elif epoch == "scenario" or (stack is Stack.HULLWATCH and not host):
            e = self.scenario.epoch_unix_s
            clock = HostClock(e, speedup=self.options.speedup) if host else FleetClock(e)
        else:
            heard = self._clock_epoch_heard
            clock = HostClock(heard, speedup=self.options.speedup) if host else FleetClock(heard)
            self._auto_epoch = True
            self._epoch_listen_until_s = self._clock() + _EPOCH_LISTEN_S
        self.fleet_clock = clock
        if self._last_system_time is not None:
            clock.on_system_time(*self._last_system_time)
        self._on_telemetry([self._last_raw[n] for n in _POSE_MESSAGES if n in self._last_raw])
        if not self._streams_requested:
            rates = dict(_STREAM_RATES_HZ)
            if stack is not Stack.HULLWATCH:
                # A real autopilot's 10 Hz stream is not aligned with our steps: at 10 Hz a
                # jittered sample near a half-step boundary skips a step (seen against a PX4-like
                # autopilot). Twice the step rate gives every step a fresh pose.
                for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                    rates[name] = 2.0 / self.params.dt_s
                rates.update(_AUTOPILOT_RATES_HZ)
            self.link.request_streams(rates)
            self._streams_requested = True

    def _resolve_auto(self, stack: Stack) -> None:
        """Resolve the "auto" profile, clock and target model for the identified stack."""
        opts = self.options
        hullwatch = stack is Stack.HULLWATCH
        if opts.profile == "auto":
            unicycle = hullwatch and self.link.identity.vehicle_type == _MAV_TYPE_FIXED_WING
            self.profile = "rates" if unicycle else "velocity"
        if opts.lockstep:
            self.clock_source = "lockstep"
        elif opts.clock == "auto":
            self.clock_source = "autopilot" if hullwatch else "host"
        else:
            self.clock_source = opts.clock
        if (
            opts.target_model == "auto"
            and not hullwatch
            and self._last_k is None
            and self.scenario.filter.target_model != "surface"
        ):
            self._configure(_with_target_model(self.scenario, "surface"))
        _LOG.info("sysid %d: profile %s, clock %s%s, target model %s", self.sysid, self.profile,
                  self.clock_source,
                  f" x{opts.speedup:g}" if self.clock_source == "host" else "",
                  self.scenario.filter.target_model)  # fmt: skip
