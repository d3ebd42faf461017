"""qpbench: benchmarks for solvers of time-varying quadratic programs.

The reference problem is the multi-manipulator collaboration scheme (10) of "A Collaboration
Scheme for Controlling Multi-Manipulator System: A Game-Theoretic Perspective", built every
control step from the arms' live kinematics (see ``SCHEME.md`` for the formulation).
"""

from importlib import import_module

# First, before anything imports numba: its compiled kernels go to the user's cache folder
# (qpbench.core.cachedirs), not beside the sources.
from qpbench.core.cachedirs import configure_numba_cache

configure_numba_cache()

from qpbench.core.errors import (  # noqa: E402 (after the cache folder is set)
    ProblemFileError,
    QPBenchError,
    RobotDescriptionError,
    TopologyError,
    UnknownBackendError,
    UnreachableTargetError,
)
from qpbench.core.version import __version__  # noqa: E402

#: The library's public names, imported on first use (``import qpbench`` stays cheap: it imports
#: neither numpy nor numba): name -> the module that defines it.
_LAZY = {
    "QPSnapshot": "qpbench.core.qp",
    "SchemeStructure": "qpbench.core.structure",
    "load_problem": "qpbench.spec.problem",
    "builtin_problem_names": "qpbench.spec.problem",
    "Problem": "qpbench.spec.problem",
    "create_backend": "qpbench.backends",
    "available_backends": "qpbench.backends",
    "Backend": "qpbench.backends",
    "Capabilities": "qpbench.backends",
    "Dimensions": "qpbench.backends",
    "Solution": "qpbench.backends",
    "SOLVED": "qpbench.backends",
    "FAILED": "qpbench.backends",
    "DIVERGED": "qpbench.backends",
    "load_solver_config": "qpbench.engine.solver_config",
    "run": "qpbench.apps.orchestrate",
    "execute": "qpbench.apps.orchestrate",
    "RunSpec": "qpbench.apps.orchestrate",
    "RunResult": "qpbench.apps.orchestrate",
    "rollout": "qpbench.engine.simulate",
    "Rollout": "qpbench.engine.simulate",
    "replay": "qpbench.engine.replay",
    "reference_sequence": "qpbench.engine.replay",
    "ReferenceSequence": "qpbench.engine.replay",
    "ReplayResult": "qpbench.engine.replay",
    "recorded_sequence": "qpbench.apps.testing.conformance",
    "export_sequence": "qpbench.apps.export",
    "load_step": "qpbench.apps.export",
    "rebuild_step": "qpbench.apps.export",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'qpbench' has no attribute {name!r}")

    value = getattr(import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "__version__",
    "QPBenchError",
    "ProblemFileError",
    "RobotDescriptionError",
    "TopologyError",
    "UnknownBackendError",
    "UnreachableTargetError",
    *_LAZY,
]
