"""Collision rows checked from a recorded closed loop (:mod:`qpbench.model.collision`): the least
distance between the capsules of every arm pair over the run, the steps where it passes below the
margin by more than the section's tolerance, and the share of steps on which a collision row binds.

Everything here is recomputed from the recorded states ``q``, ``qd`` (rad, rad/s) and the applied
``qdd`` (rad/s^2) with coal and pinocchio, independently of what a backend reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpbench.analysis.violations import COLLISION, LIMIT_TOLERANCE
from qpbench.model.collision import CollisionAvoidance, describe_pair

#: a row binds at a step when ``G_r qdd >= h_r - BINDING_TOLERANCE max(1, |h_r|)`` (m/s^2)
BINDING_TOLERANCE = 1e-6


@dataclass(frozen=True)
class CollisionCheck:
    """The distances of a recorded run: ``distance`` (K, R) ``d(q_k)`` (m) per step and row;
    ``least`` (K,) the least over the rows; ``minimum`` (m) over the run, at ``step`` on row
    ``row`` (``pair`` names it); ``violation`` a message when ``minimum < margin - tolerance``
    (None otherwise)."""

    distance: np.ndarray
    least: np.ndarray
    minimum: float
    step: int
    row: int
    pair: str
    violation: str | None


def check_trajectory(avoidance: CollisionAvoidance, q: np.ndarray, tolerance: float) -> CollisionCheck:
    """The recorded states ``q`` (K x N, rad) against the margin ``d_s`` of ``avoidance``: a step
    whose least capsule distance is below ``d_s - tolerance`` (m) is a violation, named with the
    first such step, the pair and the amount (steps with NaN states, after a failure, are skipped)."""
    q = np.asarray(q, dtype=float)
    finite = np.all(np.isfinite(q), axis=1)
    distance = np.full((q.shape[0], avoidance.count), np.nan)
    for k in np.flatnonzero(finite):
        distance[k] = avoidance.distances(q[k])
    least = np.nanmin(distance, axis=1, initial=np.inf) if avoidance.count else np.full(q.shape[0], np.inf)
    k = int(np.nanargmin(least)) if np.any(np.isfinite(least)) else 0
    row = int(np.nanargmin(distance[k])) if avoidance.count else 0
    minimum = float(least[k])
    margin = avoidance.margin
    bad = np.flatnonzero(least < margin - tolerance)
    violation = None
    if bad.size:
        first = int(bad[0])
        r = int(np.nanargmin(distance[first]))
        violation = (
            f"step {first}: {describe_pair(avoidance.pairs, r)} are {distance[first, r]:.6g} m apart, "
            f"{margin - distance[first, r]:.3g} m inside the margin {margin} m (tolerance {tolerance:g} m)"
        )
    return CollisionCheck(distance, least, minimum, k, row, describe_pair(avoidance.pairs, row), violation)


def binding_steps(
    avoidance: CollisionAvoidance, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, tolerance: float = BINDING_TOLERANCE
) -> np.ndarray:
    """Per recorded step, whether a collision row binds: the applied ``qdd`` meets a row ``G_r
    qdd <= h_r`` of the step's state with equality (within ``tolerance max(1, |h_r|)``, m/s^2) or
    passes it. Steps with NaN are False."""
    out = np.zeros(q.shape[0], dtype=bool)
    for k in range(q.shape[0]):
        if not (np.all(np.isfinite(q[k])) and np.all(np.isfinite(qd[k])) and np.all(np.isfinite(qdd[k]))):
            continue
        rows = avoidance.rows(q[k], qd[k], sparse=True)  # (a dense R x N G is gigabytes at 1000 arms)
        out[k] = bool(np.any(rows.G @ qdd[k] >= rows.h - tolerance * np.maximum(1.0, np.abs(rows.h))))
    return out


def margin_violation(avoidance: CollisionAvoidance, q: np.ndarray, tolerance: float) -> tuple[float, float, int, int]:
    """The state ``q`` (rad) against the collision margin ``d_s`` (m), as a recorded violation
    ``(relative, absolute, kind, index)`` (:func:`qpbench.analysis.violations.worst_violation`'s
    form): ``absolute = d_s - min_r d_r(q)`` (m, negative while every pair is outside the margin),
    ``index`` the closest pair's row, ``kind`` :data:`~qpbench.analysis.violations.COLLISION`, and
    ``relative = LIMIT_TOLERANCE absolute / tolerance``, so that the one rule of the verdict,
    ``relative > LIMIT_TOLERANCE``, reads ``absolute > tolerance``: the closed loop's own test of
    the margin (``[collision] tolerance``, m) in every loop mode. ``(-inf, 0, 0, -1)`` without pairs."""
    d = avoidance.distances(q)
    if not d.size:
        return (-np.inf, 0.0, 0, -1)
    d = np.where(np.isnan(d), -np.inf, d)  # (a NaN distance passes the margin)
    r = int(np.argmin(d))
    inside = float(avoidance.margin - d[r])
    return (LIMIT_TOLERANCE * inside / tolerance, inside, COLLISION, r)


def state_violation(avoidance: CollisionAvoidance, q: np.ndarray, tolerance: float, step: int) -> str | None:
    """The closed loop's check of one state ``q`` (rad): the pair of capsules closest below the
    margin minus ``tolerance`` (m), with the step and the amount, or None."""
    return describe_margin(avoidance, margin_violation(avoidance, q, tolerance), tolerance, step)


def describe_margin(avoidance: CollisionAvoidance, worst: tuple[float, float, int, int], tolerance: float, step: int):
    """The message of a :func:`margin_violation` ``worst`` past ``tolerance`` (m) at ``step``, or None."""
    _, inside, _, r = worst
    if r < 0 or not inside > tolerance:
        return None
    margin = avoidance.margin
    return (
        f"step {step}: {describe_pair(avoidance.pairs, r)} are {margin - inside:.6g} m apart, {inside:.3g} m "
        f"inside the margin {margin} m (tolerance {tolerance:g} m, [collision] tolerance)"
    )
