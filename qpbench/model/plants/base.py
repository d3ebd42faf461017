"""The plant interface: what the closed loop drives with the QP's accelerations.

Each control step ``k`` (time ``t = k tau``) the loop hands the plant the measured state
``(q, qd)`` the QP was built from and the QP's solution ``qdd`` (rad/s^2); the plant advances
the arms one control period ``tau`` and writes the new measured ``q`` (rad) and ``qd`` (rad/s)
into the same arrays, in place. What lies between (an exact integrator, or a physics engine
driven by motor torques) is the plant's own.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np


class Plant(ABC):
    """The arms of one rollout, stepped one control period at a time.

    Subclasses set :attr:`name` and implement :meth:`step`; :meth:`reset` puts the arms at the
    initial state, :meth:`records` returns what the plant recorded per step (arrays of
    ``steps`` rows), and :meth:`spec` the settings to record with the results.
    """

    name: str = ""

    def __init__(self, period: float) -> None:
        self.period = float(period)

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:  # noqa: B027 (optional: most plants keep no state)
        """Put the arms at ``(q, qd)`` (rad, rad/s) before step 0."""

    @abstractmethod
    def step(self, k: int, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> float:
        """Drive the arms with ``qdd`` (rad/s^2) for one period from the state ``(q, qd)``;
        overwrite ``q``, ``qd`` with the state at ``t + tau``; return ``max_j |qd_j|`` (rad/s),
        NaN when a velocity is NaN."""

    def records(self, steps: int) -> dict[str, Any]:
        """Per-step records of the first ``steps`` steps (none for a plant without torques)."""
        return {}

    def spec(self) -> dict[str, Any]:
        """The plant's settings, as recorded with the results."""
        return {"plant": self.name}
