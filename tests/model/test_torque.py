"""Torque limits (qpbench.model.torque_limits): the rows G x <= h are the inverse dynamics, the [limits]
section is validated, the structured exact backend's per-arm solve with torque rows agrees with the
reference, every inequality backend takes G through its own API, and pentagram-torque binds.

Tolerances: the exact per-arm solve is held to 1e-9 relative to the reference (the issue's bar;
both are exact to round-off, about 1e-13 here); iterative solvers at 1e-9 in their own terms to
the conformance suite's 1e-6. Torques are compared to 1e-9 relative (N m): the rows are pinocchio's
CRBA and RNEA, which agree with its one-pass RNEA to round-off. A torque row counts as active where
``|tau_j| >= tau_max_j (1 - 1e-9)``.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from shared import computation
from test_limits import TIGHT, backend_name, with_reference

from qpbench.analysis.inequality_reference import inequality_reference
from qpbench.analysis.violations import check_bounded_sequence
from qpbench.backends import Capabilities, create_backend
from qpbench.backends.exact import ExactCholesky
from qpbench.core.dynamics import TeamDynamics
from qpbench.core.errors import ProblemFileError
from qpbench.core.qp import QPSnapshot
from qpbench.engine.replay import replay
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

ACTIVE_TOL = 1e-9


@computation("torque_records")
def _torque_records():
    """The shipped pentagram-torque in full with exact-structured (computed once per session,
    ``tests/shared.py``): its records, the QPs the default tests read (steps 50, 100 and 4000 and
    those of :func:`torque_sequences`) by step, and the steps and reference of each sequence."""
    problem = load_problem("pentagram-torque")
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    windows = {"onset": torque_window(run, problem, len(qps)), "every-25th": range(0, len(qps), 25)}
    sequences = {name: (list(steps), inequality_reference([qps[k] for k in steps])) for name, steps in windows.items()}
    kept = {50, 100, 4000}.union(*windows.values())
    return run, {k: qps[k] for k in sorted(kept)}, sequences


@pytest.fixture(scope="module")
def torque_records(shared_results):
    run, qps, sequences = shared_results.get("torque_records")
    assert all(qp.frozen and qp.tampered() is None for qp in qps.values())  # (frozen again when loaded)
    return run, qps, sequences


@pytest.fixture(scope="module")
def pentagram_torque(torque_records):
    """The shipped pentagram-torque in full with exact-structured, its QPs kept (by step: those the
    tests read)."""
    run, qps, _ = torque_records
    return load_problem("pentagram-torque"), run, qps


def applied_torques(problem, run) -> tuple[np.ndarray, np.ndarray]:
    """``tau = M(q) qdd + n(q, qd)`` of every step (RNEA, independent of the QP's rows) and the
    problem's ``tau_max`` per stacked joint."""
    inst = instantiate(problem)
    dyn = TeamDynamics(inst.arms)
    tau = np.array([dyn.inverse_dynamics(q, qd, qdd) for q, qd, qdd in zip(run.q, run.qd, run.qdd)])
    return tau, inst.builder.limits.torque.limit


def test_rows_are_the_inverse_dynamics(pentagram_torque):
    """G x - h is tau - tau_max on the upper rows and -tau - tau_max on the lower ones, for any x,
    with tau from RNEA; G is block diagonal per arm; the sparse rows equal the dense ones."""
    problem, _, qps = pentagram_torque
    qp = qps[4000]
    inst = instantiate(problem)
    dyn = TeamDynamics(inst.arms)
    torque = inst.builder.limits.torque
    st = qp.structure
    x = np.random.default_rng(1).normal(size=qp.n)
    tau = dyn.inverse_dynamics(qp.q_state, qp.qd_state, x)
    expected = np.where(st.torque_side > 0, tau[st.torque_joint], -tau[st.torque_joint]) - st.torque_limit
    np.testing.assert_allclose(qp.G @ x - qp.h, expected, rtol=1e-9, atol=1e-9)
    assert qp.n_ineq == 2 * qp.n  # every UR5 joint is torque limited: two one-sided rows each
    for i in range(st.arms):
        rows = slice(st.ineq_offsets[i], st.ineq_offsets[i + 1])
        outside = np.ones(qp.n, dtype=bool)
        outside[st.offsets[i] : st.offsets[i + 1]] = False
        assert not np.any(qp.G[rows][:, outside])
    sparse = torque.rows(qp.q_state, qp.qd_state, sparse=True)
    np.testing.assert_array_equal(sparse.G.toarray(), qp.G)
    np.testing.assert_array_equal(sparse.h, qp.h)


def test_torque_limits_from_the_robot_overrides_and_scale():
    problem = load_problem("pentagram-torque")
    limits = instantiate(problem).builder.limits.torque.limit.reshape(8, 6)
    expected = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])  # the UR5's ratings (robots/ur5.toml)
    for narrowed in problem.resolved["limits"]["overrides"]:
        expected[narrowed["joint"] - 1] = narrowed["torque"]
    assert expected[1] == 31.9 and expected[2] == 16.4
    np.testing.assert_array_equal(limits, np.tile(expected, (8, 1)))
    scaled = load_problem("pentagram-torque", ["limits.torque_scale=0.5"])
    np.testing.assert_array_equal(instantiate(scaled).builder.limits.torque.limit.reshape(8, 6)[0], 0.5 * expected)


@pytest.mark.parametrize(
    "override, field, words",
    [
        ('limits.torque="yes"', "limits.torque", "true or false"),
        ("limits.torque_scale=-1.0", "limits.torque_scale", "positive"),
        ("limits.overrides=[{joint = 3, torque = 200.0}]", "limits.overrides[1].torque", "not narrower"),
        ("limits.overrides=[{joint = 3, torque = -1.0}]", "limits.overrides[1].torque", "positive"),
    ],
)
def test_bad_torque_settings_name_the_field(override, field, words):
    with pytest.raises(ProblemFileError) as err:
        load_problem("pentagram-torque", [override])
    assert f"field '{field}'" in str(err.value) and words in str(err.value)


def test_torque_settings_need_torque_true():
    with pytest.raises(ProblemFileError, match="limits.torque_scale.*torque = true"):
        load_problem("pentagram-limited", ["limits.torque_scale=2.0"])
    with pytest.raises(ProblemFileError, match=r"limits.overrides\[1\].torque.*torque = true"):
        load_problem("pentagram-limited", ["limits.overrides=[{joint = 3, torque = 10.0}]"])
    with pytest.raises(ProblemFileError, match="limits.apply.*non-empty"):
        load_problem("pentagram-limited", ["limits.apply=[]"])
    # torque limits alone (no bounds) are a valid section
    alone = load_problem("pentagram-torque", ["limits.apply=[]"])
    qp, _ = instantiate(alone).builder.build(0.0, *_rest(alone))
    assert alone.resolved["limits"]["apply"] == [] and qp.lb is None and qp.ub is None and qp.G is not None


def _rest(problem):
    inst = instantiate(problem)
    return inst.q0, np.zeros_like(inst.q0)


ROBOT = """
[robots.bare]
convention = "standard"
{rows}
[robots.bare.limits]
{limits}
"""
ROW = '[[robots.bare.rows]]\na = {a}\nalpha = 0.0\nd = 0.0\njoint = "revolute"\n{mass}\n'


@pytest.mark.parametrize(
    "mass, limits, words",
    [
        ("mass = 1.0\ncom = [-0.1, 0.0, 0.0]\ninertia = [0.001, 0.001, 0.001, 0.0, 0.0, 0.0]", "", "no torque limits"),
        ("", "torque = [5.0, 5.0, 5.0, 5.0]", "inertial parameters"),
    ],
)
def test_robots_without_torque_limits_or_inertias_are_named(tmp_path, mass, limits, words):
    rows = "".join(ROW.format(a=0.2, mass=mass) for _ in range(4))
    text = _problem_text()
    text = text[: text.index("overrides = [")]  # an override would give the joint a torque limit
    text = text.replace('robot = "ur5"', 'robot = "bare"') + ROBOT.format(rows=rows, limits=limits)
    path = tmp_path / "bare.toml"
    path.write_text(text)
    with pytest.raises(ProblemFileError) as err:
        load_problem(str(path))
    assert "field 'limits.torque'" in str(err.value) and words in str(err.value) and "bare" in str(err.value)


def _problem_text() -> str:
    """A small torque-limited problem file (the pentagram's first second, two arms)."""
    import importlib.resources

    text = (importlib.resources.files("qpbench.problems") / "pentagram-torque.toml").read_text()
    return text.replace("count = 8", "count = 2").replace("pinned = [1, 6]", "pinned = [1]")


# ---------------------------------------------------------------- the solves against the reference


def torque_window(run, problem, steps: int, before: int = 30, count: int = 120) -> range:
    """The steps around the first torque row entering the active set of the run (of ``steps``)."""
    tau, limit = applied_torques(problem, run)
    active = np.abs(tau) >= limit * (1 - ACTIVE_TOL)
    first = int(np.argmax(np.any(active[1:], axis=1) & ~np.any(active[:-1], axis=1))) + 1
    start = max(0, first - before)
    return range(start, min(start + count, steps))


#: the spacing (steps) of each sequence's QPs
STRIDE = {"onset": 1, "every-25th": 25}


@pytest.fixture(scope="module")
def torque_sequences(torque_records):
    """Two windows with the reference: the first binding of a torque row after the start, and the
    whole run every 25th step (large changes between consecutive QPs: a harder warm start)."""
    _, qps, sequences = torque_records
    return {name: ([qps[k] for k in steps], ref) for name, (steps, ref) in sequences.items()}


def replay_sequence(backend, name: str, qps: list[QPSnapshot], ref):
    """``replay(backend, qps)`` with the sequence's reference handed over (not computed again)."""
    problem = load_problem("pentagram-torque")
    return replay(backend, with_reference(problem, qps, ref, STRIDE[name] * problem.period))


def test_reference_sees_torque_rows_enter_and_leave(torque_sequences):
    for name, (_, ref) in torque_sequences.items():
        assert ref.status.count("infeasible") == 0, name
        assert np.any(ref.active_ineq), name
        assert ref.active_set_changes.sum() > 0, name
        assert np.nanmax(ref.disagreement) < 1e-6, name


def test_exact_structured_with_torque_rows_agrees_with_the_reference_to_1e_9(torque_sequences):
    for name, (qps, ref) in torque_sequences.items():
        result = replay_sequence(create_backend("exact-structured"), name, qps, ref)
        assert all(s == "solved" for s in result.status), name
        errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
        assert max(errors) <= 1e-9, (name, max(errors))
        # its duals (rows included) satisfy the KKT conditions of the whole QP
        scale = np.maximum(1, [np.max(np.abs(qp.q)) for qp in qps])
        assert np.nanmax(result.metrics["dual_residual"] / scale) < 1e-9
        assert np.nanmax(result.metrics["inequality_violation"]) <= 1e-9
        active = np.array([np.asarray(sol.y_ineq) > 0 for sol in result.solutions])
        np.testing.assert_array_equal(active, ref.active_ineq)


#: ProxQP's default infeasibility tolerance (1e-4) certifies some of these feasible QPs primal
#: infeasible on the every-25th sequence (consecutive QPs 25 ms apart); 1e-12 (as for large teams) does not
ROWS = {"proxsuite": {"eps_primal_inf": 1e-12}, "proxsuite-sparse": {"eps_primal_inf": 1e-12}}


@pytest.mark.parametrize(
    "backend",
    # cvxpy (10 s on these windows) runs with -m slow; the other backends by default
    [pytest.param(b, marks=pytest.mark.slow) if b == "cvxpy" else b for b in sorted(TIGHT)],
)
def test_every_inequality_backend_takes_the_torque_rows(backend, torque_sequences):
    for name, (qps, ref) in torque_sequences.items():
        backend_ = create_backend(backend_name(backend), **TIGHT[backend], **ROWS.get(backend, {}))
        result = replay_sequence(backend_, name, qps, ref)
        assert all(s == "solved" for s in result.status), (name, set(result.reasons))
        errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
        assert max(errors) <= 1e-6, (name, max(errors))
        assert np.nanmax(result.metrics["inequality_violation"]) <= 1e-6 * 150.0  # N m, relative to tau_max


def test_soft_task_with_torque_rows_agrees_with_the_reference():
    """The soft form (P = I + w J'J per arm) with torque rows: the per-arm split still holds."""
    problem = load_problem(
        "point-to-point-limited",
        ["limits.torque=true", "limits.overrides=[{joint = 3, torque = 15.0, velocity = 0.6, acceleration = 3.0}]"],
    )  # the elbows start at up to 14.5 N m and one rises to 16.8 N m in the first 0.3 s without the limit
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), steps=300, on_qp=qps.append)
    assert run.completed
    ref = inequality_reference(qps)
    assert np.any(ref.active_ineq)
    result = replay(create_backend("exact-structured"), with_reference(problem, qps, ref))
    errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
    assert max(errors) <= 1e-9


def test_an_infeasible_torque_step_is_reported_infeasible(pentagram_torque):
    """Arm 2's elbow limited to 0.1 N m while gravity alone asks 16 N m of it, with its joints
    boxed at +-1 rad/s^2: no x meets the rows; exact-structured and the reference say so."""
    qp = pentagram_torque[2][100]
    st = qp.structure
    h = qp.h.copy()
    rows = np.flatnonzero(st.torque_joint == 6 + 2)
    h[rows] = 0.1 - (st.torque_limit[rows] - qp.h[rows])  # tau_max 0.1 N m instead
    lb, ub = qp.lb.copy(), qp.ub.copy()
    lb[6:12], ub[6:12] = -1.0, 1.0
    bad = replace(qp, h=h, lb=lb, ub=ub)
    sol = create_backend("exact-structured").solve(bad)
    assert sol.status == "infeasible" and "arm(s) [2]" in sol.reason
    assert inequality_reference([bad]).status == ["infeasible"]


class DropsTorqueRows(ExactCholesky):
    """A backend that ignores G x <= h (it keeps the bounds: the structured solve without G)."""

    name = "drops-torque-rows"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return create_backend("exact-structured").solve(replace(qp, G=None, h=None))


def test_a_backend_that_ignores_the_torque_rows_is_caught(torque_sequences):
    qps, _ = torque_sequences["onset"]
    problems = check_bounded_sequence(DropsTorqueRows(), qps)
    assert problems, "the row-ignoring backend passed"
    assert problems[0].startswith("step "), problems[0]
    assert re.search(r"inequality row \d+ \(torque (upper|lower) limit of arm \d, joint [23]\)", problems[0]), problems[
        0
    ]
    assert check_bounded_sequence(create_backend("exact-structured"), qps) == []


# ---------------------------------------------------------------- the whole closed-loop run


def test_pentagram_torque_binds_and_holds_the_task(pentagram_torque):
    """The torque rows bind on at least 5 % of the steps (measured from the torques RNEA gives for
    the applied accelerations); no torque ever passes its limit; the hard task holds (tracking
    after the transient as without the limit)."""
    problem, run, qps = pentagram_torque
    assert run.completed
    tau, limit = applied_torques(problem, run)
    assert np.max(np.abs(tau) / limit) <= 1 + ACTIVE_TOL
    binding = np.any(np.abs(tau) >= limit * (1 - ACTIVE_TOL), axis=1)
    assert binding.mean() >= 0.05, binding.mean()
    assert run.tracking_error[run.t >= 2.0].max() < 1e-5
    assert np.abs(run.qdd).max() <= 15.0 + 1e-9


@pytest.mark.slow
def test_exact_structured_agrees_with_the_reference_on_every_step():
    """Every step of the whole pentagram-torque run, replayed in order: 1e-9 against the reference."""
    qps: list[QPSnapshot] = []
    rollout(load_problem("pentagram-torque"), create_backend("exact-structured"), on_qp=qps.append)
    ref = inequality_reference(qps)
    result = replay(create_backend("exact-structured"), qps)
    assert all(s == "solved" for s in result.status)
    errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
    assert max(errors) <= 1e-9, max(errors)


def test_rows_that_couple_arms_are_refused(pentagram_torque):
    """The split needs G block diagonal per arm: a row touching two arms fails the step, named."""
    qp = pentagram_torque[2][50]
    G = qp.G.copy()
    G[0, 6] = 1e-3  # arm 1's first row now touches arm 2's first joint
    sol = create_backend("exact-structured").solve(replace(qp, G=G))
    assert sol.status == "failed" and "not block diagonal per arm" in sol.reason


def test_sparse_torque_rows_give_the_same_solves():
    """The same steps with sparse (CSC) QP matrices: the rows are CSC, the per-arm solve the same."""
    sols = {}
    for fmt in ("dense", "sparse"):
        problem = load_problem("pentagram-torque", [f'simulation.matrix_format="{fmt}"'])
        qps: list[QPSnapshot] = []
        run = rollout(problem, create_backend("exact-structured"), steps=20, on_qp=qps.append)
        assert run.completed
        assert (fmt == "sparse") == hasattr(qps[0].G, "tocsc")
        sols[fmt] = run.qdd
    np.testing.assert_allclose(sols["sparse"], sols["dense"], rtol=0, atol=1e-12)


def test_the_active_rows_metric_counts_the_torque_rows_on_their_limit():
    """``active_rows`` (open-loop metric, the limits report's active-set table) counts the rows of
    ``G x <= h`` at their limit: on pentagram-torque's conformance window the torque rows bind
    for exact-structured, matching the rows its reference leaves active, and no bound does."""
    from qpbench.apps.testing.conformance import bounded_sequence
    from qpbench.engine.replay import replay

    sequence = bounded_sequence("pentagram-torque")
    result = replay(create_backend("exact-structured"), sequence)
    assert set(result.status) == {"solved"}
    rows = np.asarray(result.active_rows)
    assert rows.max() > 0 and np.mean(rows > 0) > 0.05
    for k in (int(np.argmax(rows)), 0):
        qp, x = sequence.qps[k], sequence.x[k]
        on = np.count_nonzero(qp.G @ x >= qp.h - 1e-9 * np.maximum(1.0, np.abs(qp.h)))
        assert rows[k] == on
