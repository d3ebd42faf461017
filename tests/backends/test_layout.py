"""The fixed sparsity patterns that OSQP, Clarabel and sparse ProxQP are updated on."""

import numpy as np
import scipy.sparse as sp

from qpbench.backends._layout import FixedPattern


def test_pattern_membership_without_a_dense_mask():
    rng = np.random.default_rng(0)
    base = sp.random(300, 500, density=0.01, format="csc", random_state=1)
    pattern = FixedPattern.of(base)
    assert not any(isinstance(v, np.ndarray) and v.shape == base.shape for v in vars(pattern).values())
    same_pattern = sp.csc_matrix((rng.normal(size=base.nnz), base.indices, base.indptr), shape=base.shape)
    assert pattern.covers(same_pattern)
    subset = same_pattern.copy()
    subset.data[::3] = 0.0
    subset.eliminate_zeros()
    assert pattern.covers(subset) and pattern.covers(subset.toarray())
    outside = same_pattern.tolil()
    i, j = next((i, j) for i in range(300) for j in range(500) if base[i, j] == 0)
    outside[i, j] = 1.0
    assert not pattern.covers(outside.tocsc()) and not pattern.covers(outside.toarray())
    assert not pattern.covers(sp.csc_matrix((300, 499)))
    assert pattern.covers(sp.csc_matrix(base.shape))
    np.testing.assert_array_equal(pattern.values(same_pattern), same_pattern.data)
    np.testing.assert_array_equal(pattern.matrix(subset).toarray(), subset.toarray())
