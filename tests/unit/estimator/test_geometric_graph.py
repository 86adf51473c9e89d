"""The random geometric communication graph: seeded, connected, symmetric, degrees as drawn."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from estimator.core.geometric_graph import is_connected, random_geometric_adjacency
from estimator.core.scenario import GraphConfig, Scenario, ScenarioError, adjacency


@settings(max_examples=30, deadline=None)
@example(n=12, radius=0.25, seed=296)  # no connected draw in 1000: the error
@given(
    n=st.integers(1, 60),
    radius=st.floats(0.25, 1.5),
    seed=st.integers(0, 2**31),
)
def test_connected_symmetric_no_self_loops_and_seeded(n: int, radius: float, seed: int) -> None:
    try:
        adj = random_geometric_adjacency(n, radius, seed)
    except ValueError as exc:
        # A small radius may have no connected draw at all (12 trackers at 0.25, seed 296):
        # the one-line error then; from 0.5 up a connected draw always comes early.
        assert radius < 0.5, (n, radius, seed)
        assert str(exc).startswith(f"graph.radius {radius:g} gives no connected graph"), exc
        return
    assert adj.shape == (n, n) and adj.dtype == np.bool_
    assert np.array_equal(adj, adj.T)
    assert not adj.diagonal().any()
    assert is_connected(adj)
    assert np.array_equal(adj, random_geometric_adjacency(n, radius, seed))


def test_another_seed_another_graph() -> None:
    a = random_geometric_adjacency(30, 0.35, 0)
    b = random_geometric_adjacency(30, 0.35, 1)
    assert not np.array_equal(a, b)


def test_degrees_follow_the_radius() -> None:
    n = 100
    assert (random_geometric_adjacency(n, math.sqrt(2.0), 3).sum(axis=1) == n - 1).all()
    degree = random_geometric_adjacency(n, 0.2, 3).sum(axis=1)
    # Uniform points: about π r² (n − 1) neighbours inside the square, fewer near its edges.
    expected = math.pi * 0.2**2 * (n - 1)
    assert 0.6 * expected < degree.mean() < 1.05 * expected
    assert degree.min() >= 1  # connected


def test_is_connected_sees_two_components() -> None:
    adj = np.zeros((4, 4), dtype=bool)
    adj[0, 1] = adj[1, 0] = adj[2, 3] = adj[3, 2] = True
    assert not is_connected(adj)
    adj[1, 2] = adj[2, 1] = True
    assert is_connected(adj)


def test_scenario_graph_geometric() -> None:
    sc = Scenario(trackers=40, graph=GraphConfig(kind="geometric", radius=0.3, seed=7))
    assert np.array_equal(adjacency(sc.graph, 40), random_geometric_adjacency(40, 0.3, 7))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"radius": 0.0}, "graph.radius must be in"),
        ({"radius": 2.0}, "graph.radius must be in"),
        ({"seed": -1}, "graph.seed must be"),
    ],
)
def test_bad_geometric_fields(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        GraphConfig(kind="geometric", **kwargs)  # type: ignore[arg-type]


def test_a_radius_too_small_to_connect_is_one_line() -> None:
    with pytest.raises(ScenarioError, match="no connected graph of 50 trackers"):
        Scenario(trackers=50, graph=GraphConfig(kind="geometric", radius=0.01))
