"""Rigid-body dynamics of the team from pinocchio: ``M(q) qdd + n(q, qd) = tau``.

For arm ``i`` with joint angles ``q_i`` (rad), velocities ``qd_i`` (rad/s) and accelerations
``qdd_i`` (rad/s^2), in the world frame with gravity ``g = (0, 0, -9.81)`` m/s^2 (pinocchio's
default, MuJoCo's default):

- ``M_i(q_i)`` (kg m^2 for revolute joints): the joint-space inertia matrix, by the composite
  rigid-body algorithm (``pinocchio.crba``; symmetric, the upper triangle filled in);
- ``n_i(q_i, qd_i)`` (N m): Coriolis, centrifugal and gravity torques, ``C(q, qd) qd + g(q)``, by
  the recursive Newton-Euler algorithm with ``qdd = 0`` (``pinocchio.nonLinearEffects``);
- ``tau_i = M_i qdd_i + n_i`` (N m): the inverse dynamics, by RNEA in one pass
  (``pinocchio.rnea``); equal to the two above to round-off.

The arms do not interact, so the team's ``M`` is block diagonal (arm after arm, in the stacked
joint order of :class:`qpbench.model.scheme.SchemeBuilder`) and ``n`` and ``tau`` are stacked.
Each arm's model is its own :class:`qpbench.core.kinematics.Arm` model (placed at its base, so that
gravity acts in the world frame), with the inertias of its robot description.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from qpbench.core._jit import kernel
from qpbench.core.kinematics import Arm
from qpbench.core.structure import joint_offsets


class TeamDynamics:
    """``M(q)``, ``n(q, qd)`` and ``tau = M qdd + n`` of a team of arms (units above).

    Args:
        arms: the team; each arm's pinocchio model carries its inertias. A model whose inertial
            parameters differ from the arms' (the controller's belief, or a mismatched plant) can
            be passed as ``models``, one per arm, with the same joints.
    """

    def __init__(self, arms: Sequence[Arm], models: Sequence[pin.Model] | None = None) -> None:
        self.models = [arm.model for arm in arms] if models is None else list(models)
        if len(self.models) != len(arms):
            raise ValueError(f"{len(self.models)} models for {len(arms)} arms")
        self.datas = [model.createData() for model in self.models]
        sizes = [model.nv for model in self.models]
        self.offsets = joint_offsets(sizes)
        self.N = int(self.offsets[-1])

    def _slices(self):
        for i, (model, data) in enumerate(zip(self.models, self.datas)):
            yield model, data, slice(self.offsets[i], self.offsets[i + 1])

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """The team's joint-space inertia matrix ``M(q)``, ``N x N`` block diagonal (CRBA)."""
        M = np.zeros((self.N, self.N))
        for model, data, sl in self._slices():
            M[sl, sl] = symmetric_from_upper(pin.crba(model, data, q[sl]))
        return M

    def mass_blocks(self, q: np.ndarray) -> list[np.ndarray]:
        """Each arm's ``M_i(q_i)`` (``n_i x n_i``, kg m^2; CRBA, symmetrised): the diagonal blocks
        of :meth:`mass_matrix`, without the ``N x N`` matrix (for large teams)."""
        return [symmetric_from_upper(pin.crba(model, data, q[sl])) for model, data, sl in self._slices()]

    def nonlinear_effects(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``n(q, qd) = C(q, qd) qd + g(q)`` (N m), stacked (RNEA with ``qdd = 0``)."""
        out = np.empty(self.N)
        for model, data, sl in self._slices():
            out[sl] = pin.nonLinearEffects(model, data, q[sl], qd[sl])
        return out

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``g(q)`` (N m), stacked: the torques that hold the arms still."""
        out = np.empty(self.N)
        for model, data, sl in self._slices():
            out[sl] = pin.computeGeneralizedGravity(model, data, q[sl])
        return out

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """``tau = M(q) qdd + n(q, qd)`` (N m), stacked, by RNEA (one pass per arm)."""
        out = np.empty(self.N)
        for model, data, sl in self._slices():
            out[sl] = pin.rnea(model, data, q[sl], qd[sl], qdd[sl])
        return out

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``qdd = M(q)^-1 (tau - n(q, qd))`` (rad/s^2), stacked (ABA)."""
        out = np.empty(self.N)
        for model, data, sl in self._slices():
            out[sl] = pin.aba(model, data, q[sl], qd[sl], tau[sl])
        return out


@kernel
def symmetric_from_upper(upper):  # pragma: no cover
    """The symmetric matrix whose upper triangle (diagonal included) is that of ``upper``, a new
    array: what ``pinocchio.crba`` fills in (its strictly lower triangle is not written)."""
    n = upper.shape[0]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            out[i, j] = upper[i, j]
            out[j, i] = upper[i, j]
    return out
