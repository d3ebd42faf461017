"""The inequality reference is believed by its own KKT error (qpbench.analysis.inequality_reference):
what a solver printed neither certifies a step nor disputes it."""

from __future__ import annotations

import numpy as np
import pytest

from qpbench.analysis import inequality_reference as reference
from qpbench.analysis.inequality_reference import (
    KKT_TOLERANCE,
    POLISHED,
    StepReference,
    certified,
    inequality_reference,
    judge,
    kkt_parts,
    kkt_scale,
    polish,
)
from qpbench.backends import Solution
from qpbench.core.qp import QPSnapshot

C = np.array([2.0, -0.5, -3.0, 0.25])


def _box(c: np.ndarray = C) -> QPSnapshot:
    """``min 1/2 |x|^2 - c'x`` on ``-1 <= x <= 1`` with a row ``x_0 + x_1 <= 1``: for ``c = C``,
    ``x* = (1, -0.5, -1, 0.25)`` (the clipped ``c``), the upper bound of x_0 and the lower bound of
    x_2 active, the row not (``x_0 + x_1 = 0.5``)."""
    n = c.size
    G = np.zeros((1, n))
    G[0, 0] = G[0, 1] = 1.0
    return QPSnapshot(P=np.eye(n), q=-c, G=G, h=np.array([1.0]), lb=-np.ones(n), ub=np.ones(n))


def test_the_polished_active_set_is_exact_and_certified():
    qp = _box()
    sol = polish(qp, np.array([1, 0, -1, 0], dtype=np.int8), np.zeros(1, dtype=bool))
    np.testing.assert_allclose(sol.x, [1.0, -0.5, -1.0, 0.25], rtol=0, atol=1e-15)
    # the multipliers: P x + q + y_box = 0 gives y_box = c - x on the active bounds, + at the upper one
    np.testing.assert_allclose(sol.y_box, [1.0, 0.0, -2.0, 0.0], rtol=0, atol=1e-15)
    assert certified(qp, sol) and max(kkt_parts(qp, sol)) <= 1e-15


def test_a_wrong_active_set_fails_the_certificate_whatever_it_is_called():
    qp = _box()
    free = polish(qp, np.zeros(4, dtype=np.int8), np.zeros(1, dtype=bool))  # x = c: violates both bounds
    assert free.ok and kkt_parts(qp, free)[0] == pytest.approx(2.0) and not certified(qp, free)
    # the lower bound of x_0 held instead of its upper one: its multiplier y_box_0 = c_0 - x_0 = 3 > 0
    # has the upper bound's sign, which is 2 away: complementarity 6
    wrong = polish(qp, np.array([-1, 0, -1, 0], dtype=np.int8), np.zeros(1, dtype=bool))
    assert kkt_parts(qp, wrong)[2] == pytest.approx(6.0) and not certified(qp, wrong)
    # a negative row multiplier is a dual error, however small the stationarity residual
    negative = Solution(np.array([1.0, -0.5, -1.0, 0.25]), y_box=np.array([2.0, 0, -2.0, 0]), y_ineq=np.array([-1.0]))
    assert kkt_parts(qp, negative)[1] == pytest.approx(1.0)


def test_a_step_is_solved_by_a_certificate_and_disputed_without_one():
    qp = _box()
    exact = polish(qp, np.array([1, 0, -1, 0], dtype=np.int8), np.zeros(1, dtype=bool))
    near = Solution(exact.x + 1e-12, y_box=exact.y_box, y_ineq=exact.y_ineq)
    far = Solution(exact.x + 1e-3, y_box=exact.y_box, y_ineq=exact.y_ineq)
    step = judge(qp, [("a", near), (POLISHED, exact)], True)
    assert step["status"] == "solved" and step["chosen"] == POLISHED and step["kkt_error"] <= step["kkt_bound"]
    assert step["disagreement"] == pytest.approx(1e-12, rel=1e-3)
    assert list(step["active_box"]) == [1, 0, -1, 0] and not step["active_ineq"].any()
    # the only candidate misses its bound: disputed, with its KKT error recorded
    alone = judge(qp, [("a", far)], True)
    assert alone["status"] == "disputed" and alone["kkt_error"] > alone["kkt_bound"] == KKT_TOLERANCE * kkt_scale(qp)
    assert judge(qp, [], True)["status"] == "infeasible"


def test_two_certified_solutions_that_disagree_dispute_the_step():
    """A Hessian with an eigenvalue of 1e-14: x_1 is free to within the KKT bound, so x_1 = 0 and
    x_1 = 1 are both certified, and disagree by 1 (> AGREEMENT)."""
    qp = QPSnapshot(P=np.diag([1.0, 1e-14]), q=np.array([-0.5, 0.0]), lb=-np.full(2, 2.0), ub=np.full(2, 2.0))
    a = Solution(np.array([0.5, 0.0]), y_box=np.zeros(2))
    b = Solution(np.array([0.5, 1.0]), y_box=np.zeros(2))
    assert certified(qp, a) and certified(qp, b)
    step = judge(qp, [("a", a), ("b", b)], True)
    assert step["status"] == "disputed" and step["disagreement"] == pytest.approx(1.0)


def test_an_interior_point_that_stops_short_is_retried_at_the_next_tolerance(monkeypatch):
    """The first rung stopped by a budget of 2 iterations (Clarabel: MaxIterations): the next rung
    solves, and the step is certified."""
    ladder = reference.INTERIOR_POINT_LADDER
    short = (ladder[0][0], {**ladder[0][1], "max_iter": 2})
    monkeypatch.setattr(reference, "INTERIOR_POINT_LADDER", (short, *ladder[1:]))
    qp = _box()
    solver = StepReference()
    ((name, sol),) = solver.interior_point(qp)
    assert name == "clarabel (1e-10)" and certified(qp, sol)
    step = solver.solve(qp)
    assert step["status"] == "solved" and step["kkt_error"] <= 1e-12


def test_the_sequence_records_the_certificate_per_step():
    qps = [_box(), _box(0.1 * C)]
    ref = inequality_reference(qps)
    assert ref.status == ["solved", "solved"] and ref.certified.all()
    assert ref.kkt_error.shape == ref.kkt_bound.shape == (2,)
    again = type(ref).from_arrays(ref.arrays())
    np.testing.assert_array_equal(again.kkt_error, ref.kkt_error)
    assert again.chosen == ref.chosen


def test_a_multiplier_that_is_not_finite_is_never_certified():
    qp = _box()
    exact = polish(qp, np.array([1, 0, -1, 0], dtype=np.int8), np.zeros(1, dtype=bool))
    nan = Solution(exact.x, y_box=np.where(exact.y_box != 0, np.nan, 0.0), y_ineq=exact.y_ineq)
    assert kkt_parts(qp, nan)[1] == np.inf and not certified(qp, nan)
    assert kkt_parts(qp, Solution(exact.x, y_box=exact.y_box)) == (0.0, np.inf, np.inf)  # the row's dual missing


@pytest.mark.slow  # whole sequences: 5001, 2001 and 2001 steps (minutes)
@pytest.mark.parametrize(
    ("name", "steps"), [("point-to-point-limited", None), ("handover", None), ("pentagram-torque", 2000)]
)
def test_every_step_of_the_limited_problems_is_certified(name, steps):
    """The sequences whose reference a solver's status used to dispute (point-to-point-limited step
    20: Clarabel's AlmostSolved at 1e-12) are certified at every step, on any machine whose
    solvers reach the KKT bound (1e-9 relative) at one of their tolerances."""
    from qpbench.engine.replay import reference_sequence
    from qpbench.spec.problem import load_problem

    ref = reference_sequence(load_problem(name), steps=steps).limits
    assert ref.status == ["solved"] * len(ref.status), {k: s for k, s in enumerate(ref.status) if s != "solved"}
    assert ref.certified.all() and np.nanmax(ref.disagreement) <= reference.AGREEMENT
