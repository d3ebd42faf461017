"""Collision rows between arms (qpbench.model.collision): the row's derivative against coal's
distances, the invariance of the margin in closed loop, every QP backend against the reference on
the coupled sequence, the rows' coupling of two arms in the export, best-response's negotiation
against the reference, the neighbours' effect on the converged answer, and the section's errors."""

from __future__ import annotations

import tomllib
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from qpbench import load_problem
from qpbench.analysis.collision import binding_steps, check_trajectory, state_violation
from qpbench.analysis.inequality_reference import inequality_reference
from qpbench.analysis.metrics import verdict_columns
from qpbench.analysis.violations import COLLISION
from qpbench.apps.export import export_sequence, load_step
from qpbench.backends import Dimensions, create_backend
from qpbench.core.errors import ProblemFileError
from qpbench.engine.simulate import rollout
from qpbench.model.collision import CollisionStructure, couples_arms
from qpbench.model.instance import instantiate
from qpbench.spec.problem import problem_from_dict

#: steps of the handover run: the collision rows start to bind near step 700 (1.4 s)
STEPS = 1000


@pytest.fixture(scope="module")
def handover():
    """The handover problem, its instance and a DAQP closed loop of its first STEPS steps, with
    the QPs of every 20th step from 700 on."""
    problem = load_problem("handover")
    inst = instantiate(problem)
    qps = []
    run = rollout(
        problem,
        create_backend("qpsolvers:daqp"),
        instance=inst,
        steps=STEPS,
        on_qp=lambda qp: qps.append(qp) if qp.step >= 700 and qp.step % 20 == 0 else None,
    )
    return problem, inst, run, qps


@pytest.fixture(scope="module")
def coupled(handover):
    """The coupled sequence of the closed loop and its inequality reference."""
    _, _, _, qps = handover
    return qps, inequality_reference(qps)


@pytest.fixture(scope="module")
def approaching():
    """Coupled steps without a closed loop: the handover's start with the arms of its closest
    capsule pair driven towards each other (``qd`` along minus the distance's gradient, at
    several speeds), so that the damper binds at once; and their inequality reference."""
    problem = load_problem("handover")
    inst = instantiate(problem)
    avoidance = inst.builder.limits.collision
    rng = np.random.default_rng(5)
    qps = []
    for k in range(6):  # the start, and five configurations within 0.02 rad of it
        q = inst.q0 + (rng.uniform(-0.02, 0.02, inst.q0.size) if k else 0.0)
        g = avoidance.gradient(q)[int(np.argmin(avoidance.distances(q)))]
        qps.append(inst.builder.build(0.0, q, -0.95 * g / (g @ g), k)[0])  # closing at 0.95 m/s
    ref = inequality_reference(qps)
    # the steps whose reference is certified (at 0.95 m/s the acceleration limits can just stop
    # the approach: a faster one is infeasible)
    kept = [k for k, status in enumerate(ref.status) if status == "solved"]
    assert len(kept) >= 4, ref.status
    qps = [qps[k] for k in kept]
    return inst, qps, inequality_reference(qps)


def test_the_row_is_the_derivative_of_the_coal_distance(approaching):
    inst = approaching[0]
    avoidance = inst.builder.limits.collision
    rng = np.random.default_rng(11)
    for _ in range(3):
        q = inst.q0 + rng.uniform(-0.1, 0.1, inst.q0.size)
        D = avoidance.gradient(q)
        step = 1e-6
        numeric = np.empty_like(D)
        for j in range(q.size):
            e = np.zeros(q.size)
            e[j] = step
            numeric[:, j] = (avoidance.distances(q + e) - avoidance.distances(q - e)) / (2 * step)
        assert np.max(np.abs(D - numeric)) < 1e-6, np.max(np.abs(D - numeric))
        # each row touches the columns of its two arms only
        for r, (a, b, _, _) in enumerate(avoidance.pairs):
            others = np.ones(q.size, dtype=bool)
            for arm in (a, b):
                others[avoidance.offsets[arm] : avoidance.offsets[arm + 1]] = False
            assert not np.any(D[r, others])


def test_h_is_the_discrete_damper_of_the_distance():
    """``h = kp e + kd u + (ebar - 2 e + e_prev) / tau^2`` from three coal distances, and ``-G`` the
    gradient at the coasting configuration."""
    problem = load_problem("handover")
    inst = instantiate(problem)
    run = rollout(problem, create_backend("qpsolvers:daqp"), instance=inst, steps=40)
    avoidance = inst.builder.limits.collision
    k = 30
    q, qd = run.q[k], run.qd[k]
    tau, kp, kd, ds = avoidance.period, avoidance.stiffness, avoidance.damping, avoidance.margin
    rows = avoidance.rows(q, qd)
    e, e_prev, ebar = (avoidance.distances(x) - ds for x in (q, q - tau * qd, q + tau * qd))
    np.testing.assert_allclose(rows.h, kp * e + kd * (e - e_prev) / tau + (ebar - 2 * e + e_prev) / tau**2, atol=1e-9)
    np.testing.assert_allclose(-rows.G, avoidance.gradient(q + tau * qd), atol=1e-12)
    # the predicted next distance matches the closed loop's: the remainder is of order tau^4
    nxt = avoidance.distances(run.q[k + 1])
    predicted = ebar + ds - tau**2 * (rows.G @ run.qdd[k])
    assert np.max(np.abs(nxt - predicted)) < 1e-9


def test_the_rows_of_many_arms_are_built_sparse_never_dense():
    """The rows' gradient was formed as a dense R x N array (twice: D and -D), ``8 R N`` bytes:
    at 1000 arms 95 275 x 6000, 4.6 GB and minutes a step. Now only its ``R (n_a + n_b)``
    entries: the memory traced while a step's sparse rows are built (their entries, CSR and CSC
    forms, and the batched product's temporaries: about 700 bytes a row) stays below half of one
    dense R x N array (a 60-arm swarm: 8 N = 2880 bytes a row), and the rows are the dense
    form's (the pattern of each row, its two arms)."""
    swarm = [
        "arms.count=60",
        'limits.apply=["acceleration"]',
        'limits.task="soft"',
        "limits.weight=1000.0",
        "collision.margin=0.05",
        "time.duration=0.01",
    ]
    problem = load_problem("swarm", swarm)
    inst = instantiate(problem)
    avoidance = inst.builder.limits.collision
    q, qd = inst.q0, np.full_like(inst.q0, 0.01)
    rows = avoidance.rows(q, qd, sparse=True)
    R, N = avoidance.count, avoidance.N
    assert R > 100 and rows.G.shape == (R, N)
    assert rows.G.nnz == avoidance.pattern().nnz
    np.testing.assert_array_equal(rows.G.toarray(), avoidance.rows(q, qd).G)
    np.testing.assert_array_equal(-rows.G.toarray(), avoidance.gradient(q + avoidance.period * qd))
    tracemalloc.start()
    try:
        avoidance.rows(q, qd, sparse=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * R * N / 2, (peak, 8 * R * N)


@pytest.mark.slow
def test_the_margin_holds_over_the_closed_loop_and_the_rows_bind(handover):
    problem, inst, run, _ = handover
    assert run.status == "solved", run.reason
    avoidance = inst.builder.limits.collision
    check = check_trajectory(avoidance, run.q, problem.collision.tolerance)
    assert check.violation is None
    assert check.minimum >= avoidance.margin - problem.collision.tolerance
    assert check.minimum < avoidance.margin + 2e-3  # the arms come to the margin: the rows bind
    binds = binding_steps(avoidance, run.q[600:], run.qd[600:], run.qdd[600:])
    assert binds.mean() > 0.2


@pytest.mark.slow
def test_without_the_rows_the_check_fails_with_step_pair_and_amount(handover):
    problem, inst, _, _ = handover
    avoidance = inst.builder.limits.collision
    free = load_problem("handover", ["collision.margin=0.001"])  # rows that never bind before 0.001 m
    run = rollout(free, create_backend("qpsolvers:daqp"), steps=STEPS)
    check = check_trajectory(avoidance, run.q, problem.collision.tolerance)
    assert check.minimum < avoidance.margin - 0.01
    assert check.violation is not None and check.violation.startswith("step ")
    assert (
        "arm 2 body" in check.violation and "arm 3 body" in check.violation and "inside the margin" in check.violation
    )
    k = int(check.violation.split()[1].rstrip(":"))
    assert state_violation(avoidance, run.q[k], problem.collision.tolerance, k) is not None
    assert state_violation(avoidance, run.q[0], problem.collision.tolerance, 0) is None


class Dropping(type(create_backend("daqp"))):
    """DAQP handed each step without its collision rows."""

    def prepare(self, qp):
        return super().prepare(replace(qp, G=None, h=None))

    def solve(self, qp, prepared=None):
        return super().solve(replace(qp, G=None, h=None), prepared)


@pytest.mark.slow
def test_the_closed_loop_fails_a_backend_that_drops_the_rows():
    problem = load_problem("handover")
    run = rollout(problem, Dropping(), steps=STEPS)
    assert run.status == "failed"
    assert "checked by the closed loop" in run.reason and "step " in run.reason


def test_rows_couple_two_arms_in_the_snapshot_and_the_export(approaching, tmp_path):
    _, qps, _ = approaching
    problem = load_problem("handover")
    qp = qps[0]
    assert couples_arms(qp) and isinstance(qp.structure, CollisionStructure)
    offsets = qp.structure.offsets
    G = np.asarray(qp.G)
    arms_per_row = [
        sum(bool(np.any(G[r, offsets[i] : offsets[i + 1]])) for i in range(len(offsets) - 1)) for r in range(G.shape[0])
    ]
    assert set(arms_per_row) == {2}
    # the rows' pattern is the structure's (fixed for the run)
    pattern = qp.structure.row_pattern().toarray() != 0
    assert np.all(pattern[G != 0])
    export_sequence(problem, tmp_path, steps=3)
    exported = load_step(tmp_path, 3)
    Ge = np.asarray(exported.G)
    assert Ge.shape == G.shape
    for r in range(Ge.shape[0]):
        touched = [i for i in range(len(offsets) - 1) if np.any(Ge[r, offsets[i] : offsets[i + 1]])]
        assert len(touched) == 2


@pytest.mark.slow
def test_the_reference_sees_collision_rows_active(coupled):
    qps, ref = coupled
    assert all(s == "solved" for s in ref.status)
    assert ref.active_ineq.any(axis=1).sum() >= 5


TIGHT = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "check_dualgap": False, "max_iter": 100000},
    "clarabel": {"tol_feas": 1e-10, "tol_gap_abs": 1e-10, "tol_gap_rel": 0.0},
    "proxsuite": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "qpsolvers:daqp": {"primal_tol": 1e-9, "dual_tol": 1e-9},
    "daqp": {"primal_tol": 1e-9, "dual_tol": 1e-9},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "eps_duality_gap_abs": 1e-9, "eps_duality_gap_rel": 0.0},
    "qpalm": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "qpsolvers:piqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
}


def _agrees(name: str, qps, ref) -> None:
    backend = create_backend(name, **TIGHT[name])
    backend.setup(Dimensions.of(qps[0], 0.002), qps[0])
    for k, qp in enumerate(qps):
        sol = backend.solve(qp, backend.prepare(qp))
        assert sol.ok, (name, qp.step, sol.reason)
        error = np.max(np.abs(sol.x - ref.x[k])) / max(1.0, np.max(np.abs(ref.x[k])))
        assert error <= 1e-6, (name, qp.step, error)


@pytest.mark.parametrize("name", sorted(TIGHT))
def test_every_qp_backend_solves_coupled_steps_like_the_reference(name, approaching):
    _, qps, ref = approaching
    assert ref.active_ineq.any(axis=1).all()  # a collision row binds on every step
    _agrees(name, qps, ref)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TIGHT))
def test_every_qp_backend_solves_the_closed_loops_coupled_sequence_like_the_reference(name, coupled):
    _agrees(name, *coupled)


def test_exact_structured_is_not_applicable_with_the_reason():
    run = rollout(load_problem("handover"), create_backend("exact-structured"), steps=5)
    assert run.status == "not-applicable"
    assert "couple two arms" in run.reason and "coupled_rows is false" in run.reason


@pytest.mark.slow
def test_best_response_converges_to_the_reference_on_the_coupled_steps(handover):
    """On consecutive steps (the negotiation warm from the last), with enough consensus rounds for
    the targets to converge, best-response's answer is the reference's to 1e-9."""
    problem, inst, run, _ = handover
    qps = []
    rollout(
        problem,
        create_backend("qpsolvers:daqp"),
        instance=instantiate(problem),
        steps=830,
        on_qp=lambda qp: qps.append(qp) if qp.step >= 800 else None,
    )
    ref = inequality_reference(qps)
    assert ref.active_ineq.any()
    for settings in ({}, {"compiled": False}):
        backend = create_backend("best-response", channel={"rounds": 400}, **settings)
        backend.setup(Dimensions.of(qps[0], 0.002), qps[0])
        for k, qp in enumerate(qps):
            sol = backend.solve(qp, backend.prepare(qp))
            assert sol.ok, sol.reason
            error = np.max(np.abs(sol.x - ref.x[k])) / max(1.0, np.max(np.abs(ref.x[k])))
            assert error <= 1e-9, (settings, qp.step, error)
            assert sol.extras["kkt_violation"] <= 1e-9


def test_best_response_matches_the_reference_on_coupled_steps(approaching):
    _, qps, ref = approaching
    for k, qp in enumerate(qps):  # each step on its own (a fresh negotiation, cold multipliers)
        backend = create_backend("best-response", channel={"rounds": 400})
        backend.setup(Dimensions.of(qp, 0.002), qp)
        sol = backend.solve(qp, backend.prepare(qp))
        assert sol.ok, sol.reason
        error = np.max(np.abs(sol.x - ref.x[k])) / max(1.0, np.max(np.abs(ref.x[k])))
        assert error <= 1e-9, (k, error)
        assert sol.extras["dual_rounds"] >= 2  # the rows were negotiated, not found inactive


def test_the_converged_answer_depends_on_the_neighbour_through_the_rows(approaching):
    """At convergence the arms of an active row answer differently than without the row (the
    uncoupled problem), and an arm outside every active row answers as without the rows: the
    coupling graph matters at the equilibrium, not only in the transient."""
    _, qps, ref = approaching
    backend = create_backend("best-response", channel={"rounds": 400})
    uncoupled = create_backend("best-response", channel={"rounds": 400})
    k = 2
    qp = qps[k]
    free = replace(qp, G=None, h=None)  # the same step without its rows
    backend.setup(Dimensions.of(qp, 0.002), qp)
    uncoupled.setup(Dimensions.of(free, 0.002), free)
    x = backend.solve(qp).x
    x_free = uncoupled.solve(free).x
    offsets = qp.structure.offsets
    rows = np.flatnonzero(ref.active_ineq[k])
    active_arms = {int(a) for r in rows for a in qp.structure.collision_pairs[r, :2]}
    for i in range(len(offsets) - 1):
        gap = np.max(np.abs(x[offsets[i] : offsets[i + 1]] - x_free[offsets[i] : offsets[i + 1]]))
        if i in active_arms:
            assert gap > 1e-3, (i, gap)
        else:
            assert gap < 1e-9, (i, gap)


@pytest.mark.parametrize(
    "override, field, words",
    [
        ("collision.margin=-0.1", "collision.margin", "positive"),
        ("collision.radius=0", "collision.radius", "positive"),
        ("collision.links=[0, 3]", "collision.links", "body numbers in 1..6"),
        ("collision.links=[3, 3]", "collision.links", "distinct"),
        ("collision.damping=5000", "collision.damping", "below 1"),
        ("collision.pairs='all'", "collision.pairs", "neighbours"),
        ("collision.pairs=[[1, 1]]", "collision.pairs[1]", "two different arm numbers"),
        ("collision.pairs=[[1, 2], [2, 1]]", "collision.pairs[2]", "given twice"),
        ("collision.extra=1", "collision.extra", "unknown key"),
    ],
)
def test_bad_collision_settings_name_the_field(override, field, words):
    with pytest.raises(ProblemFileError) as info:
        load_problem("handover", [override])
    assert info.value.field == field and words in str(info.value), str(info.value)


def test_collision_needs_limits_and_a_start_outside_the_margin(tmp_path):
    raw = tomllib.loads((Path(__file__).parents[2] / "problems" / "handover.toml").read_text())
    raw.pop("limits")
    with pytest.raises(ProblemFileError, match="needs a \\[limits\\] section"):
        problem_from_dict(raw, "handover without limits")
    with pytest.raises(ProblemFileError, match="cannot start there: arm 2 body .* within the margin 0.2 m"):
        instantiate(load_problem("handover", ["collision.margin=0.2"]))


#: the handover with its margin just inside the start's closest pair (0.09947 m): the arms approach
#: from the start, so a backend that drops the rows passes the margin within 300 steps
NEAR = ["collision.margin=0.0994"]


@pytest.mark.parametrize("latency", ["none", "fixed"])
def test_the_margin_is_checked_in_every_loop_mode_and_named_by_the_verdict(latency):
    """The collision margin is one of the loop's checks in the ideal loop (a pass stops the
    rollout) and under ``[realtime]`` (recorded every step; the verdict names it with its size,
    pair, step and cause), and the recorded amount is the margin minus the least capsule distance
    recomputed here from the recorded state."""
    realtime = [] if latency == "none" else ['realtime.latency="fixed"', "realtime.delay_steps=1"]
    problem = load_problem("handover", NEAR + realtime)
    run = rollout(problem, Dropping(), steps=300)
    row = verdict_columns(run, 0.0, problem.metrics.success_error)
    tolerance = problem.collision.tolerance
    if latency == "none":
        assert run.status == "failed" and "collision margin" in run.reason and "inside the margin" in run.reason
    else:
        assert run.status == "solved"  # the real-time loop records, the verdict judges
        assert row["verdict"] == "degraded", row["verdict_reason"]
        assert row["verdict_reason"].startswith("collision margin passed")
        assert "cause: the pipeline's delayed command" in row["verdict_reason"]
    k = int(np.argmax(np.where(run.violation_kind == COLLISION, run.violation_abs, -np.inf)))
    avoidance = instantiate(problem).builder.limits.collision
    least = float(avoidance.distances(run.q[k]).min())
    assert run.violation_abs[k] == pytest.approx(avoidance.margin - least, abs=1e-12)
    assert avoidance.margin - least > tolerance
