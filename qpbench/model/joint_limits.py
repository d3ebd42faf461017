"""Joint limits as bounds on the joint accelerations ``x = qdd`` of one control step.

Each limit is a small class whose :meth:`bounds` maps the state ``(q, qd)`` (rad, rad/s; stacked
over the team) to an interval ``lb <= qdd <= ub`` (rad/s^2, per joint). The robot is integrated by
semi-implicit Euler with period ``tau`` (docs/scheme.md, "The robot update"):
``qd_{k+1} = qd_k + tau qdd_k``, ``q_{k+1} = q_k + tau qd_{k+1}``. The conversions are chosen so
that, in exact arithmetic, a sequence of accelerations that satisfies its bounds at every step
keeps every joint within its limits at every step of that integrator (no discretisation error):
proofs in each class. :class:`JointLimits` combines them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AccelerationLimit:
    """``-a <= qdd <= a`` with ``a`` the per-joint acceleration limit (rad/s^2), applied directly."""

    limit: np.ndarray  # (N,) rad/s^2, positive (inf: none)

    def bounds(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return -self.limit, self.limit.copy()


@dataclass(frozen=True)
class VelocityLimit:
    """``|qd| <= v`` (rad/s) as ``kv (-v - qd) <= qdd <= kv (v - qd)`` with gain ``kv`` (1/s).

    With ``0 < kv tau <= 1`` the bound is exact for the integrator: if ``|qd_k| <= v`` and
    ``qdd_k <= kv (v - qd_k)`` then ``qd_{k+1} = qd_k + tau qdd_k <= (1 - kv tau) qd_k + kv tau v
    <= v``, a convex combination of two numbers ``<= v`` (and the same from below). ``kv = 1/tau``
    (the default) lets a joint reach its speed limit in one step; a smaller ``kv`` approaches it
    exponentially, at the rate ``kv``.
    """

    limit: np.ndarray  # (N,) rad/s, positive (inf: none)
    gain: float  # kv, 1/s

    def bounds(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kv = self.gain
        return kv * (-self.limit - qd), kv * (self.limit - qd)


@dataclass(frozen=True)
class PositionLimit:
    """``q_min <= q <= q_max`` (rad) as ``kp (q_min - q) - kd qd <= qdd <= kp (q_max - q) - kd qd``
    with stiffness ``kp`` (1/s^2) and damping ``kd`` (1/s).

    Continuous time: with ``e = q_max - q`` the upper bound reads ``e'' + kd e' + kp e >= 0``, and
    for real roots ``l1, l2 > 0`` of ``s^2 + kd s + kp`` (``kd^2 >= 4 kp``) it factors as
    ``(d/dt + l1)(d/dt + l2) e >= 0``: ``w = e' + l2 e`` obeys ``w' >= -l1 w``, so ``w >= 0``
    whenever ``w(0) >= 0``, and then ``e(t) >= e(0) exp(-l2 t) >= 0``.

    Discrete time (semi-implicit Euler, period ``tau``), the same argument holds exactly. Let
    ``e_k = q_max - q_k``, ``v_k = qd_k``, ``c = 1 - kd tau > 0`` and ``beta > 0`` a root of

        c beta^2 + (tau kp - kd) beta + kp = 0,

    which exists when ``kd > tau kp`` and ``(kd + tau kp)^2 >= 4 kp`` (checked when the limits are
    built). With ``w_k = beta e_k - v_k``: from ``qdd_k <= kp e_k - kd v_k``,
    ``v_{k+1} <= c v_k + tau kp e_k`` and ``e_{k+1} = e_k - tau v_{k+1}``, so
    ``w_{k+1} = beta e_k - (1 + beta tau) v_{k+1} >= (1 + beta tau) c w_k`` by the choice of
    ``beta``. Hence ``w_0 >= 0`` (a joint at rest within its limit) gives ``w_k >= 0``, i.e.
    ``v_{k+1} <= beta e_{k+1}``, and ``e_{k+1} = e_k - tau v_{k+1} >= e_k - tau beta e_{k+1}``
    gives ``e_{k+1} >= e_k / (1 + beta tau) >= 0`` for every ``k``. The lower limit is the mirror
    image. A solver that meets the bound only to ``delta`` lets ``q`` pass its limit by
    ``O(delta / kp)``.
    """

    lower: np.ndarray  # (N,) rad (-inf: none)
    upper: np.ndarray  # (N,) rad (inf: none)
    stiffness: float  # kp, 1/s^2
    damping: float  # kd, 1/s

    def bounds(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kp, kd = self.stiffness, self.damping
        with np.errstate(invalid="ignore"):
            lb = kp * (self.lower - q) - kd * qd
            ub = kp * (self.upper - q) - kd * qd
        return lb, ub


def invariance_rate(stiffness: float, damping: float, period: float) -> float:
    """``beta`` of :class:`PositionLimit` (1/s): the larger root, so that ``qd <= beta (q_max - q)``
    is the invariant the proof keeps."""
    kp, kd, tau = stiffness, damping, period
    c = 1.0 - kd * tau
    disc = (kd - tau * kp) ** 2 - 4 * c * kp
    return ((kd - tau * kp) + math.sqrt(max(disc, 0.0))) / (2 * c)


def intersect(lo: np.ndarray, hi: np.ndarray, lo2: np.ndarray, hi2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[lo, hi] cap [lo2, hi2]`` per joint, the first interval taking priority: where the two do
    not meet, the result is the point of ``[lo, hi]`` nearest to ``[lo2, hi2]`` (so the result is
    never empty when ``[lo, hi]`` is not)."""
    return np.minimum(np.maximum(lo, lo2), hi), np.maximum(np.minimum(hi, hi2), lo)


@dataclass(frozen=True)
class JointLimits:
    """The limits of a team as one box on ``qdd`` per step.

    The intervals are intersected in the order acceleration, velocity, position: the
    acceleration limit is physical and always holds; where a conversion's interval misses the
    intersection so far (a state from which the position limit can only be kept by accelerating
    harder than allowed), the bound falls back on the nearest point of that intersection
    (:func:`intersect`), so every box is non-empty. The guarantees of :class:`PositionLimit` and
    :class:`VelocityLimit` hold at every step where no such fallback happens; :meth:`bounds`
    counts the fallbacks.
    """

    limits: tuple  # AccelerationLimit, VelocityLimit, PositionLimit (those that apply), in that order

    def bounds(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """``(lb, ub, fallbacks)``: the box on ``qdd`` (rad/s^2) at ``(q, qd)`` and the number of
        joints where an interval missed the higher-priority ones."""
        n = q.shape[0]
        lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
        fallbacks = 0
        for limit in self.limits:
            lo2, hi2 = limit.bounds(q, qd)
            fallbacks += int(np.count_nonzero((lo2 > ub) | (hi2 < lb)))
            lb, ub = intersect(lb, ub, lo2, hi2)
        return lb, ub, fallbacks
