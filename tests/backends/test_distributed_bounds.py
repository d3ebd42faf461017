"""``best-response`` with per-arm bounds (qpbench.backends.distributed.best_response, "Per-arm bounds")
against the inequality reference (qpbench.analysis.inequality_reference) on recorded limited sequences.

Tolerance: 1e-9 relative to ``max(1, ||x*||)``, the bar the exact solvers meet on these steps.
The Jacobi rounds converge at ``rho((D + V)^-1 W) = 0.917`` on the paper's chain (Gauss-Seidel
0.841), so 300 rounds (150) leave ``~5e-12`` of the warm-start error in the targets, and the
bounded per-arm minimiser is Lipschitz in its target: the error left is that times a constant of
order one, far below 1e-9. With two rounds per step it is not converged, and the test says so
(the check can fail)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from qpbench.analysis.infeasibility import outcome
from qpbench.apps.testing.conformance import bounded_sequence
from qpbench.backends import create_backend
from qpbench.core.qp import QPSnapshot
from qpbench.engine.replay import replay
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem

TOL = 1e-9
CONVERGED = (
    {"channel": {"rounds": 300}},
    {"channel": {"rounds": 300}, "compiled": False},
    {"channel": {"rounds": 150}, "order": "gauss-seidel"},
)


@pytest.mark.parametrize("problem", ["pentagram-limited", "point-to-point-limited"])
@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_bounded_best_response_agrees_with_the_reference(problem):
    """pentagram-limited (hard task, the elbows on their limit) and point-to-point-limited (soft
    task, the acceleration limits active from the start), 60 steps each, fed in order."""
    sequence = bounded_sequence(problem)  # x: the reference's primal (qpbench.analysis.inequality_reference)
    results = {}
    for settings in CONVERGED:
        result = replay(create_backend("best-response", **settings), sequence)
        assert set(result.status) == {"solved"}, settings
        assert np.max(result.primal_error_rel) <= TOL, (settings, np.max(result.primal_error_rel))
        assert np.max(result.bound_violation) <= 1e-12
        assert np.max(result.active_bounds) > 0  # the bounds bind in the window
        results[str(settings)] = np.array([sol.x for sol in result.solutions])
    compiled, objects = (results[str(s)] for s in CONVERGED[:2])
    np.testing.assert_allclose(compiled, objects, rtol=0, atol=1e-12)  # the compiled rounds = the agents
    few = replay(create_backend("best-response", channel={"rounds": 2}), sequence)
    assert np.max(few.bound_violation) <= 1e-12  # the bounds hold whatever the rounds
    assert np.max(few.primal_error_rel) > 1e-6  # not converged: the check above can fail


def test_bounded_best_response_in_closed_loop_keeps_the_limit():
    """pentagram-limited in closed loop for 2.5 s with 300 rounds per step: the elbows' upper
    acceleration bounds are active on about 30 % of the steps (from step 1758), the rollout follows
    the exact solver's, and no elbow passes its 2.0 rad limit."""
    problem = load_problem("pentagram-limited", ["time.duration=2.5"])
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("best-response", channel={"rounds": 300}), on_qp=qps.append)
    exact = rollout(problem, create_backend("exact-structured"))
    assert run.completed and exact.completed
    active = [np.any(np.abs(qp.ub - x) <= 1e-9 * np.maximum(1, np.abs(qp.ub))) for qp, x in zip(qps, run.qdd)]
    assert np.mean(active) > 0.2
    assert run.q[:, 2::6].max() <= 2.0 + 1e-9
    np.testing.assert_allclose(run.q, exact.q, rtol=0, atol=1e-8)


def test_infeasible_steps_and_general_inequalities_are_named():
    problem = load_problem(
        "three-axis-circle",
        ["time.duration=0.01", 'limits.apply=["position"]', "limits.overrides=[{joint = 2, position_upper = -0.6}]"],
    )
    qps: list[QPSnapshot] = []
    rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    step = qps[0]  # infeasible (tests/analysis/test_infeasibility.py: the reference certifies it)
    for settings in CONVERGED:
        backend = create_backend("best-response", **settings)
        sol = replay(backend, [step]).solutions[0]
        assert sol.status == "infeasible" and "arm(s)" in sol.reason and outcome(sol) == "detected"
    rows = replace(step, G=np.eye(step.n)[:1], h=np.ones(1))
    sol = create_backend("best-response").solve(rows)
    assert sol.status == "failed" and "G x <= h" in sol.reason
    neural = rollout(load_problem("pentagram-limited"), create_backend("distributed-ntznn"), steps=2)
    assert neural.status == "not-applicable"  # still declares no inequalities
