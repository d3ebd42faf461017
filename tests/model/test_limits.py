"""Joint limits (qpbench.model.limits): the conversion, the [limits] section, the limited QPs, the exact
per-arm bounded solve against the reference, and whole closed-loop runs that respect the limits.

Tolerances: the conversions are exact for the integrator (proofs in qpbench.model.joint_limits), so a
closed loop whose solver meets each bound to round-off keeps every joint within its limits to
round-off; ``LIMIT_TOL = 1e-9`` (rad, rad/s, rad/s^2) leaves room for the accumulated rounding of
20001 steps and nothing more. The exact per-arm solve must agree with the reference to 1e-9
relative (the issue's bar); iterative solvers at tolerances of 1e-9 in their own terms are held to
the conformance suite's 1e-6 relative.
"""

from __future__ import annotations

import numpy as np
import pytest

from qpbench.analysis.inequality_reference import (
    ACTIVE_SET,
    INTERIOR_POINT_LADDER,
    KKT_TOLERANCE,
    POLISHED,
    inequality_reference,
    kkt_error,
    kkt_scale,
)
from qpbench.analysis.violations import check_bounded_sequence
from qpbench.backends import Backend, Capabilities, Solution, create_backend
from qpbench.core.errors import ProblemFileError
from qpbench.core.qp import QPSnapshot
from qpbench.core.robot import description_from_table, load_builtin_robot
from qpbench.engine.replay import ReferenceSequence, replay
from qpbench.engine.simulate import rollout
from qpbench.model.joint_limits import invariance_rate
from qpbench.model.limits import PositionLimit, VelocityLimit
from qpbench.spec.limits import position_gains_problem
from qpbench.spec.problem import load_problem

LIMIT_TOL = 1e-9
#: the names a step file's reference may come from (qpbench.analysis.inequality_reference)
SOLVES = {f"{name} ({settings['tol_feas']:g})" for name, settings in INTERIOR_POINT_LADDER} | {ACTIVE_SET[0], POLISHED}
TAU = 0.001


@pytest.fixture(scope="module")
def pentagram_limited():
    """The shipped pentagram-limited (hard task), in full, with exact-structured; its QPs kept."""
    problem = load_problem("pentagram-limited")
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    return problem, run, qps


@pytest.fixture(scope="module")
def point_to_point_limited():
    problem = load_problem("point-to-point-limited")
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    return problem, run, qps


def binding_share(run, qps) -> float:
    """The share of steps at which the applied acceleration sits on a bound of its QP."""
    active = [
        np.any((qp.ub - x <= 1e-9 * np.maximum(1, np.abs(qp.ub))) | (x - qp.lb <= 1e-9 * np.maximum(1, np.abs(qp.lb))))
        for qp, x in zip(qps, run.qdd)
    ]
    return float(np.mean(active))


# ---------------------------------------------------------------- the conversion


def test_position_conversion_is_the_documented_formula():
    limit = PositionLimit(np.array([-1.0]), np.array([2.0]), 25.0, 10.0)
    lb, ub = limit.bounds(np.array([1.5]), np.array([0.3]))
    assert ub[0] == pytest.approx(25 * (2.0 - 1.5) - 10 * 0.3)
    assert lb[0] == pytest.approx(25 * (-1.0 - 1.5) - 10 * 0.3)


@pytest.mark.parametrize("kp, kd", [(25.0, 10.0), (100.0, 20.0), (4.0, 5.0)])
def test_position_bound_keeps_the_joint_within_its_limit_under_the_integrator(kp, kd):
    """The discrete-time proof of PositionLimit: driving at the upper bound every step (the
    worst case), or anywhere below it, never passes q_max; with the invariant qd <= beta (q_max - q)."""
    assert position_gains_problem(kp, kd, TAU) is None
    beta = invariance_rate(kp, kd, TAU)
    limit = PositionLimit(np.array([-np.inf]), np.array([2.0]), kp, kd)
    rng = np.random.default_rng(3)
    for trial in range(5):
        q, qd = np.array([1.0 + 0.9 * rng.random()]), np.zeros(1)
        worst = -np.inf
        for _ in range(3000):
            _, ub = limit.bounds(q, qd)
            x = ub if trial == 0 or rng.random() < 0.7 else ub - 5 * rng.random()
            qd = qd + TAU * x
            q = q + TAU * qd
            worst = max(worst, float(q[0]))
            assert qd[0] <= beta * (2.0 - q[0]) + 1e-12
        assert worst <= 2.0 + 1e-12


def test_velocity_bound_is_exact_for_the_integrator():
    limit = VelocityLimit(np.array([0.6]), 1.0 / TAU)
    qd = np.array([0.0])
    for _ in range(100):
        _, ub = limit.bounds(None, qd)
        qd = qd + TAU * ub
        assert qd[0] <= 0.6 + 1e-15
    assert qd[0] == pytest.approx(0.6)


def test_gains_without_the_guarantee_are_named():
    assert "below 1" in position_gains_problem(25.0, 2000.0, TAU)
    assert "critically damped" in position_gains_problem(100.0, 1.0, TAU)


# ---------------------------------------------------------------- robot and problem files


def test_robot_limits_from_the_files():
    ur5 = load_builtin_robot("ur5").joint_limits()
    assert np.allclose(ur5["position_upper"], 2 * np.pi) and np.allclose(ur5["velocity"], np.pi)
    three = load_builtin_robot("three-axis").joint_limits()
    assert three["acceleration"].shape == (3,)


URDF = """<robot name="one">
  <link name="base"/><link name="l1"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.25" effort="1" velocity="0.75"/></joint>
</robot>"""


def test_urdf_robot_takes_its_limits_from_the_urdf(tmp_path):
    (tmp_path / "one.urdf").write_text(URDF)
    robot = description_from_table(
        {"urdf": "one.urdf", "ee_frame": "l1", "limits": {"acceleration": [4.0]}}, "one", "test", tmp_path
    )
    limits = robot.joint_limits()
    assert limits["position_lower"][0] == -1.5 and limits["position_upper"][0] == 1.25
    assert limits["velocity"][0] == 0.75 and limits["acceleration"][0] == 4.0


@pytest.mark.parametrize(
    "override, field, words",
    [
        ("limits.overrides=[{joint = 3, position_upper = 7.0}]", "limits.overrides[1].position_upper", "not narrower"),
        ("limits.overrides=[{joint = 9, velocity = 1.0}]", "limits.overrides[1].joint", "1..6"),
        ("limits.position_damping=1.0", "limits.position_damping", "critically damped"),
        ("limits.velocity_gain=5000.0", "limits.velocity_gain", "at most 1"),
        ('limits.apply=["torque-ish"]', "limits.apply", "distinct names"),
        ("limits.weight=3.0", "limits.weight", "soft"),
        ("limits.bogus=1", "limits.bogus", "unknown key"),
    ],
)
def test_bad_limits_section_names_the_field(override, field, words):
    with pytest.raises(ProblemFileError) as err:
        load_problem("pentagram-limited", [override])
    assert f"field '{field}'" in str(err.value) and words in str(err.value)


def test_soft_task_needs_its_weight():
    with pytest.raises(ProblemFileError, match="limits.weight"):
        load_problem("pentagram-limited", ['limits.task="soft"'])


# ---------------------------------------------------------------- the limited QPs and their solves


def test_soft_form_is_the_per_arm_penalty(point_to_point_limited):
    """P = I + w Jb'Jb is block diagonal (the arms stay split) and q = c - w Jb' M^-1 b."""
    problem, _, qps = point_to_point_limited
    qp = qps[100]
    st = qp.structure
    w = problem.resolved["limits"]["weight"]
    assert qp.A is None and st.task == "soft" and st.weight == w
    offsets = st.offsets
    for i, J in enumerate(st.jacobians):
        a, b = offsets[i], offsets[i + 1]
        assert np.allclose(qp.P[a:b, a:b], np.eye(b - a) + w * J.T @ J)
        assert np.all(qp.P[a:b, b:] == 0)
    x = create_backend("exact-structured").solve(qp).x
    # the task residual is M times the per-arm residual
    r = np.concatenate([J @ x[offsets[i] : offsets[i + 1]] for i, J in enumerate(st.jacobians)]) - st.task_rhs
    assert np.allclose(st.task_A @ x - st.task_b, np.kron(st.consensus, np.eye(3)) @ r, atol=1e-9)


def window(qps, start, count):
    return qps[start : start + count]


def with_reference(problem, qps: list[QPSnapshot], ref, period: float | None = None) -> ReferenceSequence:
    """``qps`` (of ``problem``, ``period`` s apart: the problem's period by default) with the
    reference ``ref`` computed for them (``inequality_reference``): what :func:`replay` computes for
    a plain list, handed to it instead of computed again for every backend."""
    period = problem.period if period is None else period
    return ReferenceSequence(problem.name, problem.hash, period, qps, ref.x, ref.y_eq, source=problem, limits=ref)


@pytest.fixture(scope="module")
def bounded_windows(pentagram_limited, point_to_point_limited):
    """Two bounded sequences with active-set changes: the pentagram where the elbow reaches its
    limit (step 1769), and the start of the limited point-to-point; with their references."""
    seqs = {
        "pentagram-limited": window(pentagram_limited[2], 1740, 60),
        "point-to-point-limited": window(point_to_point_limited[2], 0, 60),
    }
    return {name: (qps, inequality_reference(qps)) for name, qps in seqs.items()}


def test_reference_records_active_sets_and_agreement(bounded_windows):
    for name, (_qps, ref) in bounded_windows.items():
        assert ref.status.count("infeasible") == 0
        assert np.any(ref.active_set_size > 0), name
        assert ref.active_set_changes.sum() > 0, name
        assert np.nanmax(ref.disagreement) < 1e-6, name


def test_exact_structured_agrees_with_the_reference_to_1e_9(bounded_windows):
    for name, (qps, ref) in bounded_windows.items():
        result = replay(create_backend("exact-structured"), with_reference(load_problem(name), qps, ref))
        assert all(s == "solved" for s in result.status)
        errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
        assert max(errors) <= 1e-9, name
        # its duals satisfy the KKT conditions of the bounded QP
        assert np.nanmax(result.metrics["dual_residual"] / np.maximum(1, [np.max(np.abs(qp.q)) for qp in qps])) < 1e-9


TIGHT = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "check_dualgap": False, "max_iter": 100000},
    "clarabel": {"tol_feas": 1e-10, "tol_gap_abs": 1e-10, "tol_gap_rel": 0.0},
    "proxsuite": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "proxsuite-sparse": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "qpsolvers:daqp": {"primal_tol": 1e-9, "dual_tol": 1e-9},
    # the native backends: DAQP's active set is exact to its tolerances; PIQP with qpsolvers:piqp's;
    # QPALM with a relative 1e-9 besides (solvers/high-accuracy.toml says why 0 cannot be met); their
    # cold starts on these windows: test_backends.py::test_warm_start_pays_on_a_bounded_sequence
    "daqp": {"primal_tol": 1e-9, "dual_tol": 1e-9},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "piqp-sparse": {
        "format": "sparse",
        "eps_abs": 1e-9,
        "eps_rel": 0.0,
        "eps_duality_gap_abs": 1e-9,
        "eps_duality_gap_rel": 0.0,
    },
    "qpalm": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "qpsolvers:piqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "qpsolvers:quadprog": {},
    "cvxpy": {"solver": "CLARABEL", "solver_options": {"tol_feas": 1e-10, "tol_gap_abs": 1e-10, "tol_gap_rel": 0.0}},
}


def backend_name(key: str) -> str:
    """The backend of a :data:`TIGHT` key (``piqp-sparse`` is ``piqp`` with its sparse solver)."""
    return "piqp" if key == "piqp-sparse" else key


@pytest.mark.parametrize("backend", sorted(TIGHT))
def test_every_inequality_backend_agrees_with_the_reference(backend, bounded_windows):
    for name, (qps, ref) in bounded_windows.items():
        result = replay(
            create_backend(backend_name(backend), **TIGHT[backend]), with_reference(load_problem(name), qps, ref)
        )
        assert all(s == "solved" for s in result.status), (name, set(result.reasons))
        errors = [np.max(np.abs(sol.x - x)) / max(1.0, np.max(np.abs(x))) for sol, x in zip(result.solutions, ref.x)]
        assert max(errors) <= 1e-6, (name, max(errors))
        assert np.nanmax(result.metrics["bound_violation"]) <= 1e-6


class DropsBounds(Backend):
    """A backend that ignores bounds: the equality-constrained solution of the same QP."""

    name = "drops-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        inner = QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b)
        return create_backend("exact").solve(inner)


def test_a_backend_that_ignores_bounds_is_caught(bounded_windows):
    qps, _ = bounded_windows["pentagram-limited"]
    problems = check_bounded_sequence(DropsBounds(), qps)
    assert problems, "the bound-ignoring backend passed"
    assert "upper bound" in problems[0] and "joint 3)" in problems[0] and problems[0].startswith("step ")
    assert check_bounded_sequence(create_backend("exact-structured"), qps) == []


def test_backends_without_inequalities_are_not_applicable(bounded_windows):
    problem = load_problem("point-to-point-limited")
    for name in ("exact", "ntznn"):
        run = rollout(problem, create_backend(name), steps=5)
        assert run.status == "not-applicable" and "inequalities" in run.reason
        result = replay(create_backend(name), bounded_windows["point-to-point-limited"][0][:3])
        assert set(result.status) == {"not-applicable"}


def test_an_infeasible_hard_step_is_reported_infeasible(pentagram_limited):
    """Arm 1's joints all held at zero acceleration while its task asks it to move: no x meets
    both; exact-structured and both reference solvers say so."""
    qp = pentagram_limited[2][1780]
    lb, ub = qp.lb.copy(), qp.ub.copy()
    lb[:6] = ub[:6] = 0.0
    bad = QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b, lb=lb, ub=ub, step=qp.step, structure=qp.structure)
    sol = create_backend("exact-structured").solve(bad)
    assert sol.status == "infeasible" and "arm(s) [1]" in sol.reason
    assert inequality_reference([bad]).status == ["infeasible"]


# ---------------------------------------------------------------- whole closed-loop runs


def test_pentagram_limited_binds_and_keeps_the_limit_by_redundancy(pentagram_limited):
    problem, run, qps = pentagram_limited
    assert run.completed
    share = binding_share(run, qps)
    assert share >= 0.05, share
    elbow = run.q[:, 2::6]
    assert elbow.max() <= 2.0 + LIMIT_TOL and elbow.max() > 2.0 - 1e-3  # reaches it, never passes it
    assert np.abs(run.qd).max() <= np.pi + LIMIT_TOL
    assert np.abs(run.qdd).max() <= 15.0 + LIMIT_TOL
    # the hard task holds: tracking after the transient as without the limit (a few micrometres)
    assert run.tracking_error[run.t >= 2.0].max() < 1e-5


def test_point_to_point_limited_respects_speed_and_acceleration(point_to_point_limited):
    problem, run, qps = point_to_point_limited
    assert run.completed
    assert binding_share(run, qps) >= 0.05
    assert np.abs(run.qd).max() <= 0.6 + LIMIT_TOL
    assert np.abs(run.qdd).max() <= 3.0 + LIMIT_TOL
    assert run.tracking_error[-1].max() <= problem.resolved["metrics"]["success_error"]


def test_another_bounded_solver_in_closed_loop_respects_the_limits():
    problem = load_problem("point-to-point-limited")
    run = rollout(problem, create_backend("qpsolvers:daqp", primal_tol=1e-12, dual_tol=1e-12))
    assert run.completed
    assert np.abs(run.qd).max() <= 0.6 + 1e-9 and np.abs(run.qdd).max() <= 3.0 + 1e-9


# ---------------------------------------------------------------- metrics


def test_accuracy_rank_ties_solvers_within_the_tolerance():
    import pandas as pd

    from qpbench.analysis.metrics import RANK_TOLERANCE
    from qpbench.report.run import _rank

    frame = pd.DataFrame(
        {"success_rate": [1.0, 1.0, 1.0, 1.0, 1.0, 0.5], "error": [1e-13, 3e-12, 1e-6, np.nan, 2e-10, 1e-15]}
    )
    # within the tolerance: tied; NaN last among equal success rates; fewer solved steps after
    assert list(_rank(frame, "error", tolerance=RANK_TOLERANCE)) == [1, 1, 4, 5, 1, 6]


def test_open_loop_on_a_limited_problem_labels_ranks_and_measures_violations():
    from qpbench.engine.harness import open_loop
    from qpbench.engine.solver_config import SolverEntry
    from qpbench.report.run import open_loop_table

    problem = load_problem("point-to-point-limited")
    entries = [
        SolverEntry(name, name, settings)
        for name, settings in (
            ("exact-structured", {}),
            ("qpsolvers:daqp", TIGHT["qpsolvers:daqp"]),
            ("osqp", {"eps_abs": 1e-3, "eps_rel": 1e-3}),
            ("exact", {}),
            ("ntznn", {}),
        )
    ]
    runs = open_loop(problem, entries, steps=60)
    table = open_loop_table(problem, runs).set_index("solver")
    assert (table.loc[["exact", "ntznn"], "status"] == "not-applicable").all()
    assert table.loc["exact-structured", "rank_accuracy"] == table.loc["qpsolvers:daqp", "rank_accuracy"] == 1
    loose = table.loc[["osqp (warm)", "osqp (cold)"]]
    assert (loose["primal_error_rel_max"] > 1e-6).all() and (loose["rank_accuracy"] > 1).all()
    assert table.loc["exact-structured", "bound_violation_max"] <= 1e-12
    assert (loose["bound_violation_max"] > table.loc["exact-structured", "bound_violation_max"]).all()
    assert table.loc["exact-structured", "task_residual_max"] > 0  # the soft task gives way to the limits


# ---------------------------------------------------------------- export


def test_step_files_carry_bounds_and_the_reference(tmp_path):
    import qpsolvers

    from qpbench.apps.export import export_sequence, load_reference, step_file

    export_sequence(load_problem("point-to-point-limited"), tmp_path / "limited", steps=20)
    for k in (0, 20):
        problem = qpsolvers.Problem.load(str(tmp_path / "limited" / step_file(k)))  # still qpsolvers' format
        assert problem.lb is not None and problem.ub is not None and problem.A is None
        ref = load_reference(tmp_path / "limited", k)
        # solved means certified: the step's own KKT error, recomputed here from the file, meets the bound
        assert str(ref["status"]) == "solved" and ref["active_box"].shape == problem.lb.shape
        assert str(ref["solver"]) in SOLVES and float(ref["kkt_error"]) <= float(ref["kkt_bound"])
        qp = QPSnapshot.from_qpsolvers(problem)
        assert kkt_error(qp, Solution(ref["x"], y_box=ref["y_box"])) <= KKT_TOLERANCE * kkt_scale(qp)
        assert np.count_nonzero(ref["active_box"]) > 0  # the acceleration limit binds at the start
        sol = qpsolvers.solve_problem(problem, solver="daqp")
        assert np.max(np.abs(sol.x - ref["x"])) <= 1e-9 * max(1, np.max(np.abs(ref["x"])))
        assert np.all(ref["active_box"][ref["x"] >= problem.ub - 1e-9] == 1)
    export_sequence(load_problem("three-axis-circle"), tmp_path / "plain", steps=3)
    ref = load_reference(tmp_path / "plain", 3)
    problem = qpsolvers.Problem.load(str(tmp_path / "plain" / step_file(3)))
    x = qpsolvers.solve_problem(problem, solver="quadprog").x
    assert str(ref["solver"]) == "exact-lu" and np.max(np.abs(x - ref["x"])) < 1e-10
    assert ref["y_eq"].shape == problem.b.shape and not np.any(ref["active_box"])


# ---------------------------------------------------------------- infeasibility


def test_an_infeasible_hard_task_is_a_recorded_outcome_and_solvers_are_scored():
    """The three-axis arm (n = m = 3) with its shoulder stopped at -0.6 rad (it starts at -0.92 and
    peaks at -0.56), which the circle passes:
    the hard task has no redundancy to hold the limit, so the closed loop meets an infeasible step,
    records it, and the reference certifies it."""
    from qpbench.analysis.infeasibility import outcome, score

    problem = load_problem(
        "three-axis-circle",
        ["time.duration=3.0", 'limits.apply=["position"]', "limits.overrides=[{joint = 2, position_upper = -0.6}]"],
    )
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    # (its start already is: the circle asks ~100 rad/s^2 of resting arms, more than the conversion
    # allows any joint 25 (q_max - q) from its limit)
    assert run.status == "infeasible" and f"step {run.failed_step}" in run.reason
    step = qps[-1]
    assert step.step == run.failed_step
    assert inequality_reference([step]).status == ["infeasible"]
    outcomes = {}
    for name, settings in (("exact-structured", {}), ("osqp", {}), ("clarabel", {}), ("qpsolvers:daqp", {})):
        backend = create_backend(name, **settings)
        outcomes[name] = outcome(backend.solve(step, backend.prepare(step)))
    assert outcomes["exact-structured"] == outcomes["osqp"] == outcomes["clarabel"] == "detected"
    assert outcomes["qpsolvers:daqp"] == "failed"  # qpsolvers reports "found no solution" only
    table = score([(step, DropsBounds().solve(step))])
    assert table["wrong-point"] == 1 and "bound" in table["wrong_point_example"]


# ---------------------------------------------------------------- the projection neural network


def test_projection_network_converges_to_the_bounded_solution_of_a_fixed_qp():
    """pdnn (Zhang-Wang projection network) held on one bounded QP (one UR5, elbow on its limit)
    converges to the exact solution, active bound included: its equilibrium is the QP's KKT point."""
    from qpbench.backends import Dimensions

    problem = load_problem("pentagram-limited", ["arms.count=1", "topology.pinned=[1]"])
    qps: list[QPSnapshot] = []
    rollout(problem, create_backend("exact-structured"), steps=1900, on_qp=qps.append)
    qp = qps[-1]
    exact = create_backend("exact-structured").solve(qp)
    assert exact.extras["active_set_size"] == 1
    network = create_backend("pdnn", gamma=1e4, substeps=100)
    network.setup(Dimensions.of(qp, 1e-3), qp)
    errors = [np.max(np.abs(network.solve(qp).x - exact.x)) for _ in range(1000)]
    assert errors[0] > 1.0 and errors[-1] <= 1e-9 * max(1.0, np.max(np.abs(exact.x)))
    sol = network.solve(qp)
    assert np.allclose(sol.y_box, exact.y_box, atol=1e-6) and np.allclose(sol.y_eq, exact.y_eq, atol=1e-6)


def test_projection_network_refuses_general_inequalities():
    qp = QPSnapshot(P=np.eye(2), q=np.ones(2), G=np.ones((1, 2)), h=np.zeros(1))
    assert create_backend("pdnn").solve(qp).status == "failed"
