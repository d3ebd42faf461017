"""Compiled kernels: how qpbench uses numba.

The closed loop solves tens of thousands of small QPs; at the paper's sizes (8 arms, 48 joints)
every numpy call costs about as much as the arithmetic it does. The per-step loops over arms and
joints (the team's Jacobian algebra, the QP assembly, the structured solve, the KKT products of
the dynamic solvers) are therefore compiled with numba, each written as the plain loops of the
formula its docstring gives. Compiled code is cached on disk beside the module (``cache=True``),
so only the first run on a machine pays for the compilation; ``NUMBA_DISABLE_JIT=1`` runs the
same functions as Python, for debugging.

Division follows numpy (``error_model="numpy"``: ``x / 0`` is ``inf`` or ``nan``, not an
exception), so the kernels report a singular block through their return value, as the numpy
code they replace did.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numba

F = TypeVar("F", bound=Callable)


def kernel(function: F) -> F:
    """``function`` compiled in nopython mode, cached on disk, releasing the GIL."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(function)


def compiler_version() -> str:
    """``numba X.Y.Z``: for the version records of the backends whose solve is compiled."""
    return f"numba {numba.__version__}"
