"""Lockstep with the companions: wait for them before step 0, hold while none is live, and wait
for every live companion's ACK of STEP k and the setpoint it names.

:class:`Lockstep` reads the shared :class:`~vehicle_sim.sim_state.SimState` (Zenoh side,
vehicles' received setpoint sequences, the pump count) and keeps its own flag of whether a step
was ever acknowledged. While it waits it calls the step loop's ``pump`` (read every socket once,
handle what arrived), so commands and setpoints are served during the wait. Waits are bounded in
wall time by the options; what goes ahead without a companion is counted
(``lockstep_timeouts``, ``lockstep_setpoints_lost``, ``lockstep_holds``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from vehicle_sim.sim_state import SimState

__all__ = ["Lockstep"]

logger = logging.getLogger("vehicle_sim.runtime")  # the simulator's one log name (CLI quiets it)

_LOCKSTEP_SETTLE_S = 0.5  # wall s between "every companion is live" and step 0


class Lockstep:
    """The simulator's side of the lockstep handshake (``--lockstep``).

    Parameters
    ----------
    sim : SimState
        Its ``zenoh`` must be set.
    pump : callable
        ``pump(timeout_s)``: wait up to timeout_s for input, then handle it.
    """

    def __init__(self, sim: SimState, pump: Callable[[float], None]) -> None:
        self._sim = sim
        self._pump = pump
        self.stepped_with_companions = False  # some step was acknowledged

    def wait_companions(self) -> None:
        assert self._sim.zenoh is not None
        deadline = self._sim.clock() + self._sim.options.lockstep_wait_s
        expected = set(self._sim.config.sysids)
        while not self._sim.stop_event.is_set() and self._sim.clock() < deadline:
            if expected <= self._sim.zenoh.live_sysids():
                self._sim.zenoh.await_companions(expected)
                self._settle()
                return
            self._pump(0.02)
        live = self._sim.zenoh.live_sysids() & expected
        self._sim.zenoh.await_companions(live)
        logger.warning("lockstep: starting with companions %s of %s", sorted(live),
                       sorted(expected))  # fmt: skip

    def _settle(self) -> None:
        """Let Zenoh declarations spread before step 0.

        A companion's token can reach us before its peers have learnt of its subscribers; a
        step-0 message published then is routed to nobody, and lockstep would wait for it until
        a timeout (seen on a slow machine).
        """
        until = self._sim.clock() + _LOCKSTEP_SETTLE_S
        while not self._sim.stop_event.is_set() and self._sim.clock() < until:
            self._pump(min(0.02, max(0.0, until - self._sim.clock())))

    def _hold_while_alone(self, k: int, t_s: float) -> None:
        """Lockstep with every companion gone (all crashed, or their router restarting): hold
        at step k until one is live again, then publish STEP k anew (the first went to nobody).
        Stepping on alone would run the world unpaced with no one flying the vehicles."""
        assert self._sim.zenoh is not None
        expected = set(self._sim.config.sysids)
        if self._sim.zenoh.live_sysids() & expected:
            return
        self._sim.count("lockstep_holds")
        logger.warning("lockstep: no companion is live; holding at step %d until one is", k)
        while not self._sim.stop_event.is_set() and not self._sim.zenoh.live_sysids() & expected:
            self._pump(0.05)
        if self._sim.stop_event.is_set():
            return
        self._settle()
        live = self._sim.zenoh.live_sysids() & expected
        self._sim.zenoh.await_companions(live)
        logger.warning("lockstep: companions %s are back; step %d again", sorted(live), k)
        self._sim.zenoh.publish_step(k=k, t_s=t_s)

    def wait_acks(self, k: int, t_s: float) -> None:
        assert self._sim.zenoh is not None
        if self.stepped_with_companions:
            self._hold_while_alone(k, t_s)
        deadline = self._sim.clock() + self._sim.options.lockstep_step_timeout_s
        # sysid → (wall s, polls) when its ACK was first seen without its setpoint: the setpoint
        # is lost once the wait is over and the socket was read since (a descheduled loop
        # must not take a datagram waiting in the socket for a lost one).
        acked_at: dict[int, tuple[float, int]] = {}
        lost: set[int] = set()
        while not self._sim.stop_event.is_set():
            live = self._sim.zenoh.awaited_sysids() & set(self._sim.config.sysids)
            acks = self._sim.zenoh.acks(k)
            now = self._sim.clock()
            missing = []
            for s in live:
                if s not in acks:
                    missing.append(s)
                elif acks[s] % 256 not in self._sim.vehicles[s - 1].setpoint_seqs:
                    since, polls = acked_at.setdefault(s, (now, self._sim.polls))
                    waited = now - since > self._sim.options.lockstep_setpoint_wait_s
                    if not waited or self._sim.polls - polls < 2:
                        missing.append(s)
                    elif s not in lost:
                        lost.add(s)
                        self._sim.count("lockstep_setpoints_lost")  # the held setpoint stays
            if not missing:
                self.stepped_with_companions = self.stepped_with_companions or bool(live)
                self._sim.zenoh.forget_acks_before(k + 1)
                return
            if self._sim.clock() >= deadline:
                self._sim.count("lockstep_timeouts")
                logger.warning("lockstep: step %d went ahead without %s", k, missing)
                self._sim.zenoh.forget_acks_before(k + 1)
                return
            self._pump(0.005)
