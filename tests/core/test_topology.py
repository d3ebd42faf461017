"""The communication graph: Laplacian, consensus operator, and the rejection of cut-off arms."""

import numpy as np
import pytest

from qpbench.core.errors import TopologyError
from qpbench.core.topology import Topology, chain, from_edges, ring, star


def test_laplacian_of_a_chain():
    top = Topology(chain(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(top.laplacian, [[1, -1, 0], [-1, 2, -1], [0, -1, 1]])
    np.testing.assert_array_equal(top.laplacian @ np.ones(3), np.zeros(3))
    np.testing.assert_array_equal(top.consensus, [[2, -1, 0], [-1, 2, -1], [0, -1, 1]])


@pytest.mark.parametrize("W", [chain(8), ring(8), star(8)], ids=["chain", "ring", "star"])
def test_connected_graph_with_a_pinned_arm_is_nonsingular(W):
    v = np.zeros(8)
    v[[0, 5]] = 1
    top = Topology(W, v)
    top.validate()
    assert abs(np.linalg.det(top.consensus)) > 1e-9


def test_cut_off_arms_are_named():
    W = from_edges(5, [[1, 2], [2, 3], [4, 5]])
    top = Topology(W, np.array([1.0, 0, 0, 0, 0]))
    assert top.unreachable_arms() == [4, 5]
    assert abs(np.linalg.det(top.consensus)) < 1e-12
    with pytest.raises(TopologyError, match=r"arm\(s\) \[4, 5\] cannot hear the command centre"):
        top.validate()
