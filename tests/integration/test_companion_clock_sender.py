"""Lockstep is paced by the simulator only (docs/design.md §2): a STEP on ``…/clock`` from any other
sender — the companion's own sysid, a peer's, a stray process's — is dropped and counted
(``clock_sender``), so the companion's k never jumps to it, while the real simulator's STEPs keep
it stepping (the control). Without the check one forged STEP k = 10⁷ is obeyed within a second:
the companion steps to 10⁷ and ignores the simulator from then on."""

from __future__ import annotations

from pathlib import Path

import pytest
from companion_testkit import Fleet, StatusWatcher, wait_for

from estimator.wire import ClockKind, ClockMessage, encode, key_clock

pytestmark = pytest.mark.timeout(120)

FLEET_NAME = "default"
FORGED_K = 10_000_000
FORGERS = (1, 2, 65535)  # the companion itself, a peer, any other sysid


def test_a_step_from_another_sender_is_not_obeyed(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path, 1)
    watcher: StatusWatcher | None = None
    try:
        fleet.start_companion(1, ["--lockstep"])
        fleet.start_sim(["--lockstep"])
        watcher = StatusWatcher(fleet, fleet_name=FLEET_NAME)
        status = watcher.latest

        def k_now() -> int:
            k = status().get("k")
            return k if isinstance(k, int) else -1

        def dropped(key: str) -> int:
            counters = status().get("dropped")
            return int(counters.get(key, 0)) if isinstance(counters, dict) else 0

        wait_for(lambda: k_now() >= 10, 60, "the companion stepping on the simulator's STEPs")
        assert dropped("clock_sender") == 0
        clock = watcher.bus.publisher(key_clock(FLEET_NAME), drop_if_congested=False)

        def forge(sender: int) -> None:
            """Publish STEP FORGED_K from ``sender`` until the companion has handled it."""
            step = ClockMessage(kind=ClockKind.STEP, sender=sender, k=FORGED_K, t_s=FORGED_K * 0.1)
            payload, before = encode(step, FLEET_NAME), dropped("clock_sender")

            def handled() -> bool:
                clock.put(payload)  # again until it is seen: routes may still be spreading
                return dropped("clock_sender") > before or k_now() >= FORGED_K

            wait_for(handled, 30, f"the STEP forged by sender {sender} to be handled")

        for sender in FORGERS:
            forge(sender)
            assert k_now() < FORGED_K, (sender, status(), fleet.logs())
        # Control: the simulator's STEPs are still obeyed, step after step.
        k_after = k_now()
        wait_for(lambda: k_now() >= k_after + 20, 30, "20 more steps of the simulator")
        ks = [body["k"] for _t, body in watcher.history() if isinstance(body.get("k"), int)]
        assert max(ks) < FORGED_K, max(ks)
        assert dropped("clock_sender") >= len(FORGERS)
        assert dropped("invalid") >= dropped("clock_sender")
        assert fleet.sim is not None and fleet.sim.alive(), fleet.logs()
        # Every step was acknowledged: the companion never ran off on the forged k.
        assert "went ahead without" not in fleet.sim.output(), fleet.sim.output()[-2000:]
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()
