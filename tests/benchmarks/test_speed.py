"""pytest-benchmark suite (slow, out of the default run): ``pytest -m slow tests/benchmarks -n 0``.

The same measurements as ``qpbench bench`` in pytest-benchmark's form, each with its baseline
in the same session so that the ratios can be read from one table. Nothing here asserts a time.
"""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.backends import SOLVED, Dimensions, create_backend
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def snapshot():
    return recorded_sequence("pentagram", 200).qps[150]


@pytest.mark.parametrize(
    "name", ["exact", "exact-lu", "exact-structured", "exact-sparse", "osqp", "clarabel", "proxsuite", "ntznn"]
)
def test_per_step_solve(benchmark, snapshot, name):
    backend = create_backend(name)
    backend.setup(Dimensions.of(snapshot, 0.001), snapshot)
    prepared = backend.prepare(snapshot)
    benchmark.group = "pentagram snapshot"
    solution = benchmark(lambda: backend.solve(snapshot, prepared) if prepared is not None else backend.solve(snapshot))
    assert solution.status == SOLVED and solution.x is not None, (name, solution.status, solution.reason)


def test_numpy_kkt_baseline(benchmark, snapshot):
    P, A = np.asarray(snapshot.P), np.asarray(snapshot.A)
    p = A.shape[0]
    K = np.block([[P, A.T], [A, np.zeros((p, p))]])
    rhs = np.concatenate([-snapshot.q, snapshot.b])
    benchmark.group = "pentagram snapshot"
    x = benchmark(np.linalg.solve, K, rhs)
    # LU with partial pivoting is backward stable: the residual is a small multiple of the
    # rounding unit times ||K|| ||x|| (1e-10 leaves four orders of magnitude for the growth factor)
    residual = np.linalg.norm(K @ x - rhs)
    assert residual <= 1e-10 * (np.linalg.norm(K) * np.linalg.norm(x) + np.linalg.norm(rhs))


@pytest.mark.parametrize("arms", [64, 256, 1024])
def test_structured_scaling(benchmark, arms):
    problem = load_problem("swarm", [f"arms.count={arms}", 'simulation.matrix_format="sparse"'])
    inst = instantiate(problem)
    qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0)
    backend = create_backend("exact-structured")
    backend.setup(Dimensions.of(qp), qp)
    benchmark.group = "exact-structured against arms"
    solution = benchmark(backend.solve, qp)
    assert solution.status == SOLVED and solution.x is not None, (arms, solution.reason)


def test_one_second_pentagram_rollout(benchmark):
    problem = load_problem("pentagram", ["time.duration=1.0"])
    instance = instantiate(problem)
    benchmark.group = "rollout"
    run = benchmark.pedantic(
        lambda: rollout(problem, create_backend("exact"), instance=instance), rounds=3, iterations=1
    )
    assert run.completed, (run.status, run.reason)


@pytest.mark.parametrize("arms", [8, 64, 256])
@pytest.mark.parametrize("how", ["team", "per-arm"])
def test_kinematics(benchmark, arms, how):
    """One step's kinematics of every arm: the builder's team model against the arms' own models."""
    inst = instantiate(load_problem("swarm", [f"arms.count={arms}"]))
    builder = inst.builder
    q, qd = inst.q0, np.full(inst.q0.size, 0.1)
    benchmark.group = f"kinematics, {arms} arms"
    if how == "team":
        state = benchmark(builder.team.evaluate, q, qd)
        positions = state.positions
    else:
        pairs = list(zip(inst.arms, builder.split(q), builder.split(qd)))
        states = benchmark(lambda: [arm.evaluate(qi, qdi) for arm, qi, qdi in pairs])
        positions = np.array([state.position for state in states])
    assert positions.shape == (arms, 3) and np.all(np.isfinite(positions))
