"""The interface every solver backend implements, and the guarded call the harness makes.

A backend is created from its settings (keyword arguments), told the problem's dimensions once
(:meth:`Backend.setup`, where allocation and symbolic work belong), then asked for one
:class:`Solution` per QP snapshot (:meth:`Backend.solve`). It may keep state between steps.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..qp import QPSnapshot

#: Statuses a solution may carry.
SOLVED, FAILED, DIVERGED = "solved", "failed", "diverged"


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do, so the harness can skip or label what does not apply."""

    inequalities: bool = False
    warm_start: bool = False
    dynamic: bool = False
    structure: bool = False


@dataclass(frozen=True)
class Dimensions:
    """Sizes of the QPs of a run: variables, equalities, inequalities, and whether they carry
    the scheme's structure."""

    n: int
    n_eq: int
    n_ineq: int = 0
    has_bounds: bool = False

    @classmethod
    def of(cls, qp: QPSnapshot) -> "Dimensions":
        return cls(qp.n, qp.n_eq, qp.n_ineq, qp.lb is not None or qp.ub is not None)


@dataclass
class Solution:
    """What a backend returns for one snapshot.

    ``x`` is the primal solution (rad/s^2 for scheme (10)); ``y_eq`` the equality duals with the
    sign of qpsolvers (``P x + q + A' y_eq = 0``); ``solve_time_ns`` is set by :func:`guarded_solve`
    around :meth:`Backend.solve` alone.
    """

    x: np.ndarray | None
    status: str = SOLVED
    y_eq: np.ndarray | None = None
    y_ineq: np.ndarray | None = None
    y_box: np.ndarray | None = None
    iterations: int | None = None
    solve_time_ns: int = 0
    reason: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == SOLVED


class Backend(ABC):
    """Base class of solver backends.

    Subclasses set :attr:`name` and :attr:`capabilities`, accept their settings as keyword
    arguments, and implement :meth:`solve`. Override :meth:`setup` when work can be done once
    per run (it is called before the first solve and timed apart from the solves).
    """

    name: ClassVar[str] = ""
    capabilities: ClassVar[Capabilities] = Capabilities()

    def __init__(self, **settings: Any) -> None:
        if settings:
            raise TypeError(f"backend {self.name!r} takes no settings, got {sorted(settings)}")
        self.settings: dict[str, Any] = {}
        self.dims: Dimensions | None = None

    def setup(self, dims: Dimensions) -> None:
        """Prepare for QPs of these dimensions (called once per run, outside the timed solve)."""
        self.dims = dims

    @abstractmethod
    def solve(self, qp: QPSnapshot) -> Solution:
        """Solve one snapshot; must not modify it."""

    def version(self) -> str:
        """Version string of the solver behind this backend (for ``run.json``)."""
        from .. import __version__

        return __version__


def guarded_solve(backend: Backend, qp: QPSnapshot) -> Solution:
    """Call ``backend.solve(qp)``, timing it with ``time.perf_counter_ns`` and never raising.

    An exception or a ``None`` result gives a ``failed`` solution with the reason; a primal with
    NaN or inf gives a ``diverged`` one. The time covers the backend's solve alone.
    """
    start = time.perf_counter_ns()
    try:
        solution = backend.solve(qp)
    except Exception as exc:  # a backend must never take the run down
        elapsed = time.perf_counter_ns() - start
        return Solution(None, FAILED, solve_time_ns=elapsed, reason=f"{type(exc).__name__}: {exc}")
    elapsed = time.perf_counter_ns() - start
    if solution is None:
        return Solution(None, FAILED, solve_time_ns=elapsed, reason="the backend returned None")
    solution.solve_time_ns = elapsed
    if solution.status == SOLVED:
        if solution.x is None:
            solution.status, solution.reason = FAILED, "the backend returned no primal solution"
        elif solution.x.shape != (qp.n,):
            solution.status = FAILED
            solution.reason = f"the primal has shape {solution.x.shape}, expected ({qp.n},)"
        elif not np.all(np.isfinite(solution.x)):
            solution.status = DIVERGED
            bad = int(np.count_nonzero(~np.isfinite(solution.x)))
            solution.reason = f"the primal has {bad} NaN or inf entr{'y' if bad == 1 else 'ies'}"
    return solution


def finite_or_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)
