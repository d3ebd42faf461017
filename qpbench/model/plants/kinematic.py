"""The kinematic plant: the QP's accelerations integrated exactly as commanded.

Semi-implicit Euler over the control period ``tau`` (docs/scheme.md, "The robot update"):
``qd <- qd + tau qdd; q <- q + tau qd``. The arms have no inertia, no torque limit and no
model error: they do whatever the solver says.
"""

from __future__ import annotations

import numpy as np

from qpbench.core._jit import kernel
from qpbench.model.plants.base import Plant


class KinematicPlant(Plant):
    """``qd <- qd + tau qdd``, then ``q <- q + tau qd`` (rad/s, rad), in place."""

    name = "kinematic"

    def step(self, k: int, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> float:
        return semi_implicit_euler(q, qd, qdd, self.period)


@kernel
def semi_implicit_euler(q, qd, x, tau):  # pragma: no cover
    """``qd <- qd + tau x``, then ``q <- q + tau qd``, in place; returns ``max_j |qd_j|`` (rad/s)
    of the new velocities, NaN when one is NaN."""
    speed, has_nan = 0.0, False
    for j in range(q.size):
        qd[j] += tau * x[j]
        q[j] += tau * qd[j]
        magnitude = abs(qd[j])
        if magnitude > speed:
            speed = magnitude
        has_nan |= magnitude != magnitude
    return np.nan if has_nan else speed
