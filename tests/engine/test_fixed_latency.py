"""A fixed latency is a pipeline (docs/verdicts.md, the real-time defaults): with no deadline given,
the deadline is the delay itself, so every answer acts at ``t_{k+d}`` and is on time."""

from __future__ import annotations

import numpy as np
import pytest

from qpbench import create_backend, load_problem
from qpbench.analysis.metrics import summarize
from qpbench.backends import DIVERGED, SOLVED
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate

FIXED = ['realtime.latency="fixed"']


def _independent_delayed_loop(problem, d: int) -> np.ndarray:
    """``a_j = u_{j-d}`` (zero before ``j = d``), each ``u_k`` the KKT solution of step k's QP by
    numpy (dense LU of ``[[P, A'], [A, 0]]``), semi-implicit Euler ``qd += tau a; q += tau qd``."""
    inst = instantiate(problem)
    q, qd, tau = inst.q0.copy(), inst.qd0.copy(), inst.period
    answers, states = [], []
    for k in range(inst.steps + 1):
        states.append(q.copy())
        qp, _ = inst.builder.build(k * tau, q, qd, k, structured=False)
        P = qp.P.toarray() if hasattr(qp.P, "toarray") else np.asarray(qp.P)
        A = qp.A.toarray() if hasattr(qp.A, "toarray") else np.asarray(qp.A)
        n, m = P.shape[0], A.shape[0]
        kkt = np.block([[P, A.T], [A, np.zeros((m, m))]])
        answers.append(np.linalg.solve(kkt, np.concatenate([-qp.q, qp.b]))[:n])
        a = answers[k - d] if k >= d else np.zeros_like(q)
        qd = qd + tau * a
        q = q + tau * qd
    return np.array(states)


def test_the_default_deadline_of_a_fixed_delay_is_the_delay():
    problem = load_problem("pentagram", [*FIXED, "realtime.delay_steps=3"])
    assert problem.realtime.deadline == pytest.approx(3 * problem.period)
    assert load_problem("pentagram", [*FIXED]).realtime.deadline == pytest.approx(problem.period)
    given = load_problem("pentagram", [*FIXED, "realtime.delay_steps=3", "realtime.deadline=0.002"])
    assert given.realtime.deadline == 0.002  # a deadline given is kept


def test_a_three_step_pipeline_tracks_on_time_and_equals_an_independent_delayed_loop():
    problem = load_problem("pentagram", ["time.duration=3", *FIXED, "realtime.delay_steps=3"])
    run = rollout(problem, create_backend("exact-structured"))
    assert run.status == SOLVED
    row = summarize(run, problem.metrics.transient, success_error=problem.metrics.success_error, duration=3.0)
    assert row["deadline_miss_rate"] == 0.0
    assert row["tracking_error_max"] < 1e-5  # m (1.4e-6 measured; the ideal loop's is ~1e-6)
    # the structured Cholesky and numpy's LU of the full KKT system agree to ~1e-14 per step; the
    # 3001 Euler steps of a stable loop keep the difference below 1e-10 rad (measured ~1e-13)
    np.testing.assert_allclose(run.q, _independent_delayed_loop(problem, 3), rtol=0, atol=1e-10)
    assert (run.realtime.applied_from[3:] == np.arange(len(run.t) - 3)).all()


def test_twenty_steps_of_delay_diverge():
    problem = load_problem("pentagram", ["time.duration=1", *FIXED, "realtime.delay_steps=20"])
    run = rollout(problem, create_backend("exact-structured"))
    assert run.status == DIVERGED  # the linearised loop's spectral radius is 1.044 at 20 steps
    assert not run.realtime.miss.any()
