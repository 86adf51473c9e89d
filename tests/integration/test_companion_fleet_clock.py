"""One fleet clock on real autopilots: companions step on this computer's clock (``--clock host``,
the default on ArduPilot and PX4), measure their autopilot's clock against it and the peers' step
offsets, and past one step print ONE warning line with the figure and the remedy (status carries
the figures). Against the ArduPilot-like double, whose boot clock can run slow or fast."""

from __future__ import annotations

import contextlib
import re
import time
from pathlib import Path

import pytest
from autopilot_double import AutopilotDouble
from companion_testkit import Fleet, StatusWatcher, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

SPAN_S = 4.0  # wall seconds of telemetry before judging


def _clock(watcher: StatusWatcher, sysid: int = 1) -> dict[str, object]:
    body = watcher.latest(sysid)
    clock = body.get("clock")
    return clock if isinstance(clock, dict) else {}


@pytest.mark.parametrize(
    ("rate", "words"),
    [(0.8, "behind the fleet clock"), (1.25, "ahead of the fleet clock"), (1.0, None)],
)
def test_an_autopilot_clock_off_the_fleet_clock_is_warned_once(
    tmp_path: Path, rate: float, words: str | None
) -> None:
    fleet = Fleet.allocate(tmp_path, 1)
    watcher = StatusWatcher(fleet, hub=True)
    try:
        with AutopilotDouble(fleet.companion_base, 1, clock_rate=rate):
            companion = fleet.start_companion(1)
            wait_for(lambda: _clock(watcher).get("source") == "host", 20, "the host clock")
            started = time.monotonic()
            wait_for(lambda: _clock(watcher).get("autopilot_rate") is not None, 10, "a rate")
            wait_for(lambda: time.monotonic() - started > SPAN_S, SPAN_S + 1, "the span")
            clock = _clock(watcher)
            assert clock["autopilot_rate"] == pytest.approx(rate, abs=0.03), clock
            lag = float(clock["autopilot_lag_s"])  # type: ignore[arg-type]
            log = companion.output()
            if words is None:  # the control: the same measurement, nothing to warn about
                assert abs(lag) < 0.1, clock
                assert "fleet clock" not in log, log
            else:
                assert abs(lag) > 0.1 and (lag > 0) == (rate < 1), clock
                warnings = [x for x in log.splitlines() if "autopilot clock" in x]
                assert len(warnings) == 1, log
                assert words in warnings[0], warnings[0]
                figure = re.search(r"runs at ([\d.]+)x fleet time", warnings[0])
                assert figure and float(figure.group(1)) == pytest.approx(rate, abs=0.03)
                remedy = "lower --speedup" if rate < 1 else "--speedup 1.2"
                assert remedy in warnings[0], warnings[0]
    finally:
        fleet.stop_all()
        watcher.close()


@pytest.mark.parametrize("epoch_gap_s", [2.0, 0.0])
def test_companions_on_different_clocks_warn_about_each_other(
    tmp_path: Path, epoch_gap_s: float
) -> None:
    """Two companions whose epochs differ by 2 s step 20 steps apart: each says so once, with
    the figure; on one epoch (the control) their offsets stay within a step and nobody warns."""
    fleet = Fleet.allocate(tmp_path, 2)
    watcher = StatusWatcher(fleet, hub=True)
    epoch = float(int(time.time()) - 100)
    try:
        with (
            AutopilotDouble(fleet.companion_base, 1),
            AutopilotDouble(fleet.companion_base + 1, 2, lat_deg=59.0001),
        ):
            one = fleet.start_companion(1, ["--epoch", repr(epoch)])
            two = fleet.start_companion(2, ["--epoch", repr(epoch + epoch_gap_s)])

            def offsets_known() -> bool:
                return all(
                    str(peer) in (_clock(watcher, s).get("peer_step_offset") or {})  # type: ignore[operator]
                    for s, peer in ((1, 2), (2, 1))
                )

            wait_for(offsets_known, 30, "both companions' peer offsets")

            def measured() -> dict[int, float]:
                return {
                    s: float(_clock(watcher, s)["peer_step_offset"][str(peer)])  # type: ignore[index]
                    for s, peer in ((1, 2), (2, 1))
                }

            # The averages settle within a few status periods (a deadline, not a fixed wait).
            want = {1: -float(epoch_gap_s) * 10, 2: float(epoch_gap_s) * 10}
            with contextlib.suppress(AssertionError):
                wait_for(lambda: all(abs(measured()[s] - want[s]) < 1.0 for s in (1, 2)), 15,
                         "settled offsets")  # fmt: skip
            seen = measured()
            if epoch_gap_s:
                assert seen[1] == pytest.approx(-20.0, abs=2.0), seen  # 2 is 20 steps behind
                assert seen[2] == pytest.approx(20.0, abs=2.0), seen
                for proc, peer, side in ((one, 2, "behind"), (two, 1, "ahead of")):
                    lines = [x for x in proc.output().splitlines() if "fleet clocks disagree" in x]
                    assert len(lines) == 1, proc.output()
                    # The figure is one message's offset: a message late on a busy machine
                    # reads a step more (21 steps, 2.1 s, seen under load).
                    found = re.search(rf"sysid {peer} steps (\d+) steps \(([\d.]+) s\) {side} ours",
                                      lines[0])  # fmt: skip
                    assert found, lines[0]
                    steps, seconds = int(found[1]), float(found[2])
                    assert abs(steps - 20) <= 2 and abs(seconds - 2.0) <= 0.2, lines[0]
            else:
                assert all(abs(v) < 1.5 for v in seen.values()), seen
                assert "fleet clocks disagree" not in one.output() + two.output()
    finally:
        fleet.stop_all()
        watcher.close()
