"""pytest-benchmark suite (slow, out of the default run): ``pytest -m slow tests/benchmarks -n 0``.

The same measurements as ``qpbench bench`` in pytest-benchmark's form, each with its baseline
in the same session so that the ratios can be read from one table. Nothing here asserts a time.
"""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.backends import Dimensions, create_backend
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
    benchmark(lambda: backend.solve(snapshot, prepared) if prepared is not None else backend.solve(snapshot))


def test_numpy_kkt_baseline(benchmark, snapshot):
    P, A = np.asarray(snapshot.P), np.asarray(snapshot.A)
    p = A.shape[0]
    K = np.block([[P, A.T], [A, np.zeros((p, p))]])
    rhs = np.concatenate([-snapshot.q, snapshot.b])
    benchmark.group = "pentagram snapshot"
    benchmark(np.linalg.solve, K, rhs)


@pytest.mark.parametrize("arms", [64, 256, 1024])
def test_structured_scaling(benchmark, arms):
    problem = load_problem("swarm", [f"arms.count={arms}", 'simulation.matrix_format="sparse"'])
    inst = instantiate(problem)
    qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0)
    backend = create_backend("exact-structured")
    backend.setup(Dimensions.of(qp), qp)
    benchmark.group = "exact-structured against arms"
    benchmark(backend.solve, qp)


def test_one_second_pentagram_rollout(benchmark):
    problem = load_problem("pentagram", ["time.duration=1.0"])
    instance = instantiate(problem)
    benchmark.group = "rollout"
    benchmark.pedantic(lambda: rollout(problem, create_backend("exact"), instance=instance), rounds=3, iterations=1)


@pytest.mark.parametrize("arms", [8, 64, 256])
@pytest.mark.parametrize("how", ["team", "per-arm"])
def test_kinematics(benchmark, arms, how):
    """One step's kinematics of every arm: the builder's team model against the arms' own models."""
    inst = instantiate(load_problem("swarm", [f"arms.count={arms}"]))
    builder = inst.builder
    q, qd = inst.q0, np.full(inst.q0.size, 0.1)
    benchmark.group = f"kinematics, {arms} arms"
    if how == "team":
        benchmark(builder.team.evaluate, q, qd)
    else:
        pairs = list(zip(inst.arms, builder.split(q), builder.split(qd)))
        benchmark(lambda: [arm.evaluate(qi, qdi) for arm, qi, qdi in pairs])
