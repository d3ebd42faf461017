"""qpbench: benchmarks for solvers of time-varying quadratic programs.

The reference problem is the multi-manipulator collaboration scheme (10) of "A Collaboration
Scheme for Controlling Multi-Manipulator System: A Game-Theoretic Perspective", built every
control step from the arms' live kinematics (docs/scheme.md derives the formulation).

The public API is what this module exports, in five groups (``qpbench.__all__``):

- **the problem**: :func:`load_problem` (a built-in name or a problem file, with ``--set``-style
  overrides), :func:`builtin_problem_names`, :class:`Problem`;
- **a run**: :func:`run` (the problem, the solvers, the loop modes; what ``qpbench run`` does) and
  its result :class:`RunResult` (the rollouts, the summary table, the verdict);
- **the backends**: the base class :class:`Backend` with what it declares and receives
  (:class:`Capabilities`, :class:`Dimensions`, :class:`RunSettings`, :class:`QPSnapshot`,
  :class:`SchemeStructure`) and returns (:class:`Solution`, the statuses :data:`SOLVED`,
  :data:`FAILED`, :data:`DIVERGED`), and the registry (:func:`create_backend`,
  :func:`available_backends`);
- **export**: :func:`export_sequence` (a problem's QPs as files), :func:`load_step`,
  :func:`rebuild_step`;
- **conformance**: :func:`run_conformance` (the checks ``qpbench conformance`` runs on a backend);

and the errors (:class:`QPBenchError` and the subclasses below). Everything else lives under its
layer's name (``qpbench.engine.simulate.rollout``, ``qpbench.engine.replay.replay``,
``qpbench.apps.orchestrate.execute``, ...): usable, but not the promised surface.
"""

import warnings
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
    # the problem
    "load_problem": "qpbench.spec.problem",
    "builtin_problem_names": "qpbench.spec.problem",
    "Problem": "qpbench.spec.problem",
    # a run and its result
    "run": "qpbench.apps.orchestrate",
    "RunResult": "qpbench.apps.orchestrate",
    # the backends: the base, what it receives and returns, the registry
    "Backend": "qpbench.backends",
    "Capabilities": "qpbench.backends",
    "Dimensions": "qpbench.backends",
    "RunSettings": "qpbench.backends.base",
    "QPSnapshot": "qpbench.core.qp",
    "SchemeStructure": "qpbench.core.structure",
    "Solution": "qpbench.backends",
    "SOLVED": "qpbench.backends",
    "FAILED": "qpbench.backends",
    "DIVERGED": "qpbench.backends",
    "create_backend": "qpbench.backends",
    "available_backends": "qpbench.backends",
    # export
    "export_sequence": "qpbench.apps.export",
    "load_step": "qpbench.apps.export",
    "rebuild_step": "qpbench.apps.export",
    # conformance
    "run_conformance": "qpbench.apps.testing.runner",
}


#: Names the top level exported before the API above, now under their layer's name: still
#: resolved, with a DeprecationWarning naming the new home, until the README's examples use it.
_MOVED = {
    "execute": "qpbench.apps.orchestrate",
    "RunSpec": "qpbench.apps.orchestrate",
    "rollout": "qpbench.engine.simulate",
    "Rollout": "qpbench.engine.simulate",
    "replay": "qpbench.engine.replay",
    "reference_sequence": "qpbench.engine.replay",
    "ReferenceSequence": "qpbench.engine.replay",
    "ReplayResult": "qpbench.engine.replay",
    "recorded_sequence": "qpbench.apps.testing.conformance",
    "load_solver_config": "qpbench.engine.solver_config",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None and name in _MOVED:
        warnings.warn(
            f"qpbench.{name} is not part of the public API; use {_MOVED[name]}.{name}", DeprecationWarning, stacklevel=2
        )
        return getattr(import_module(_MOVED[name]), name)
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
