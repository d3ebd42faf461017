"""The communication graph of the team and the consensus operator ``M = (L + V) kron I_m``.

SCHEME.md, notation: ``W`` is the ``s x s`` adjacency between arms, ``v`` the pinning vector
(``v_i = 1`` when arm ``i`` hears the command centre), ``L = diag(W 1) - W`` the graph Laplacian
(the paper's eq. (8b)-(9), read as in SCHEME.md's first choice) and ``V = diag(v)``.
``L + V`` is nonsingular exactly when every arm is reachable from a pinned arm.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .errors import TopologyError


@dataclass(frozen=True)
class Topology:
    """Adjacency ``W`` (symmetric, zero diagonal, entries >= 0) and pinning vector ``v``."""

    adjacency: np.ndarray
    pinning: np.ndarray

    @property
    def size(self) -> int:
        return int(self.adjacency.shape[0])

    @property
    def laplacian(self) -> np.ndarray:
        """``L = diag(W 1) - W``."""
        W = self.adjacency
        return np.diag(W.sum(axis=1)) - W

    @property
    def consensus(self) -> np.ndarray:
        """``L + V`` (s x s)."""
        return self.laplacian + np.diag(self.pinning)

    def unreachable_arms(self) -> list[int]:
        """Arms (1-based) with no path in the graph to an arm that hears the command centre."""
        s = self.size
        seen = np.zeros(s, dtype=bool)
        queue = deque(int(i) for i in np.flatnonzero(self.pinning > 0))
        seen[list(queue)] = True
        while queue:
            i = queue.popleft()
            for k in np.flatnonzero(self.adjacency[i] > 0):
                if not seen[k]:
                    seen[k] = True
                    queue.append(int(k))
        return [int(i) + 1 for i in np.flatnonzero(~seen)]

    def validate(self) -> None:
        """Raise :class:`TopologyError` when ``L + V`` is singular, naming the arms cut off."""
        cut_off = self.unreachable_arms()
        if cut_off:
            raise TopologyError(
                f"L + V is singular: arm(s) {cut_off} cannot hear the command centre through the "
                "graph; pin one of them (topology.pinned) or connect them to a pinned arm"
            )


def chain(s: int) -> np.ndarray:
    """Adjacency of a chain: ``W_ik = 1`` for ``|i - k| = 1`` (the paper's Sec. V)."""
    W = np.zeros((s, s))
    for i in range(s - 1):
        W[i, i + 1] = W[i + 1, i] = 1.0
    return W


def ring(s: int) -> np.ndarray:
    """A chain closed into a ring (``s >= 3``)."""
    W = chain(s)
    if s >= 3:
        W[0, s - 1] = W[s - 1, 0] = 1.0
    return W


def star(s: int) -> np.ndarray:
    """Arm 1 talks to every other arm."""
    W = np.zeros((s, s))
    W[0, 1:] = W[1:, 0] = 1.0
    return W


def complete(s: int) -> np.ndarray:
    """Every arm talks to every other arm."""
    return np.ones((s, s)) - np.eye(s)


def from_edges(s: int, edges: list[list[int]]) -> np.ndarray:
    """Adjacency from a list of 1-based arm pairs ``[i, k]`` (undirected)."""
    W = np.zeros((s, s))
    for i, k in edges:
        W[i - 1, k - 1] = W[k - 1, i - 1] = 1.0
    return W


def grid(s: int) -> np.ndarray:
    """A square lattice, row by row, ``ceil(sqrt(s))`` arms a row: each arm talks to its left,
    right, upper and lower neighbours (matching ``arms.layout = "grid"``)."""
    side = int(np.ceil(np.sqrt(s)))
    W = np.zeros((s, s))
    for i in range(s):
        r, c = divmod(i, side)
        for j in (i + 1 if c + 1 < side else None, i + side):
            if j is not None and j < s:
                W[i, j] = W[j, i] = 1.0
    return W


def random_geometric(s: int, radius: float, seed: int) -> np.ndarray:
    """Arms at uniform random points of the unit square (from ``seed``); two arms talk when
    they are closer than ``radius``."""
    points = np.random.default_rng(seed).uniform(0.0, 1.0, (s, 2))
    distance = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    W = (distance < radius).astype(float)
    np.fill_diagonal(W, 0.0)
    return W


GRAPHS = {"chain": chain, "ring": ring, "star": star, "complete": complete, "grid": grid}
