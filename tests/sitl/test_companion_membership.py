"""End to end: in a lockstep run one companion is killed at t ≈ 100 s; the
other two see its liveliness token go, re-slot to π/2 apart and keep tracking; a restarted
companion rejoins — estimates from a neighbour, γ from the neighbours' mean — and the three
re-slot to 2π/3."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import Fleet, read_jsonl, wait_for

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(220)]


def _last_k(path: Path) -> int:
    """k of the last complete record line (reads only the file's tail)."""
    try:
        with path.open("rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 65536))
            lines = f.read().split(b"\n")
    except OSError:
        return -1
    for line in reversed(lines[1:-1] if len(lines) > 2 else lines[:-1]):
        try:
            return int(json.loads(line)["k"])
        except ValueError:
            continue
    return -1


@pytest.fixture(scope="module")
def membership_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Fleet, Path]]:
    fleet = Fleet.allocate(tmp_path_factory.mktemp("membership"), 3)
    rejoin_dir = fleet.directory / "rejoin"
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--lockstep", "--autostart"])
        fleet.start_sim(
            ["--lockstep", "--start", "airborne", "--case", "spread", "--duration", "300",
             "--lockstep-timeout", "3"]
        )  # fmt: skip
        d = fleet.directory
        wait_for(lambda: _last_k(d / "companion-3.jsonl") >= 1000, 90, "t = 100 s")
        victim = fleet.companions.pop(3)
        victim.kill()
        fleet.stopped.append(victim)
        wait_for(lambda: _last_k(d / "companion-1.jsonl") >= 1450, 90, "t = 145 s")
        fleet.start_companion(3, ["--lockstep", "--autostart", "--record", str(rejoin_dir)],
                              tag="-rejoin")  # fmt: skip
        # A busy machine can take tens of seconds to start a Python process: the run must not
        # end before the rejoining companion has stepped.
        wait_for(lambda: _last_k(rejoin_dir / "companion-3.jsonl") >= 0 or fleet.sim_done(), 120,
                 "the restarted companion's first record")  # fmt: skip
        assert not fleet.sim_done() or _last_k(rejoin_dir / "companion-3.jsonl") >= 0, (
            "the run ended before the restarted companion started: " + fleet.logs()[-3000:]
        )
        wait_for(fleet.sim_done, 120, "the run to finish")
        for proc in fleet.companions.values():
            assert proc.stop(10) == 0, fleet.logs()
        yield fleet, rejoin_dir
    finally:
        fleet.stop_all()


def test_survivors_reslot_and_keep_tracking(membership_run: tuple[Fleet, Path]) -> None:
    fleet, _ = membership_run
    truth = {round(r["t_s"] * 10): r for r in read_jsonl(fleet.directory / "truth.jsonl")}
    recs = {s: {r["k"]: r for r in read_jsonl(fleet.directory / f"companion-{s}.jsonl")}
            for s in (1, 2)}  # fmt: skip
    # Within a second of fleet time (lockstep: the token vanishes in milliseconds); a SIGKILL
    # loses up to 10 unflushed record lines of the victim.
    killed_k = max(r["k"] for r in read_jsonl(fleet.directory / "companion-3.jsonl"))
    assert killed_k >= 1000
    for s in (1, 2):
        after = [k for k in sorted(recs[s]) if recs[s][k]["live"] == [1, 2]]
        assert after and after[0] <= killed_k + 10 + 10, (killed_k, after[:3])
    window = [k for k in range(killed_k + 150, 1400) if k in recs[1] and k in recs[2]]
    assert len(window) > 150
    for k in window:
        a, b = recs[1][k], recs[2][k]
        assert a["slot_rad"] == 0.0 and b["slot_rad"] == pytest.approx(-math.pi / 2)
        assert a["neighbours"] == [2] and b["neighbours"] == [1]
    phase = [abs(math.remainder(recs[1][k]["gamma_rad"] - recs[2][k]["gamma_rad"], 2 * math.pi))
             for k in window]  # fmt: skip
    assert math.degrees(float(np.mean(phase))) <= 10.0
    inside = []
    for s in (1, 2):
        for k in window:
            r = recs[s][k]
            targets = np.array([t["position_ned_m"] for t in truth[k]["targets"]])
            d = np.hypot(*(targets[:, :2] - np.asarray(r["centre_ned_m"])[:2]).T)
            inside.append(bool(np.all(d <= r["radius_m"])))
    assert np.mean(inside) >= 0.95


def test_restarted_companion_rejoins(membership_run: tuple[Fleet, Path]) -> None:
    fleet, rejoin_dir = membership_run
    rejoined = read_jsonl(rejoin_dir / "companion-3.jsonl")
    assert rejoined and rejoined[0]["k"] >= 1450
    assert "joined at k=" in fleet.companions[3].output()
    # The simulator never had to go ahead without the rejoining companion.
    assert "went ahead without" not in fleet.sim.output(), fleet.sim.output()[-1500:]
    # By its second step (the first one's peer messages predate its subscriptions): γ from
    # the neighbours' mean, not γ(0) = 4.0 of a fresh start.
    first = rejoined[1]
    assert first["gamma_rad"] != 4.0
    truth = {round(r["t_s"] * 10): r for r in read_jsonl(fleet.directory / "truth.jsonl")}
    targets = np.array([t["position_ned_m"] for t in truth[first["k"]]["targets"]])
    estimates = np.array([e["position_ned_m"] for e in first["estimates"]])
    # Taken from a neighbour, not restarted from the prior: already within tens of metres.
    assert np.max(np.linalg.norm(estimates - targets, axis=-1)) < 30.0
    last = rejoined[-1]
    assert last["live"] == [1, 2, 3] and last["slot_rad"] == pytest.approx(-4 * math.pi / 3)
    one = {r["k"]: r for r in read_jsonl(fleet.directory / "companion-1.jsonl")}
    assert one[last["k"]]["live"] == [1, 2, 3] and one[last["k"]]["neighbours"] == [2, 3]
    assert len(one[last["k"]]["fused"]) == 3
