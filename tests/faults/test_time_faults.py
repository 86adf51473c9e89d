"""Time faults against real companion processes: an autopilot whose Unix time (SYSTEM_TIME)
jumps ±10 s, and two autopilots whose Unix clocks are 300 ms apart.

The autopilots are the ArduPilot-like double (real MAVLink 2 over UDP) with a Unix offset set
while it runs. On ``--clock host`` (the default on ArduPilot) fleet time is this computer's
clock: a jump is counted and logged once and k goes on as before. On ``--clock autopilot`` the
companion follows SYSTEM_TIME (docs/design.md §2): the jump moves its k, is counted and logged
once, and no step ever fuses a message of another k.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
from process_kit import Fleet, StatusWatcher, record_count, records, wait_for, wait_growth

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from autopilot_double import AutopilotDouble

pytestmark = [pytest.mark.faults, pytest.mark.timeout(90)]

WALL_S = 30.0
OFFSET_S = 0.3  # autopilot 2's Unix clock ahead of autopilot 1's
JUMP_LINE = "SYSTEM_TIME) jumped"


def _clock(watcher: StatusWatcher, sysid: int) -> dict[str, Any]:
    clock = watcher.latest(sysid).get("clock")
    return clock if isinstance(clock, dict) else {}


@contextmanager
def _two_companions(
    tmp_path: Path, extra: list[str]
) -> Iterator[tuple[Fleet, StatusWatcher, dict[int, AutopilotDouble]]]:
    fleet = Fleet.allocate(tmp_path, 2)
    watcher = StatusWatcher(fleet, hub=True)
    with ExitStack() as stack:
        doubles = {
            1: stack.enter_context(AutopilotDouble(fleet.companion_base, 1)),
            2: stack.enter_context(
                AutopilotDouble(
                    fleet.companion_base + 1, 2, lat_deg=59.0001, unix_offset_s=OFFSET_S
                )
            ),
        }
        try:
            for s in (1, 2):
                fleet.start_companion(s, extra)
            yield fleet, watcher, doubles
        except BaseException:
            print(fleet.logs())
            raise
        finally:
            fleet.stop_all()
            watcher.close()


def _fuses_peer(path: Path) -> bool:
    return [len(r["fused"]) for r in records(path)[-1:]] == [2]


def _check_records(path: Path) -> list[dict[str, Any]]:
    """Every step fused messages of its own k only, and k never went back."""
    recs = records(path)
    assert recs, path
    for r in recs:
        ks = {e["k"] for e in r["fused"]}
        assert ks == {r["k"]}, (path.name, r["k"], sorted(ks))
    steps = [r["k"] for r in recs]
    assert steps == sorted(set(steps)), path.name
    return recs


@pytest.mark.parametrize("jump_s", [10.0, -10.0])
def test_a_system_time_jump_on_the_host_clock_is_counted_and_logged_once(
    tmp_path: Path, jump_s: float
) -> None:
    with _two_companions(tmp_path, []) as (fleet, watcher, doubles):
        files = {s: fleet.directory / f"companion-{s}.jsonl" for s in (1, 2)}
        wait_for(lambda: all(_clock(watcher, s).get("source") == "host" for s in (1, 2)),
                 WALL_S, "both on the host clock")  # fmt: skip
        wait_for(lambda: _fuses_peer(files[1]) and _fuses_peer(files[2]), WALL_S, "fusing")

        doubles[1].unix_offset_s = jump_s
        wait_for(lambda: _clock(watcher, 1).get("jumps") == 1, WALL_S, "the jump counted")
        # A second of telemetry (10 SYSTEM_TIMEs) later it is still one jump, logged once; the
        # other companion, on a clock 300 ms off but steady, counted none (the control).
        wait_growth({s: record_count(files[s]) for s in (1, 2)}, 20, WALL_S, "20 more steps")
        assert _clock(watcher, 1)["jumps"] == 1 and _clock(watcher, 2)["jumps"] == 0
        lines = [x for x in fleet.companions[1].output().splitlines() if JUMP_LINE in x]
        assert len(lines) == 1, fleet.companions[1].output()
        assert f"{jump_s:+.1f} s" in lines[0] and "this computer's clock" in lines[0], lines[0]
        assert JUMP_LINE not in fleet.companions[2].output()
        wait_for(lambda: _fuses_peer(files[1]) and _fuses_peer(files[2]), WALL_S, "fusing on")

        for s in (1, 2):
            assert fleet.companions[s].stop(10) == 0
            recs = _check_records(files[s])
            gaps = [b["k"] - a["k"] for a, b in itertools.pairwise(recs)]
            assert max(gaps) <= 5, (s, max(gaps))  # k did not follow the jump


def test_autopilot_clocks_300_ms_apart_and_a_jump_followed_on_the_autopilot_clock(
    tmp_path: Path,
) -> None:
    epoch = float(int(time.time()) - 100)
    extra = ["--clock", "autopilot", "--epoch", repr(epoch)]
    with _two_companions(tmp_path, extra) as (fleet, watcher, doubles):
        files = {s: fleet.directory / f"companion-{s}.jsonl" for s in (1, 2)}

        def offsets() -> dict[str, float]:
            return dict(_clock(watcher, 1).get("peer_step_offset") or {})

        wait_for(lambda: "2" in offsets(), WALL_S, "companion 1's offset to 2")
        wait_growth({s: record_count(files[s]) for s in (1, 2)}, 30, WALL_S, "30 steps each")
        # 300 ms apart is 3 steps: companion 1 still fuses 2's message of the same k (it came
        # first); companion 2 runs ahead and fuses what has come by its deadline.
        assert offsets()["2"] == pytest.approx(3.0, abs=1.0), offsets()
        before = _check_records(files[1])
        assert sum(len(r["fused"]) == 2 for r in before[-20:]) >= 10, [
            len(r["fused"]) for r in before[-20:]
        ]
        last_k = before[-1]["k"]

        doubles[1].unix_offset_s = 10.0
        wait_for(lambda: _clock(watcher, 1).get("jumps") == 1, WALL_S, "the jump counted")
        wait_growth({s: record_count(files[s]) for s in (1, 2)}, 20, WALL_S, "20 more steps")
        assert _clock(watcher, 1)["jumps"] == 1 and _clock(watcher, 2)["jumps"] == 0
        lines = [x for x in fleet.companions[1].output().splitlines() if JUMP_LINE in x]
        assert len(lines) == 1 and "+10.0 s" in lines[0] and "follows it" in lines[0], lines

        for s in (1, 2):
            assert fleet.companions[s].stop(10) == 0
        after = [r for r in _check_records(files[1]) if r["k"] >= last_k]
        gaps = [b["k"] - a["k"] for a, b in itertools.pairwise(after)]
        assert max(gaps) == pytest.approx(100, abs=5), gaps  # k followed the 10 s jump
        jumped = after[gaps.index(max(gaps)) + 1 :]
        # 97 steps ahead of its peer: beyond the window, so it fuses only its own message.
        assert jumped and all(len(r["fused"]) == 1 for r in jumped), [r["fused"] for r in jumped]
        _check_records(files[2])
