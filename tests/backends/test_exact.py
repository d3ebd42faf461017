"""The two exact KKT backends agree with each other and with a dense solve, on real QPs."""

import numpy as np
import pytest

from qpbench.backends import FAILED, SOLVED, create_backend, guarded_solve
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem


@pytest.fixture(scope="module")
def snapshots():
    """Every 25th QP of the first 0.5 s of the pentagram and point-to-point runs."""
    collected = []
    for name in ("pentagram", "point-to-point"):
        problem = load_problem(name)
        rollout(
            problem,
            create_backend("exact"),
            steps=500,
            on_qp=lambda qp: collected.append(qp) if qp.step % 25 == 0 else None,
        )
    return collected


def test_cholesky_lu_and_numpy_agree(snapshots):
    # Both variants are backward stable on KKT matrices with condition numbers ~1e2-1e3 here, so
    # they agree to ~1e-13 relative; 1e-10 leaves room for other BLAS builds and still catches any
    # sign or transposition error (which would be O(1)).
    for qp in snapshots:
        chol = create_backend("exact").solve(qp)
        lu = create_backend("exact-lu").solve(qp)
        n, p = qp.n, qp.n_eq
        K = np.block([[qp.P, qp.A.T], [qp.A, np.zeros((p, p))]])
        z = np.linalg.solve(K, np.concatenate([-qp.q, qp.b]))
        scale = max(1.0, np.abs(z[:n]).max())
        np.testing.assert_allclose(chol.x, z[:n], atol=1e-10 * scale)
        np.testing.assert_allclose(lu.x, z[:n], atol=1e-10 * scale)
        dual_scale = max(1.0, np.abs(z[n:]).max())
        np.testing.assert_allclose(chol.y_eq, z[n:], atol=1e-10 * dual_scale)
        np.testing.assert_allclose(lu.y_eq, z[n:], atol=1e-10 * dual_scale)
        assert qp.equality_residual(chol.x) < 1e-9 * max(1.0, np.abs(qp.b).max())


def test_solve_does_not_modify_its_input(snapshots):
    qp = snapshots[3]
    before = [np.copy(qp.P), np.copy(qp.q), np.copy(qp.A), np.copy(qp.b)]
    for name in ("exact", "exact-lu"):
        create_backend(name).solve(qp)
    for old, new in zip(before, [qp.P, qp.q, qp.A, qp.b]):
        np.testing.assert_array_equal(old, new)


def test_inequalities_are_refused_with_a_reason(snapshots):
    qp = snapshots[0]
    boxed = QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b, lb=-np.ones(qp.n), ub=np.ones(qp.n))
    for name in ("exact", "exact-lu"):
        sol = guarded_solve(create_backend(name), boxed)
        assert sol.status == FAILED and "equality-constrained" in sol.reason


@pytest.mark.parametrize("name", ["exact", "exact-lu"])
def test_rank_deficient_constraints_fail_cleanly(name):
    A = np.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0]])  # two parallel rows: a singular Jacobian
    qp = QPSnapshot(P=np.eye(3), q=np.zeros(3), A=A, b=np.array([1.0, 2.0]))
    sol = guarded_solve(create_backend(name), qp)
    assert sol.status == FAILED and "rank deficient" in sol.reason


def test_unconstrained_qp():
    qp = QPSnapshot(P=np.diag([2.0, 4.0]), q=np.array([2.0, -4.0]))
    sol = create_backend("exact").solve(qp)
    assert sol.status == SOLVED
    np.testing.assert_allclose(sol.x, [-1.0, 1.0])


@pytest.mark.parametrize("diagonal", [True, False], ids=["diagonal P (division)", "full P (Cholesky)"])
def test_schur_route_with_any_positive_definite_P(diagonal):
    """Both routes of ``exact`` for ``P^{-1}`` (a division when P is diagonal, potrf/potrs
    otherwise) give the LU solution of the whole KKT matrix to 1e-12 relative."""
    rng = np.random.default_rng(7)
    n, p = 30, 12
    if diagonal:
        P = np.diag(rng.uniform(0.5, 3.0, n))
    else:
        B = rng.normal(size=(n, n))
        P = B @ B.T + n * np.eye(n)
    qp = QPSnapshot(P=P, q=rng.normal(size=n), A=rng.normal(size=(p, n)), b=rng.normal(size=p))
    x = create_backend("exact").solve(qp).x
    lu = create_backend("exact-lu")
    ref = lu.solve(qp, lu.prepare(qp)).x
    np.testing.assert_allclose(x, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_a_negative_diagonal_P_is_refused():
    qp = QPSnapshot(P=np.diag([1.0, -1.0]), q=np.zeros(2), A=np.ones((1, 2)), b=np.ones(1))
    sol = create_backend("exact").solve(qp)
    assert sol.status == "failed" and "positive definite" in sol.reason


@pytest.mark.parametrize(
    "values, finite",
    [
        ([1.0, 2.0], True),
        ([1.0, np.nan], False),
        ([np.inf, 1.0], False),
        ([-np.inf, np.inf], False),
        ([1e200, -1e200], True),
        ([np.finfo(float).max] * 3, True),  # whose squares would overflow
        ([], True),
    ],
)
def test_all_finite(values, finite):
    from qpbench.core.qp import all_finite

    assert all_finite(np.array(values, dtype=float)) is finite
    assert all_finite(np.array(values, dtype=float).reshape(-1, 1)) is finite
    assert all_finite(np.array(values, dtype=float)[::-1]) is finite  # not contiguous either
    assert all_finite(np.array(values, dtype=np.longdouble)) is finite  # another float type


def test_exact_takes_any_memory_layout(snapshots):
    """Column-major P and A (not what the compiled path takes) go through LAPACK's route and give
    the same solution to 1e-10 of its scale, the bound the two exact backends are held to above
    (both routes are backward stable; they differ by round-off times the condition number)."""
    exact = create_backend("exact")
    for qp in snapshots:
        reference = exact.solve(qp).x
        other = QPSnapshot(P=np.asfortranarray(qp.P), q=qp.q, A=np.asfortranarray(qp.A), b=qp.b)
        scale = max(1.0, np.abs(reference).max())
        np.testing.assert_allclose(exact.solve(other).x, reference, rtol=0, atol=1e-10 * scale)


def test_all_finite_in_every_lane_of_the_vectorised_sum():
    """The finiteness check sums ``v * 0`` in any order (vectorised): a NaN or an inf is found at
    every position of arrays of lengths around the vector width, and finite values whose sum
    would overflow are still finite (the sum is of zeros, never of the values)."""
    from qpbench.core.qp import all_finite

    huge = np.full(4099, 1.7e308)
    huge[::2] *= -1.0
    assert all_finite(huge) and all_finite(np.full(5000, 1.7e308))
    for size in (1, 3, 7, 8, 9, 16, 17, 33, 64, 65):
        for k in range(size):
            for bad in (np.nan, np.inf, -np.inf):
                values = np.ones(size)
                values[k] = bad
                assert not all_finite(values), (size, k, bad)
        assert all_finite(np.ones(size))
