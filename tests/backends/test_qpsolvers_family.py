"""Every solver qpsolvers finds installed, run as ``qpsolvers:<name>`` on a real QP sequence of the
pentagram (the exact backend's closed loop, 4 arms, 40 steps) and checked against the exact KKT
solution.

Tolerance: ``||x - x*||_inf <= 1e-6 max(1, ||x*||_inf)`` on every step (the conformance suite's
bound; ``x`` in rad/s^2, where the pentagram's solutions are of order 1). Solvers whose defaults
stop short of it are given their own tighter stopping tolerances here (:data:`SETTINGS`), not a
looser check.
"""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers

from qpbench.backends import create_backend
from qpbench.engine.replay import reference_sequence, replay
from qpbench.spec.problem import load_problem

TOLERANCE = 1e-6
#: Solver-specific stopping tolerances, in each solver's own terms, for those whose defaults stop
#: short of the bound here (OSQP 1.4e-4 and ProxQP 9e-5 at their defaults; QPALM's defaults are
#: 1e-4 absolute and relative, with qpalm a dependency since the native backend; the others, SCS
#: included, are within 3e-7). QPALM's 1e-9 is relative as well (solvers/high-accuracy.toml says why).
SETTINGS = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "polishing": True},
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "qpalm": {"eps_abs": 1e-9, "eps_rel": 1e-9},
}


@pytest.fixture(scope="module")
def sequence():
    problem = load_problem("pentagram", ["arms.count=4", "topology.pinned=[1]", "time.duration=0.04"])
    return reference_sequence(problem)


@pytest.mark.parametrize("solver", sorted(qpsolvers.available_solvers))
def test_every_installed_qpsolvers_solver_meets_the_exact_solution(sequence, solver):
    backend = create_backend(f"qpsolvers:{solver}", **SETTINGS.get(solver, {}))
    result = replay(backend, sequence, keep_solutions=True)
    assert list(result.status) == ["solved"] * len(sequence), sorted(set(result.reasons))
    worst = max(
        np.max(np.abs(x - xs)) / max(1.0, np.max(np.abs(xs)))
        for x, xs in zip((s.x for s in result.solutions), sequence.x)
    )
    assert worst <= TOLERANCE, f"qpsolvers:{solver}: relative primal error {worst:.3g}"


def test_clarabel_duals_come_back_as_arrays(sequence):
    """qpsolvers gives Clarabel's duals as lists; they reach the records as arrays."""
    from qpbench.backends import guarded_solve

    backend = create_backend("qpsolvers:clarabel")
    solution = guarded_solve(backend, sequence.qps[0])
    assert solution.ok, solution.reason
    assert isinstance(solution.y_eq, np.ndarray) and solution.y_eq.shape == (sequence.qps[0].n_eq,)
    np.testing.assert_allclose(solution.y_eq, sequence.y[0], atol=1e-6 * max(1.0, np.abs(sequence.y[0]).max()))
