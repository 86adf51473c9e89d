"""The big-fleet example scenario parses, and a companion on a sparse graph hears only its
neighbours; the companion links of a fleet of more than ten skip the GCS port."""

from __future__ import annotations

from pathlib import Path

import pytest

from estimator.companion.membership import Membership
from estimator.core.link_ports import companion_link_port
from estimator.core.scenario import GraphConfig, Scenario, adjacency, load_scenario

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "fleet-20x10.toml"


def test_fleet_20x10_example_parses() -> None:
    sc = load_scenario(EXAMPLE)
    assert sc.trackers == 20
    assert len(sc.vessels) == 10 and len(sc.filter.prior_mean_ned) == 10
    assert sc.graph.kind == "ring"
    assert (adjacency(sc.graph, sc.trackers).sum(axis=1) == 2).all()  # 2 neighbours each


def _member(scenario: Scenario, sysid: int) -> Membership:
    m = Membership.__new__(Membership)
    m.scenario = scenario
    m.sysid = sysid
    return m


def test_sparse_graph_neighbours_are_the_graph_row_whoever_is_live() -> None:
    sc = Scenario(trackers=20, graph=GraphConfig(kind="ring"))
    m = _member(sc, 1)
    assert m.graph_peers() == (2, 20)
    live = tuple(range(1, 23))  # two companions beyond the scenario's trackers joined
    assert m.neighbours(live) == (2, 20)
    assert m.neighbours((1, 2, 3)) == (2,)


def test_complete_graph_hears_everybody() -> None:
    m = _member(Scenario(trackers=4), 2)
    assert m.graph_peers() is None
    assert m.neighbours((1, 2, 3, 4, 5)) == (1, 3, 4, 5)


def test_companion_links_skip_the_gcs_port() -> None:
    ports = [companion_link_port(14540, i) for i in range(20)]
    assert ports[:10] == list(range(14540, 14550))
    assert ports[10:] == list(range(14551, 14561))
    assert 14550 not in ports
    assert companion_link_port(24540, 12, skip=None) == 24552
    with pytest.raises(ValueError):
        companion_link_port(14540, -1)


def test_peer_poses_auto_keeps_small_fleets_and_complete_graphs_on_every_peer() -> None:
    from types import SimpleNamespace

    def poses(trackers: int, kind: str, choice: str) -> tuple[int, ...] | None:
        m = _member(Scenario(trackers=trackers, graph=GraphConfig(kind=kind)), 3)  # type: ignore[arg-type]
        m.options = SimpleNamespace(peer_poses=choice)  # type: ignore[assignment]
        return m.pose_peers()

    assert poses(20, "ring", "auto") == (2, 4)
    assert poses(10, "ring", "auto") is None  # up to 10 trackers: every peer's pose
    assert poses(20, "complete", "auto") is None
    assert poses(20, "ring", "all") is None
    assert poses(6, "ring", "neighbours") == (2, 4)
