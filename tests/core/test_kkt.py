"""The KKT system of qpbench.core.kkt (error, product, residual) against the assembled matrix
``Gamma = [[P, A'], [A, 0]]``, for the compiled dense path and the sparse path alike."""

import numpy as np
import pytest
import scipy.sparse as sp

from qpbench.core.kkt import kkt_apply, kkt_error, kkt_matrix, kkt_residual, kkt_rhs
from qpbench.core.qp import QPSnapshot
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem


def _snapshot(sparse: bool, identity: bool, seed: int = 0) -> QPSnapshot:
    """A QP of the pentagram (dense) or a 36-arm swarm (CSC), with P = I or a random SPD P."""
    problem = load_problem("swarm", ["arms.count=36"]) if sparse else load_problem("pentagram")
    inst = instantiate(problem)
    rng = np.random.default_rng(seed)
    qp, _ = inst.builder.build(0.01, inst.q0, rng.uniform(-0.3, 0.3, inst.q0.size), 10)
    assert qp.is_sparse == sparse
    if not identity:
        n = qp.n
        B = rng.normal(size=(n, n)) / np.sqrt(n)
        P = B @ B.T + np.eye(n)
        qp.P = sp.csc_matrix(P) if sparse else P
    return qp


CASES = [(sparse, identity) for sparse in (False, True) for identity in (True, False)]
IDS = [f"{'sparse' if s else 'dense'}-{'identity' if i else 'spd'}-P" for s, i in CASES]


@pytest.mark.parametrize("sparse, identity", CASES, ids=IDS)
def test_error_product_and_residual_match_the_assembled_matrix(sparse, identity):
    """Gamma zeta - Upsilon, Gamma zeta and the residual's norm and mean equal the products with
    the dense Gamma to 1e-13 of the terms' scale (the sums are reordered, nothing else)."""
    qp = _snapshot(sparse, identity)
    rng = np.random.default_rng(1)
    zeta = rng.normal(size=qp.n + qp.n_eq)
    Gamma, Upsilon = kkt_matrix(qp.P, qp.A), kkt_rhs(qp)
    scale = np.abs(Gamma).sum(axis=1) * np.abs(zeta).max() + np.abs(Upsilon)
    expected = Gamma @ zeta - Upsilon
    np.testing.assert_allclose(kkt_error(qp, zeta, identity_P=identity), expected, rtol=0, atol=1e-13 * scale.max())
    np.testing.assert_allclose(kkt_apply(qp, zeta, identity_P=identity), Gamma @ zeta, rtol=0, atol=1e-13 * scale.max())
    norm, mean = kkt_residual(qp, zeta[: qp.n], zeta[qp.n :])
    assert norm == pytest.approx(np.linalg.norm(expected), rel=1e-12)
    assert mean == pytest.approx(expected.mean(), rel=1e-9, abs=1e-13 * scale.max())


def test_the_identity_shortcut_is_only_taken_when_asked():
    """Without ``identity_P`` the product uses P itself, so a P that is not the identity gives
    a different error than the shortcut would."""
    qp = _snapshot(False, identity=False)
    zeta = np.ones(qp.n + qp.n_eq)
    assert not np.allclose(kkt_error(qp, zeta), kkt_error(qp, zeta, identity_P=True))
