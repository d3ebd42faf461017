"""The closed loop as a composition (qpbench.engine.simulate): the recorder, the step guard, the
state checks and the admission, each tested alone; no function in engine/ longer than 80 lines."""

from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from qpbench import create_backend, load_problem
from qpbench.analysis.violations import LIMIT_TOLERANCE
from qpbench.backends import FAILED, Backend, Capabilities
from qpbench.core.budget import Watchdog
from qpbench.engine import admission, simulate
from qpbench.engine.admission import admit
from qpbench.engine.simulate import Recorder, StateChecks, StepGuard, divergence
from qpbench.model.instance import instantiate

ENGINE = Path(simulate.__file__).parent


def test_no_function_in_engine_is_longer_than_80_lines():
    long = []
    for path in sorted(ENGINE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno + 1 > 80:
                long.append(f"{path.name}:{node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long


def test_the_recorder_preallocates_and_trims_to_what_was_written():
    rec = Recorder(5, 2, 3, 4, limited=True)
    cs = SimpleNamespace(
        translated=np.ones((2, 3)), desired=np.zeros(3), velocities=np.zeros((2, 3)), eps=np.zeros(6), epsd=np.zeros(6)
    )
    rec.state(0, 0.0, cs, np.arange(4.0), np.zeros(4))
    rec.state(1, 0.1, cs, np.arange(4.0) + 1, np.zeros(4))
    rec.record_violation(1, (0.5, 1.0, 3, 2))
    out = rec.finish(np.full((2, 3), 0.5))
    assert out["q"].shape == (2, 4) and out["t"].tolist() == [0.0, 0.1]
    np.testing.assert_allclose(out["position"], 1.5)
    np.testing.assert_allclose(out["tracking_error"], np.sqrt(3.0))
    assert out["violation"][1] == 0.5 and out["violation_kind"][1] == 3 and out["violation_index"][1] == 2
    assert np.isnan(out["violation"][0])


class Tampers(Backend):
    """Solves, then writes into the QP's gradient (around its read-only flag)."""

    name = "tampers"
    capabilities = Capabilities()

    def solve(self, qp, prepared=None):
        sol = create_backend("exact").solve(qp)
        q = qp.q
        q.flags.writeable = True
        q[0] += 1.0
        return sol


def test_the_step_guard_catches_a_changed_qp_and_passes_an_honest_one():
    problem = load_problem("three-axis-circle", ["time.duration=0.01"])
    inst = instantiate(problem)
    for backend, expected in ((create_backend("exact"), "solved"), (Tampers(), FAILED)):
        qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0, 0, structured=False)
        backend.setup(qp)
        with Watchdog(backend.budget) as watchdog:
            solution, _ = StepGuard().solve(backend, qp, qp, watchdog)
        assert solution.status == expected, solution.reason
        if expected == FAILED:
            assert "changed the QP it was given" in solution.reason


def test_divergence_names_the_threshold_passed():
    cs = SimpleNamespace(worst_error=2.0)
    assert "passed simulation.divergence_error = 1.0 m" in divergence(cs, 0.0, 1.0, 100.0, 0.5)
    assert "divergence_velocity = 100.0 rad/s" in divergence(SimpleNamespace(worst_error=0.0), 101.0, 1.0, 100.0, 0.5)
    assert divergence(SimpleNamespace(worst_error=float("nan")), 0.0, 1.0, 100.0, 0.5) is not None
    assert divergence(SimpleNamespace(worst_error=0.0), 1.0, 1.0, 100.0, 0.5) is None


def test_the_state_checks_record_and_judge_a_step():
    problem = load_problem("pentagram-limited", ["time.duration=0.01"])
    inst = instantiate(problem)
    rec = Recorder(2, inst.builder.s, inst.builder.m, inst.builder.N, limited=True)
    checks = StateChecks(problem, inst.builder, rec)
    qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0, 0)
    x = create_backend("exact-structured").solve(qp).x
    assert checks.answer(0, inst.q0, inst.qd0, x, qp) is None and rec.violation[0] <= LIMIT_TOLERANCE
    q = inst.q0.copy()
    q[2] = 2.1  # arm 1's elbow past its 2.0 rad limit
    why = checks.answer(1, q, inst.qd0, x, qp)
    assert "the position q[2] (arm 1, joint 3) = 2.1 rad" in why and "maps to a bound on x = qdd" in why
    assert rec.violation_kind[1] == 1 and rec.violation_index[1] == 2
    assert rec.violation_abs[1] == pytest.approx(0.1)


def test_admission_decides_once_and_names_why_not(monkeypatch):
    limited = load_problem("pentagram-limited", ["time.duration=0.01"])
    verdict = admit(limited, create_backend("exact"))
    assert not verdict.admitted and "cannot take bounds or inequalities" in verdict.reason
    assert admit(limited, create_backend("osqp")).admitted
    budget = load_problem("pentagram", ["time.duration=0.01", "realtime.iterations=2"])
    assert admit(budget, create_backend("exact-structured")).admitted  # a direct solve: nothing to cap
    calls = []
    monkeypatch.setattr(simulate, "admit", lambda *a, **k: calls.append(a) or admission.admit(*a, **k))
    run = simulate.rollout(limited, create_backend("exact"))
    assert run.status == "not-applicable" and len(calls) == 1
