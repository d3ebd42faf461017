"""The per-step accuracy of a dense equality-constrained step, computed in one compiled pass,
against the formulas of qpbench.analysis.accuracy's docstring evaluated with numpy, with and
without duals; a step of another kind (bounds) keeps the general route."""

from __future__ import annotations

import numpy as np
import pytest

from qpbench.analysis.accuracy import DENSE_EQUALITY_METRICS, METRICS, accuracy
from qpbench.backends import SOLVED, Solution, create_backend
from qpbench.engine.replay import reference_sequence
from qpbench.spec.problem import load_problem


def _inf(v):
    return float(np.max(np.abs(v))) if v.size else 0.0


def _numpy_metrics(qp, x, x_ref, y):
    """The docstring's formulas, term by term, with numpy (P, A dense; no inequalities)."""
    f = lambda v: float(0.5 * v @ qp.P @ v + qp.q @ v)  # noqa: E731
    r = qp.A @ x - qp.b
    out = {
        "primal_error": _inf(x - x_ref),
        "primal_error_rel": _inf(x - x_ref) / max(1.0, _inf(x_ref)),
        "primal_residual": _inf(r),
        "objective_gap": f(x) - f(x_ref),
        "objective_gap_rel": abs(f(x) - f(x_ref)) / max(1.0, abs(f(x_ref))),
        "dual_residual": np.nan,
        "duality_gap": np.nan,
        "kkt_residual": np.nan,
    }
    if y is not None:
        s = qp.P @ x + qp.q + qp.A.T @ y
        out["dual_residual"] = _inf(s)
        out["duality_gap"] = abs(float(x @ qp.P @ x + qp.q @ x + qp.b @ y))
        out["kkt_residual"] = float(np.linalg.norm(np.concatenate([s, r])))
    return out


@pytest.fixture(scope="module")
def steps():
    problem = load_problem("pentagram", ["time.duration=0.05"])
    sequence = reference_sequence(problem)
    return [(sequence.qps[k], sequence.x[k], sequence.y[k]) for k in (0, 17, 50)]


@pytest.mark.parametrize("duals", [True, False], ids=["duals", "no-duals"])
def test_dense_equality_metrics_follow_the_formulas(steps, duals):
    rng = np.random.default_rng(0)
    for qp, x_ref, y_ref in steps:
        assert isinstance(qp.P, np.ndarray) and isinstance(qp.A, np.ndarray) and not qp.has_inequalities
        x = x_ref + 1e-3 * rng.standard_normal(x_ref.size)  # (a solution off the exact one)
        y = y_ref + 1e-3 * rng.standard_normal(y_ref.size) if duals else None
        got = accuracy(qp, Solution(x, SOLVED, y_eq=y), x_ref)
        assert set(got) == set(METRICS)
        expected = _numpy_metrics(qp, x, x_ref, y)
        for name in DENSE_EQUALITY_METRICS:  # (sums in another order: a few ulps of each term)
            if np.isnan(expected[name]):
                assert np.isnan(got[name]), name
            else:
                assert got[name] == pytest.approx(expected[name], rel=1e-10, abs=1e-14), name
        assert got["equality_violation"] == got["task_residual"] == got["primal_residual"]
        assert got["bound_violation"] == got["inequality_violation"] == got["active_bounds"] == 0.0


def test_the_exact_solution_scores_zero_and_a_failed_step_nan(steps):
    qp, x_ref, y_ref = steps[1]
    exact = create_backend("exact-lu")
    sol = exact.solve(qp, exact.prepare(qp))
    got = accuracy(qp, sol, x_ref)
    assert got["primal_error_rel"] < 1e-12 and got["kkt_residual"] < 1e-9 and got["primal_residual"] < 1e-12
    assert all(np.isnan(v) for v in accuracy(qp, Solution(None, "failed"), x_ref).values())


def test_a_bounded_step_takes_the_general_route():
    problem = load_problem("pentagram-limited", ["time.duration=0.01"])
    sequence = reference_sequence(problem)
    qp, x_ref = sequence.qps[3], sequence.x[3]
    got = accuracy(qp, Solution(x_ref.copy(), SOLVED), x_ref)
    assert got["primal_error"] == 0.0 and np.isnan(got["dual_residual"])
    assert got["active_bounds"] >= 0 and got["bound_violation"] <= 1e-9
