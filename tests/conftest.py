"""Shared fixtures: closed-loop rollouts of the built-in problems, run once per test session, and
the built pentagram problem (``pentagram``: the problem and its instance, once per module)."""

from __future__ import annotations

import pytest
from shared import SharedResults
from threadpoolctl import threadpool_limits

from qpbench.backends import create_backend
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

# One BLAS thread per test process: the QPs here are small, and with two pytest-xdist workers on
# two cores a multi-threaded BLAS only oversubscribes them (the CLI does the same with --threads).
_LIMITS = threadpool_limits(limits=1)


#: Test files whose first tests compile the same family of numba kernels (tens of seconds from an
#: empty cache), or build the same module-scoped runs: each family on one xdist worker
#: (``--dist loadgroup``, pyproject.toml), so that a fresh clone compiles it once, not once per
#: worker. A group is a small share of the suite, so the workers stay balanced.
COMPILE_GROUPS = {
    "tests/backends/test_distributed.py": "distributed",
    "tests/backends/test_distributed_bounds.py": "distributed",
    "tests/model/test_collision.py": "distributed",
    "tests/backends/test_neural.py": "neural",
    "tests/backends/test_neural_fb.py": "neural",
    "tests/model/test_limits.py": "bounded",
    "tests/model/test_torque.py": "bounded",
    # the shared closed loops of pentagram-fast, point-to-point-cell, pentagram-payload and
    # pentagram-torque (tests/shared.py) run the bounded kernels too: made on the same worker
    "tests/analysis/test_binding.py": "bounded",
}


def pytest_collection_modifyitems(items):
    """Each test of a :data:`COMPILE_GROUPS` file in its family's xdist group."""
    for item in items:
        group = COMPILE_GROUPS.get(item.nodeid.split("::", 1)[0])
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="module")
def pentagram():
    """The built-in pentagram problem and its instance (arms, builder, start), built once per
    module (a module that needs another duration defines its own)."""
    problem = load_problem("pentagram")
    return problem, instantiate(problem)


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    """Reference sequences cached by the CLI go to a temporary directory, not the user's."""
    import os

    os.environ["QPBENCH_CACHE"] = str(tmp_path_factory.mktemp("qpbench-cache"))


@pytest.fixture(scope="session")
def shared_results(request, tmp_path_factory) -> SharedResults:
    """The session's expensive deterministic results (``tests/shared.py``): under pytest-xdist in
    the directory the workers share (the parent of each worker's basetemp), else in-process."""
    if not hasattr(request.config, "workerinput"):
        return SharedResults(None)
    root = tmp_path_factory.getbasetemp().parent / "shared-results"
    root.mkdir(exist_ok=True)
    return SharedResults(root)


@pytest.fixture(scope="session")
def pentagram_run():
    """The full 20 s pentagram with the exact backend (omega = 0.2, the paper's JDF weight)."""
    problem = load_problem("pentagram")
    return problem, rollout(problem, create_backend("exact"))


@pytest.fixture(scope="session")
def pentagram_no_jdf_run():
    """The same run with the JDF term switched off (omega = 0)."""
    problem = load_problem("pentagram", ["gains.omega=0"])
    return problem, rollout(problem, create_backend("exact"))


@pytest.fixture(scope="session")
def point_to_point_run():
    problem = load_problem("point-to-point")
    return problem, rollout(problem, create_backend("exact"))
