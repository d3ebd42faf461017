"""Checks of the library's arguments, with errors that name the function and the argument.

A wrong type reaching the code below would raise a bare ``TypeError`` from a comparison or an
attribute deep in the loop; these checks refuse it at the call, saying what the argument must be.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np


def check_steps(function: str, steps: Any) -> None:
    """Refuse a ``steps`` of ``function`` that is neither None nor a non-negative integer
    (``bool``, ``float`` and ``'10'`` included): ``ValueError`` for a negative or fractional
    number, ``TypeError`` for anything else, naming both."""
    if steps is None:
        return
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer, float)):
        raise TypeError(
            f"{function}(): argument 'steps' must be a non-negative integer (the steps 0..steps) or None for "
            f"the whole duration, got {type(steps).__name__} {steps!r:.60}"
        )
    if isinstance(steps, float) or steps < 0:
        raise ValueError(
            f"{function}(): argument 'steps' must be a non-negative integer (the run solves steps 0..steps) "
            f"or None for the whole duration, got {steps!r}"
        )


def check_folder(function: str, name: str, value: Any) -> None:
    """Refuse a folder argument ``name`` of ``function`` that is neither None nor a path."""
    if value is not None and not isinstance(value, (str, os.PathLike)):
        raise TypeError(
            f"{function}(): argument '{name}' must be a folder path or None, got {type(value).__name__} {value!r:.60}"
        )
