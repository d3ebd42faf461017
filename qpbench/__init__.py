"""qpbench: benchmarks for solvers of time-varying quadratic programs.

The reference problem is the multi-manipulator collaboration scheme (10) of "A Collaboration
Scheme for Controlling Multi-Manipulator System: A Game-Theoretic Perspective", built every
control step from the arms' live kinematics (see ``SCHEME.md`` for the formulation).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("qpbench")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

from .errors import (  # noqa: E402
    ProblemFileError,
    QPBenchError,
    RobotDescriptionError,
    TopologyError,
    UnknownBackendError,
    UnreachableTargetError,
)
from .qp import QPSnapshot, SchemeStructure  # noqa: E402

__all__ = [
    "__version__",
    "QPSnapshot",
    "SchemeStructure",
    "QPBenchError",
    "ProblemFileError",
    "RobotDescriptionError",
    "TopologyError",
    "UnknownBackendError",
    "UnreachableTargetError",
]
