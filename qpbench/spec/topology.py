"""The ``[topology]`` section of a problem file: the communication graph and the pinned arms."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qpbench.core.errors import TopologyError
from qpbench.core.resources import RunSize, check_problem_memory, graph_edges
from qpbench.core.topology import GRAPHS, SPARSE_GRAPHS, Topology, sparse_from_edges, sparse_random_geometric
from qpbench.spec.arms import ArmsSection
from qpbench.spec.checker import Checker
from qpbench.spec.section import DERIVED, Section, vectors


@dataclass(frozen=True)
class TopologySection(Section):
    """``[topology]``: the communication graph ``W`` (a named graph, ``edges`` as 1-based pairs,
    an ``adjacency`` matrix, or a random geometric graph of ``radius`` in the unit square) and
    the arms that hear the command centre (``pinned``, 1-based). Kept from validation:
    ``graph_built``, the graph as validated (sparse ``W`` for every kind but ``adjacency``;
    ``L + V`` nonsingular), which :func:`qpbench.model.arms.problem_topology` makes dense once."""

    graph: str
    edges: tuple[tuple[int, int], ...] | None = None
    adjacency: tuple[tuple[float, ...], ...] | None = None
    radius: float | None = None
    pinned: tuple[int, ...] = (1,)
    graph_built: Topology | None = field(default=None, compare=False, repr=False, metadata=DERIVED)

    @classmethod
    def from_table(
        cls, ck: Checker, table: dict[str, Any], arms: ArmsSection, seed: int, steps: int, matrix_format: Any
    ) -> TopologySection:
        """Validate ``[topology]``; first (once the graph's kind is known, before any graph or array
        is built) check that a run of ``steps`` steps fits in memory (``matrix_format``: the file's
        ``simulation.matrix_format``)."""
        count, joints = arms.count, list(arms.joints)
        graph = ck.choice("topology", "graph", (*GRAPHS, "random-geometric", "edges", "adjacency"), "chain")
        if ck.check_memory:
            check_problem_memory(
                RunSize(
                    steps + 1,
                    count,
                    sum(joints),
                    max(joints),
                    graph_edges(graph, count, table),
                    matrix_format == "sparse" or (matrix_format != "dense" and sum(joints) > 200),
                ),
                ck.source,
            )
        edges_out = matrix = radius = None
        if graph == "edges":
            edges = table.get("edges")
            if not isinstance(edges, list) or not all(
                isinstance(e, list)
                and len(e) == 2
                and all(isinstance(i, int) and 1 <= i <= count for i in e)
                and e[0] != e[1]
                for e in edges
            ):
                ck.fail("topology.edges", f"must be a list of pairs [i, k] of distinct arm numbers in 1..{count}")
            edges_out = tuple(tuple(e) for e in edges)
            adjacency = sparse_from_edges(count, edges)
        elif graph == "adjacency":
            matrix = ck.vectors("topology.adjacency", table.get("adjacency"), count, count)
            adjacency = np.array(matrix)
            if not np.allclose(adjacency, adjacency.T) or np.any(np.diag(adjacency) != 0) or np.any(adjacency < 0):
                ck.fail("topology.adjacency", "must be symmetric, non-negative, with a zero diagonal")
            matrix = vectors(matrix)
        elif graph == "random-geometric":
            radius = ck.number("topology", "radius", positive=True)
            adjacency = sparse_random_geometric(count, radius, seed)
        else:
            adjacency = SPARSE_GRAPHS[graph](count)  # validation builds no s x s array
        pinned = table.get("pinned", [1])
        if (
            not isinstance(pinned, list)
            or not pinned
            or not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= count for i in pinned)
        ):
            ck.fail("topology.pinned", f"must be a non-empty list of arm numbers in 1..{count}, got {pinned!r}")
        pinning = np.zeros(count)
        pinning[[i - 1 for i in pinned]] = 1.0
        built = Topology(adjacency, pinning)
        try:
            built.validate()
        except TopologyError as exc:
            ck.fail("topology", str(exc))
        return cls(graph, edges_out, matrix, radius, tuple(sorted(set(pinned))), built)
