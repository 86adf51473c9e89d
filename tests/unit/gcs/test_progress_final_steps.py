"""``up``'s step figures come from each companion's own last line when it has one (the last
status heard lags the end of a run), else from its status."""

from __future__ import annotations

from gcs.progress import CompanionSteps, final_steps

STOP = (
    "hullwatch-companion: stopped at k = 1999; dropped {'stale': 0, 'invalid': 0}; "
    "counters {'fused_partial': 12, 'missed_steps': 3, 'setpoints': 2000, 'steps': 2000}"
)


def test_the_exit_line_wins_over_a_lagging_status() -> None:
    from_status = [CompanionSteps(1, 1940, 2, 10), CompanionSteps(2, 1950, 0, 0)]
    got = final_steps(from_status, {1: "started\nready\n" + STOP + "\n"})
    assert got == [CompanionSteps(1, 2000, 3, 12), CompanionSteps(2, 1950, 0, 0)]


def test_a_log_without_a_usable_exit_line_keeps_the_status() -> None:
    status = [CompanionSteps(1, 1940, 2, 10)]
    for log in ("", "ready\n", "stopped at k = None; dropped {}; counters {}",
                STOP.replace("counters {", "counters {oops")):  # fmt: skip
        assert final_steps(status, {1: log}) == status
    # A companion only the log knows (no status heard) is added.
    assert final_steps([], {3: STOP}) == [CompanionSteps(3, 2000, 3, 12)]
