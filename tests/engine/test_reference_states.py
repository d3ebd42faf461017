"""The open loop's reference sequence holds each step's state and exact solution, not its QP
snapshot: its QPs are rebuilt, to the bit, as a replay reaches them."""

import numpy as np

from qpbench.backends import create_backend
from qpbench.engine.replay import RebuiltQPs, reference_backend, reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

STEPS = 30


def test_the_sequence_rebuilds_the_qps_the_reference_loop_met(tmp_path):
    problem = load_problem("pentagram")
    met = []
    backend = create_backend(reference_backend(instantiate(problem).builder))
    rollout(problem, backend, steps=STEPS, on_qp=lambda qp: met.append(qp.digest()), noise=None)
    fresh = reference_sequence(problem, STEPS, tmp_path)
    cached = reference_sequence(problem, STEPS, tmp_path)  # (read from the cache written above)
    for sequence in (fresh, cached):
        assert isinstance(sequence.qps, RebuiltQPs) and len(sequence) == STEPS + 1
        assert [sequence.qps[k].digest() for k in range(STEPS + 1)] == met
    np.testing.assert_array_equal(cached.x, fresh.x)
    # what it holds a step: the state (2 N numbers) and the exact solution (n + p numbers)
    held = fresh.qps.q.nbytes + fresh.qps.qd.nbytes + fresh.x.nbytes + fresh.y.nbytes
    assert held == (STEPS + 1) * 8 * (2 * len(instantiate(problem).q0) + fresh.x.shape[1] + fresh.y.shape[1])
    # a replay is exact on it (the reference solutions fit the rebuilt QPs)
    result = replay(create_backend("exact"), fresh, keep_solutions=False)
    assert all(status == "solved" for status in result.status)
    assert np.nanmax(result.primal_error_rel) < 1e-9  # (two LU factorisations of one KKT system)
