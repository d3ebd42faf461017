"""The communication graph of the team and the consensus operator ``M = (L + V) kron I_m``.

docs/scheme.md, notation: ``W`` is the ``s x s`` adjacency between arms, ``v`` the pinning vector
(``v_i = 1`` when arm ``i`` hears the command centre), ``L = diag(W 1) - W`` the graph Laplacian
(the paper's eq. (8b)-(9), read as in docs/scheme.md's first choice) and ``V = diag(v)``.
``L + V`` is nonsingular exactly when every arm is reachable from a pinned arm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from qpbench.core.errors import TopologyError

#: Arms up to which a problem's graph is handed on as dense arrays
#: (:func:`qpbench.model.arms.problem_topology`); above, as sparse CSR matrices (an ``s x s``
#: array of 8-byte numbers is 800 MB at 10000 arms).
DENSE_TOPOLOGY_ARMS = 1024


@dataclass(frozen=True)
class Topology:
    """Adjacency ``W`` (symmetric, zero diagonal, entries >= 0; a dense array or a scipy sparse
    matrix) and pinning vector ``v``."""

    adjacency: np.ndarray | sp.csr_matrix
    pinning: np.ndarray

    @property
    def size(self) -> int:
        return int(self.adjacency.shape[0])

    @property
    def laplacian(self) -> np.ndarray:
        """``L = diag(W 1) - W`` (sparse CSR when ``W`` is sparse)."""
        W = self.adjacency
        if sp.issparse(W):
            return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
        return np.diag(W.sum(axis=1)) - W

    @property
    def consensus(self) -> np.ndarray | sp.csr_matrix:
        """``L + V`` (s x s; sparse CSR with sorted indices when ``W`` is sparse)."""
        if sp.issparse(self.adjacency):
            LV = (self.laplacian + sp.diags(np.asarray(self.pinning, dtype=float))).tocsr()
            LV.sort_indices()
            return LV
        return self.laplacian + np.diag(self.pinning)

    def unreachable_arms(self) -> list[int]:
        """Arms (1-based) with no path in the graph to an arm that hears the command centre (the
        connected components of the graph, :func:`scipy.sparse.csgraph.connected_components`;
        ``adjacency`` may be dense or sparse)."""
        graph = sp.csr_matrix(self.adjacency) if not sp.issparse(self.adjacency) else self.adjacency.tocsr()
        graph = (graph > 0).astype(np.int8)
        _, component = connected_components(graph, directed=False)
        heard = np.unique(component[np.asarray(self.pinning) > 0])
        return [int(i) + 1 for i in np.flatnonzero(~np.isin(component, heard))]

    def validate(self) -> None:
        """Raise :class:`TopologyError` when ``L + V`` is singular, naming the arms cut off."""
        cut_off = self.unreachable_arms()
        if cut_off:
            raise TopologyError(
                f"L + V is singular: arm(s) {cut_off} cannot hear the command centre through the "
                "graph; pin one of them (topology.pinned) or connect them to a pinned arm"
            )


def _symmetric(s: int, i: np.ndarray, k: np.ndarray) -> sp.csr_matrix:
    """The ``s x s`` 0/1 adjacency (CSR) with the undirected edges ``(i_e, k_e)`` (0-based)."""
    rows = np.concatenate([i, k]).astype(np.int64)
    cols = np.concatenate([k, i]).astype(np.int64)
    W = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(s, s))
    W.sum_duplicates()
    W.data[:] = 1.0  # an edge listed twice is one edge
    return W


def sparse_chain(s: int) -> sp.csr_matrix:
    """A chain, sparse: ``W_ik = 1`` for ``|i - k| = 1`` (the paper's Sec. V)."""
    i = np.arange(s - 1)
    return _symmetric(s, i, i + 1)


def sparse_ring(s: int) -> sp.csr_matrix:
    """A chain closed into a ring (``s >= 3``), sparse."""
    i = np.arange(s - 1)
    if s < 3:
        return _symmetric(s, i, i + 1)
    return _symmetric(s, np.append(i, 0), np.append(i + 1, s - 1))


def sparse_star(s: int) -> sp.csr_matrix:
    """Arm 1 talks to every other arm, sparse."""
    return _symmetric(s, np.zeros(s - 1, dtype=np.int64), np.arange(1, s))


def sparse_complete(s: int) -> sp.csr_matrix:
    """Every arm talks to every other arm (``s (s - 1)`` entries: dense in all but format)."""
    i, k = np.triu_indices(s, 1)
    return _symmetric(s, i, k)


def sparse_grid(s: int) -> sp.csr_matrix:
    """A square lattice, row by row, ``ceil(sqrt(s))`` arms a row: each arm talks to its left,
    right, upper and lower neighbours (matching ``arms.layout = "grid"``), sparse."""
    side = int(np.ceil(np.sqrt(s)))
    i = np.arange(s)
    right = i[(i % side + 1 < side) & (i + 1 < s)]
    down = i[i + side < s]
    return _symmetric(s, np.concatenate([right, down]), np.concatenate([right + 1, down + side]))


def sparse_from_edges(s: int, edges: list[list[int]]) -> sp.csr_matrix:
    """Adjacency from a list of 1-based arm pairs ``[i, k]`` (undirected), sparse."""
    pairs = np.array(edges, dtype=np.int64).reshape(-1, 2) - 1
    return _symmetric(s, pairs[:, 0], pairs[:, 1])


def sparse_random_geometric(s: int, radius: float, seed: int) -> sp.csr_matrix:
    """Arms at uniform random points of the unit square (from ``seed``); two arms talk when
    they are closer than ``radius``. The pairs come from a k-d tree (no ``s x s`` distance
    matrix); each is kept when its distance, computed as the dense form computes it, is below
    ``radius``, so both forms give the same graph."""
    points = np.random.default_rng(seed).uniform(0.0, 1.0, (s, 2))
    pairs = cKDTree(points).query_pairs(radius * (1 + 1e-9), output_type="ndarray")
    if pairs.size:
        pairs = pairs[np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1) < radius]
    pairs = pairs.reshape(-1, 2)
    return _symmetric(s, pairs[:, 0], pairs[:, 1])


def chain(s: int) -> np.ndarray:
    """Adjacency of a chain: ``W_ik = 1`` for ``|i - k| = 1`` (the paper's Sec. V)."""
    return sparse_chain(s).toarray()


def ring(s: int) -> np.ndarray:
    """A chain closed into a ring (``s >= 3``)."""
    return sparse_ring(s).toarray()


def star(s: int) -> np.ndarray:
    """Arm 1 talks to every other arm."""
    return sparse_star(s).toarray()


def complete(s: int) -> np.ndarray:
    """Every arm talks to every other arm."""
    return np.ones((s, s)) - np.eye(s)


def from_edges(s: int, edges: list[list[int]]) -> np.ndarray:
    """Adjacency from a list of 1-based arm pairs ``[i, k]`` (undirected)."""
    return sparse_from_edges(s, edges).toarray()


def grid(s: int) -> np.ndarray:
    """A square lattice, row by row, ``ceil(sqrt(s))`` arms a row: each arm talks to its left,
    right, upper and lower neighbours (matching ``arms.layout = "grid"``)."""
    return sparse_grid(s).toarray()


def random_geometric(s: int, radius: float, seed: int) -> np.ndarray:
    """Arms at uniform random points of the unit square (from ``seed``); two arms talk when
    they are closer than ``radius``."""
    return sparse_random_geometric(s, radius, seed).toarray()


GRAPHS = {"chain": chain, "ring": ring, "star": star, "complete": complete, "grid": grid}
#: The same graphs as sparse CSR matrices (what validation builds: no ``s x s`` array).
SPARSE_GRAPHS = {
    "chain": sparse_chain,
    "ring": sparse_ring,
    "star": sparse_star,
    "complete": sparse_complete,
    "grid": sparse_grid,
}
