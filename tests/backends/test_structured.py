"""``exact-structured`` gives the exact KKT solution from the scheme's structure, on every
built-in problem and on large sparse teams, and its cost grows linearly with the team."""

import time

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.backends import Dimensions, create_backend
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.spec.problem import builtin_problem_names, load_problem

# (the limited problems have bounds: their per-arm solve is checked in test_limits.py; a soft task
# has no equality, so no y to compare)
PROBLEMS = [
    name
    for name in builtin_problem_names()
    if name != "pentagram-noisy"
    and not name.endswith("-limited")
    and getattr(load_problem(name).limits, "task", "hard") == "hard"
]


@pytest.mark.parametrize("name", PROBLEMS)
def test_matches_the_full_kkt_solution(name):
    """Relative agreement 1e-10 (primal and duals) with the LU of the whole KKT matrix: both are
    direct methods, so anything above round-off (~1e-13 here) would be an error in the algebra."""
    sequence = recorded_sequence(name, 120)
    backend = create_backend("exact-structured")
    backend.setup(Dimensions.of(sequence.qps[0], sequence.period), sequence.qps[0])
    for k, qp in enumerate(sequence.qps):
        sol = backend.solve(qp)
        assert "fallback" not in sol.extras
        x_ref, y_ref = sequence.x[k], sequence.y[k]
        assert np.abs(sol.x - x_ref).max() <= 1e-10 * max(1.0, np.abs(x_ref).max())
        assert np.abs(sol.y_eq - y_ref).max() <= 1e-10 * max(1.0, np.abs(y_ref).max())


@pytest.mark.parametrize(
    "overrides",
    [
        ["arms.count=256", "topology.pinned=[1, 256]"],
        ["arms.count=200", 'topology.graph="random-geometric"', "topology.radius=0.2", "seed=4"],
        [
            "arms.count=6",
            'arms.robot=["ur5", "three-axis", "ur5", "three-axis", "ur5", "three-axis"]',
            'path.kind="circle"',
            "path.centre=[0.1, -0.1, 0.08]",
            "path.radius=0.05",
            "path.omega=0.6",
            "arms.base_rpy=[0, 0, 0]",
            "arms.offset=[0.05, 0.1, 0.0]",
        ],
    ],
    ids=["grid-256 (sparse L+V)", "random-geometric-200", "mixed UR5 and three-axis"],
)
def test_matches_on_large_and_mixed_teams(overrides):
    problem = load_problem("swarm", overrides)
    inst = instantiate(problem)
    rng = np.random.default_rng(0)
    qp, _ = inst.builder.build(0.3, inst.q0, rng.uniform(-0.3, 0.3, inst.q0.size))
    structured = create_backend("exact-structured")
    structured.setup(Dimensions.of(qp), qp)
    sol = structured.solve(qp)
    lu = create_backend("exact-lu")
    ref = lu.solve(qp, lu.prepare(qp))
    # On large grids L + V is ill-conditioned (cond ~ 1e3-1e4), and a forward error of
    # ~cond x 1e-16 per unit is all any direct method can promise: agreement to
    # 1e-12 cond(L+V). The structured solve never forms A A' (whose condition is the square),
    # so its residual is the smallest: below 1e-11 relative, against ~1e-10 for the others.
    cond = np.linalg.cond(problem_topology(problem).consensus)
    assert np.abs(sol.x - ref.x).max() <= 1e-12 * cond * max(1.0, np.abs(ref.x).max())
    assert qp.equality_residual(sol.x) <= 1e-11 * max(1.0, np.abs(qp.b).max())


def test_falls_back_without_structure():
    qp = recorded_sequence("pentagram", 5).qps[2]
    bare = type(qp)(P=qp.P, q=qp.q, A=qp.A, b=qp.b)
    sol = create_backend("exact-structured").solve(bare)
    assert sol.extras["fallback"].startswith("exact")
    np.testing.assert_allclose(sol.x, create_backend("exact").solve(qp).x, rtol=1e-12, atol=1e-12)


def test_cost_grows_linearly_with_the_team():
    """A generous complexity check (not a time bound): from 64 to 1024 arms on a grid, the
    median per-step time of exact-structured grows with an exponent below 1.5 (the benchmark
    reports the fitted value; a dense KKT factorisation would grow as s^3)."""
    sizes, times = [64, 256, 1024], []
    for s in sizes:
        problem = load_problem("swarm", [f"arms.count={s}"])
        inst = instantiate(problem)
        qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0)
        backend = create_backend("exact-structured")
        backend.setup(Dimensions.of(qp), qp)
        samples = []
        for _ in range(15):
            start = time.perf_counter_ns()
            backend.solve(qp)
            samples.append(time.perf_counter_ns() - start)
        times.append(np.median(samples))
    exponent = np.polyfit(np.log(sizes), np.log(times), 1)[0]
    assert exponent < 1.5, (sizes, times, exponent)


@pytest.mark.parametrize("count, m", [(1, 3), (8, 3), (20, 4), (300, 3), (7, 1)])
def test_arm_solves_agree_with_numpy(count, m):
    """The compiled per-arm step (J_i J_i' Cholesky solves on arms of mixed joint counts, then
    u_i = r1_i - J_i' v_i) agrees with numpy.linalg.solve on each block to 1e-14 cond(J_i J_i')
    relative (both are backward stable: their forward errors are a few ulps times the
    condition number), and reports a singular block (a Jacobian that lost every direction) by
    returning False."""
    from qpbench.backends.structured import _arm_solves

    rng = np.random.default_rng(count)
    sizes = rng.integers(m, m + 4, size=count)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    Js = [rng.normal(size=(m, n)) for n in sizes]
    stacked = np.concatenate([J.ravel() for J in Js])
    r1, W = rng.normal(size=offsets[-1]), rng.normal(size=(count, m))
    u, V = np.empty_like(r1), np.empty((count, m))
    assert _arm_solves(stacked, offsets, r1, W, u, V)
    for i, J in enumerate(Js):
        block = slice(offsets[i], offsets[i + 1])
        v = np.linalg.solve(J @ J.T, J @ r1[block] - W[i])
        tolerance = 1e-14 * np.linalg.cond(J @ J.T)
        np.testing.assert_allclose(V[i], v, rtol=0, atol=tolerance * np.abs(v).max())
        expected = r1[block] - J.T @ v
        np.testing.assert_allclose(u[block], expected, rtol=0, atol=tolerance * np.abs(expected).max())
    stacked[m * offsets[count // 2] : m * offsets[count // 2 + 1]] = 0.0
    assert not _arm_solves(stacked, offsets, r1, W, u, V)
    stacked[0] = np.nan
    assert not _arm_solves(stacked, offsets, r1, W, u, V)


@pytest.mark.parametrize("name", ["qpsolvers:piqp", "qpsolvers:osqp", "osqp", "clarabel", "proxsuite-sparse"])
def test_sparse_snapshots_reach_sparse_solvers(name):
    """A sparse team's CSC snapshots go to the sparse interfaces as they are (qpsolvers' and the
    native ones) and the solutions agree with exact-structured to 1e-5 relative: the solvers'
    tolerances (1e-8 absolute residuals) on x* of order 10 rad/s^2."""
    problem = load_problem("swarm", ["arms.count=36"])
    inst = instantiate(problem)
    rng = np.random.default_rng(1)
    qps = [inst.builder.build(0.001 * k, inst.q0, rng.uniform(-0.1, 0.1, inst.q0.size), k)[0] for k in range(3)]
    assert qps[0].is_sparse
    reference = create_backend("exact-structured")
    reference.setup(Dimensions.of(qps[0], 0.001), qps[0])
    settings = {
        "qpsolvers:piqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
        "qpsolvers:osqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "check_dualgap": False, "max_iter": 100000},
        "osqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "check_dualgap": False, "max_iter": 100000},
        "clarabel": {},
        "proxsuite-sparse": {"eps_abs": 1e-9, "eps_rel": 0.0},
    }[name]
    backend = create_backend(name, **settings)
    backend.setup(Dimensions.of(qps[0], 0.001), qps[0])
    from qpbench.backends import guarded_solve

    for qp in qps:
        sol = guarded_solve(backend, qp)
        assert sol.ok, sol.reason
        x_ref = reference.solve(qp).x
        assert np.abs(sol.x - x_ref).max() <= 1e-5 * max(1.0, np.abs(x_ref).max())
