"""A seeded, connected random geometric graph (pure): the communication graph of a fleet whose
links reach a fixed distance, for experiments with many trackers.

N points are drawn uniformly in the unit square from ``numpy.random.default_rng(seed)``; two
trackers are neighbours when their points are at most ``radius`` apart (a fraction of the
square's side). Draws that give a disconnected graph are discarded and the next draw of the same
generator is taken, so a (N, radius, seed) always names the same connected graph; the DEKF's
consensus (Metropolis weights) needs a connected graph to reach every tracker.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from estimator.core.types import BoolArray

__all__ = ["MAX_DRAWS", "is_connected", "random_geometric_adjacency"]

#: Draws tried before giving up (the radius is then too small for N).
MAX_DRAWS: Final = 1000


def is_connected(adj: BoolArray) -> bool:
    """Whether the undirected graph of the boolean adjacency ``adj`` (n, n) is connected."""
    n = adj.shape[0]
    if n <= 1:
        return True
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        reached = adj[frontier].any(axis=0) & ~seen
        seen |= reached
        frontier = reached
    return bool(seen.all())


def random_geometric_adjacency(n: int, radius: float, seed: int) -> BoolArray:
    """Symmetric boolean adjacency (n, n), no self loops, of the first connected draw.

    Raises ValueError (one line) when no draw of :data:`MAX_DRAWS` is connected.
    """
    if n < 1:
        raise ValueError(f"a graph needs at least one tracker, got {n}")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"graph.radius must be > 0, got {radius}")
    rng = np.random.default_rng(seed)
    for _ in range(MAX_DRAWS):
        points = rng.uniform(0.0, 1.0, size=(n, 2))
        gap = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
        adj: BoolArray = np.asarray(gap <= radius, dtype=np.bool_)
        np.fill_diagonal(adj, False)
        if is_connected(adj):
            return adj
    raise ValueError(
        f"graph.radius {radius:g} gives no connected graph of {n} trackers in {MAX_DRAWS} "
        "draws; use a larger radius"
    )
