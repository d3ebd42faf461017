"""Every backend drives the pentagram itself (closed loop, high-accuracy settings), and warm
starts pay on the pentagram's QP sequence."""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.engine.replay import replay
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import load_solver_config
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

ENTRIES = load_solver_config("high-accuracy", "pentagram")
SHORT = 2.5  # s: the default run's horizon, past the 2 s after which the claim is made
ENTRY_PARAMS = [
    pytest.param(
        e,
        marks=pytest.mark.xfail(
            strict=True, reason="GNN lags the moving solution (see test_conformance.py): the arms leave the path"
        ),
    )
    if e.backend == "gnn"
    # cvxpy (its modelling layer, 6 s here) with -m slow, so that the default run stays under four minutes
    else pytest.param(e, marks=pytest.mark.slow)
    if e.backend == "cvxpy"
    else e
    for e in ENTRIES
]


@pytest.fixture(scope="module")
def pentagram_short():
    problem = load_problem("pentagram", [f"time.duration={SHORT}"])
    return problem, instantiate(problem)


def _tracks(problem, instance, entry):
    run = rollout(problem, entry.create(), instance=instance)
    assert run.completed, f"{entry.label}: {run.status} at step {run.failed_step}: {run.reason}"
    assert len(run.t) == problem.steps + 1
    assert run.tracking_error[run.t >= 2.0].max() < 1e-4


@pytest.mark.parametrize("entry", ENTRY_PARAMS, ids=[e.label for e in ENTRIES])
def test_every_backend_tracks_the_pentagram(pentagram_short, entry):
    """Tracking error below 1e-4 m for every arm after the first 2 s, on the first 2.5 s (the
    full 20 s run is test_every_backend_tracks_the_whole_pentagram, marked slow)."""
    _tracks(*pentagram_short, entry)


@pytest.mark.slow
@pytest.mark.parametrize("entry", ENTRY_PARAMS, ids=[e.label for e in ENTRIES])
def test_every_backend_tracks_the_whole_pentagram(pentagram, entry):
    """Tracking error below 1e-4 m for every arm after the first 2 s, the full 20 s."""
    _tracks(*pentagram, entry)


@pytest.mark.parametrize("warm,cold", [("osqp", "osqp-cold"), ("proxsuite", "proxsuite-cold")])
def test_warm_start_takes_fewer_iterations(warm, cold):
    """On the same 2000 QPs, the warm-started solver needs fewer iterations per step on average
    than the cold-started one (both numbers are in the failure message and the benchmark)."""
    entries = {e.label: e for e in ENTRIES}
    sequence = recorded_sequence("pentagram", 2000)
    results = {label: replay(entries[label].create(), sequence) for label in (warm, cold)}
    for result in results.values():
        assert all(status == "solved" for status in result.status)
        assert np.nanmax(result.primal_error_rel) < 1e-6
    mean = {label: float(result.iterations.mean()) for label, result in results.items()}
    # Measured here: OSQP ~50 against ~75 iterations, ProxQP ~8.0 against ~8.2 (its proximal
    # iterations are few either way at these tolerances).
    assert mean[warm] < mean[cold], mean
