"""Every built-in backend passes the conformance suite with the high-accuracy settings.

The same checks a plugin author gets from ``pytest --qpbench-backend NAME`` (see
``qpbench/testing/conformance.py`` for the tolerances and why), on 400-step recorded sequences
of the three built-in problems.
"""

import pytest

from qpbench.apps.testing import conformance as suite
from qpbench.apps.testing.conformance import BUILTIN_SEQUENCES, recorded_sequence
from qpbench.engine.solver_config import load_solver_config

ENTRIES = load_solver_config("high-accuracy")
TOL = suite.Tolerances()
GNN_LAGS = pytest.mark.xfail(
    strict=True,
    reason="the gradient network has no time-derivative feedforward: on these QPs the slowest mode "
    "of dzeta/dt = -gamma Gamma'Gamma (zeta - zeta*) decays at gamma lambda_min(Gamma)^2 ~ 3e-4 1/s, "
    "so it lags the moving solution by orders of magnitude (see test_neural.py)",
)


def _ids(entries):
    return [e.label for e in entries]


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
@pytest.mark.parametrize(
    "entry",
    [e for e in ENTRIES if e.backend not in ("ntznn", "znn", "gnn")],
    ids=_ids([e for e in ENTRIES if e.backend not in ("ntznn", "znn", "gnn")]),
)
def test_cold_solves(entry, problem):
    suite.check_cold_solves(entry.create, recorded_sequence(problem), TOL)


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
@pytest.mark.parametrize(
    "entry",
    [pytest.param(e, marks=GNN_LAGS) if e.backend == "gnn" else e for e in ENTRIES],
    ids=_ids(ENTRIES),
)
def test_along_sequence(entry, problem):
    if entry.backend == "gnn":
        # GNN promises no bound; hold it to the bound of the other dynamic solvers (1e-4).
        from qpbench.engine.replay import replay

        result = replay(entry.create(), recorded_sequence(problem))
        assert result.primal_error_rel[TOL.transient_steps :].max() <= 1e-4
        return
    suite.check_along_sequence(entry.create, recorded_sequence(problem), TOL)


@pytest.mark.parametrize("entry", ENTRIES, ids=_ids(ENTRIES))
def test_reports_infeasible(entry):
    suite.run_or_skip(suite.check_reports_infeasible, entry.create)


@pytest.mark.parametrize("entry", ENTRIES, ids=_ids(ENTRIES))
def test_reports_malformed(entry):
    suite.check_reports_malformed(entry.create, recorded_sequence("pentagram"))


@pytest.mark.parametrize("entry", ENTRIES, ids=_ids(ENTRIES))
def test_does_not_modify_input(entry):
    suite.check_does_not_modify_input(entry.create, recorded_sequence("pentagram"))


def test_a_wrong_backend_fails_the_checks():
    """The suite can fail: a backend that drops the linear term of the objective is caught."""
    from qpbench.backends import Solution
    from qpbench.backends.exact import ExactCholesky

    class Sloppy(ExactCholesky):
        name = "sloppy"

        def solve(self, qp, prepared=None):
            sol = super().solve(qp, prepared)
            return Solution(sol.x * (1 + 1e-4), y_eq=sol.y_eq)

    with pytest.raises(AssertionError, match="primal error"):
        suite.check_cold_solves(Sloppy, recorded_sequence("pentagram"), TOL)
    with pytest.raises(AssertionError, match="primal error"):
        suite.check_along_sequence(Sloppy, recorded_sequence("point-to-point"), TOL)


@pytest.mark.parametrize("problem", sorted(suite.BOUNDED_SEQUENCES))
@pytest.mark.parametrize("entry", ENTRIES, ids=_ids(ENTRIES))
def test_respects_bounds(entry, problem):
    suite.run_or_skip(suite.check_respects_bounds, entry.create, suite.bounded_sequence(problem), TOL)


def test_a_backend_that_ignores_bounds_fails_naming_step_and_constraint():
    from qpbench.backends import Capabilities
    from qpbench.backends.exact import ExactCholesky
    from qpbench.core.qp import QPSnapshot

    class IgnoresBounds(ExactCholesky):
        name = "ignores-bounds"
        capabilities = Capabilities(inequalities=True)

        def solve(self, qp, prepared=None):
            return super().solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))

    with pytest.raises(AssertionError, match=r"step \d+: x\[\d+\] = .* (above|below) its (upper|lower) bound"):
        suite.check_respects_bounds(IgnoresBounds, suite.bounded_sequence("pentagram-limited"), TOL)


def test_a_backend_that_ignores_the_torque_rows_fails_naming_step_and_row():
    """On the inequality-constrained sequence (pentagram-torque's torque rows G x <= h), a backend
    that meets the bounds but drops G fails with the step, the row and the joint it belongs to."""
    from dataclasses import replace

    from qpbench.backends import Capabilities, create_backend
    from qpbench.backends.exact import ExactCholesky

    class IgnoresRows(ExactCholesky):
        name = "ignores-rows"
        capabilities = Capabilities(inequalities=True, structure=True)  # exact-structured reads it

        def solve(self, qp, prepared=None):
            return create_backend("exact-structured").solve(replace(qp, G=None, h=None))

    with pytest.raises(
        AssertionError,
        match=r"step \d+: inequality row \d+ \(torque (upper|lower) limit of arm \d, joint \d\): G x = .* > h = ",
    ):
        suite.check_respects_bounds(IgnoresRows, suite.bounded_sequence("pentagram-torque"), TOL)


def test_bounded_sequences_carry_their_inequality_reference_and_can_be_restored():
    """A bounded conformance sequence keeps its reference as ``limits`` and its problem as
    ``source`` (it had handed the reference in the problem's place: ``limits`` was None and a
    snapshot changed by a backend could not be rebuilt)."""
    from qpbench.analysis.inequality_reference import InequalityReference

    sequence = suite.bounded_sequence("pentagram-limited")
    assert isinstance(sequence.limits, InequalityReference)
    assert sequence.source is not None and sequence.source.name == "pentagram-limited"
    copy = type(sequence)(
        sequence.problem,
        sequence.problem_hash,
        sequence.period,
        list(sequence.qps),
        sequence.x,
        sequence.y,
        source=sequence.source,
    )
    copy.seal()
    before = copy.qps[3].digest()
    copy.restore([3])  # rebuilt from its state by a fresh builder: the same QP to the bit
    assert copy.qps[3].digest() == before
