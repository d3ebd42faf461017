"""Constraint violations of a solution, and the check that catches a backend that ignores bounds.

For a step ``lb <= x <= ub``, ``G x <= h``, ``A x = b`` (infinity norms; ``v^+ = max(v, 0)``):
``bound_violation = max(||(lb - x)^+||, ||(x - ub)^+||)`` (rad/s^2 for scheme (10)),
``inequality_violation = ||(G x - h)^+||`` and ``equality_violation = ||A x - b||`` (units of
``b``); 0 where the QP has no such constraint.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from qpbench.backends import Dimensions, guarded_setup, guarded_solve
from qpbench.core.qp import QPSnapshot
from qpbench.model.collision import describe_pair
from qpbench.model.joint_limits import AccelerationLimit, PositionLimit, VelocityLimit
from qpbench.model.torque_limits import describe_row


def violations(qp: QPSnapshot, x: np.ndarray) -> dict[str, float]:
    """The three violations of the module docstring."""
    bound = 0.0
    if qp.lb is not None:
        bound = max(bound, float(np.max(qp.lb - x, initial=0.0)))
    if qp.ub is not None:
        bound = max(bound, float(np.max(x - qp.ub, initial=0.0)))
    inequality = float(np.max(qp.G @ x - qp.h, initial=0.0)) if qp.G is not None else 0.0
    equality = float(np.max(np.abs(qp.A @ x - qp.b), initial=0.0)) if qp.A is not None else 0.0
    return {"bound_violation": bound, "inequality_violation": inequality, "equality_violation": equality}


def describe_violation(qp: QPSnapshot, x: np.ndarray, tolerance: float) -> str | None:
    """The worst constraint ``x`` violates by more than ``tolerance`` (scaled by ``max(1, |bound|)``),
    named with the step, or None."""
    worst, message = tolerance, None

    def consider(excess: np.ndarray, scale: np.ndarray, text) -> None:
        nonlocal worst, message
        relative = excess / np.maximum(1.0, np.abs(np.nan_to_num(scale, posinf=1.0, neginf=1.0)))
        if relative.size and np.max(relative) > worst:
            j = int(np.argmax(relative))
            worst, message = float(relative[j]), text(j)

    joints = _joint_names(qp)
    if qp.ub is not None:
        consider(
            x - qp.ub,
            qp.ub,
            lambda j: (
                f"step {qp.step}: x[{j}] = {x[j]:.6g} is above its upper bound ub[{j}] = {qp.ub[j]:.6g}{joints(j)}"
            ),
        )
    if qp.lb is not None:
        consider(
            qp.lb - x,
            qp.lb,
            lambda j: (
                f"step {qp.step}: x[{j}] = {x[j]:.6g} is below its lower bound lb[{j}] = {qp.lb[j]:.6g}{joints(j)}"
            ),
        )
    if qp.G is not None:
        Gx = qp.G @ x
        rows = _row_names(qp)
        consider(
            Gx - qp.h,
            qp.h,
            lambda r: f"step {qp.step}: inequality row {r}{rows(r)}: G x = {Gx[r]:.6g} > h = {qp.h[r]:.6g}",
        )
    if qp.A is not None:
        Ax = qp.A @ x
        consider(
            np.abs(Ax - qp.b),
            qp.b,
            lambda r: f"step {qp.step}: equality row {r}: A x = {Ax[r]:.6g} != b = {qp.b[r]:.6g}",
        )
    return message


def _joint_names(qp: QPSnapshot):
    st = qp.structure
    if st is None:
        return lambda j: ""
    offsets = st.offsets

    def name(j: int) -> str:
        arm = int(np.searchsorted(offsets, j, side="right")) - 1
        return f" (arm {arm + 1}, joint {j - int(offsets[arm]) + 1})"

    return name


def _collision_rows(limits, qp: QPSnapshot) -> tuple[int | None, np.ndarray | None]:
    """Where the collision rows of ``qp``'s ``G`` start and their pair table, labelled by the
    builder: from the step's structure when it carries one, else from the builder's limit set
    (``limits.collision``, :class:`qpbench.model.collision.CollidingLimitSet`: its rows come last,
    one per row of its pair table), so a QP handed to a backend without the structure is
    labelled as the builder built it. ``(None, None)`` without collision rows."""
    st = qp.structure
    start = getattr(st, "collision_start", None)
    if start is not None:
        return start, st.collision_pairs
    collision = getattr(limits, "collision", None)
    pairs = getattr(collision, "pairs", None)
    if pairs is None or len(pairs) == 0 or len(pairs) > qp.n_ineq:
        return None, None
    return qp.n_ineq - len(pairs), pairs


def _row_names(qp: QPSnapshot):
    """`` (torque upper limit of arm i, joint j)`` for a torque row of ``G`` (the structure of a
    limited step says which rows are torque rows, :mod:`qpbench.model.torque_limits`), else ``""``."""
    st = qp.structure
    joint, side = getattr(st, "torque_joint", None), getattr(st, "torque_side", None)
    if joint is None or side is None or len(joint) != qp.n_ineq:
        return lambda r: ""

    return lambda r: f" ({describe_row(joint, side, st.offsets, r)})"


def check_bounded_sequence(backend, qps: Sequence[QPSnapshot], tolerance: float = 1e-6) -> list[str]:
    """Feed ``qps`` to ``backend`` in order (set up on the first) and return one message per step
    whose solution violates a constraint by more than ``tolerance`` (relative to ``max(1,
    |bound|)``), or whose solve failed; empty when every step satisfies its constraints."""

    problems = []
    error = guarded_setup(backend, Dimensions.of(qps[0]), qps[0])
    if error is not None:
        return [f"setup: {error}"]
    for qp in qps:
        sol = guarded_solve(backend, qp)
        if not sol.ok:
            problems.append(f"step {qp.step}: {sol.status}: {sol.reason}")
            continue
        message = describe_violation(qp, sol.x, tolerance)
        if message is not None:
            problems.append(message)
    return problems


def active_rows(qp: QPSnapshot, x: np.ndarray) -> int:
    """How many rows of ``G x <= h`` ``x`` sits on (``G_r x >= h_r - 1e-9 max(1, |h_r|)``; 0
    without ``G``)."""
    if qp.G is None:
        return 0
    h = np.asarray(qp.h)
    return int(np.count_nonzero(qp.G @ x >= h - 1e-9 * np.maximum(1.0, np.abs(h))))


def active_bounds(qp: QPSnapshot, x: np.ndarray) -> int:
    """How many bounds ``x`` sits on (within ``1e-9 max(1, |bound|)``)."""
    count = 0
    for bound in (qp.lb, qp.ub):
        if bound is not None:
            finite = np.isfinite(bound)
            count += int(
                np.count_nonzero(np.abs(x[finite] - bound[finite]) <= 1e-9 * np.maximum(1.0, np.abs(bound[finite])))
            )
    return count


#: The relative tolerance of :func:`trajectory_violations`: a joint is over its limit when it passes
#: it by more than ``1e-6 max(1, |limit|)``, a thousand times the bound residual the reference
#: solves reach (1e-9) and far below any physical effect (1e-6 rad on a 2 rad bound).
TRAJECTORY_TOLERANCE = 1e-6


def trajectory_violations(
    q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, team: dict[str, np.ndarray], tolerance: float = TRAJECTORY_TOLERANCE
) -> dict[str, np.ndarray]:
    """Per step, whether the recorded trajectory passes each joint limit of ``team``
    (:func:`qpbench.model.limits.stacked_limits`: ``position_lower``, ``position_upper`` (rad),
    ``velocity`` (rad/s), ``acceleration`` (rad/s^2), stacked over the arms): ``position``
    (``q < lower`` or ``q > upper``), ``velocity`` (``|qd| > velocity``), ``acceleration`` (the applied
    ``|qdd| > acceleration``), each by more than ``tolerance max(1, |limit|)``; and ``any``. Steps with
    NaN (after a failure) count as within."""

    def over(excess: np.ndarray, limit: np.ndarray) -> np.ndarray:
        scale = np.maximum(1.0, np.abs(np.nan_to_num(limit, posinf=1.0, neginf=1.0)))
        return (np.nan_to_num(excess, nan=-np.inf) > tolerance * scale).any(axis=1)

    out = {
        "position": over(team["position_lower"] - q, team["position_lower"])
        | over(q - team["position_upper"], team["position_upper"]),
        "velocity": over(np.abs(qd) - team["velocity"], team["velocity"]),
        "acceleration": over(np.abs(qdd) - team["acceleration"], team["acceleration"]),
    }
    out["any"] = out["position"] | out["velocity"] | out["acceleration"]
    return out


#: Relative tolerance of :func:`limit_violation`: a state or an acceleration may pass its limit by
#: ``LIMIT_TOLERANCE max(1, |limit|)`` (rad, rad/s, rad/s^2, N m). The honest backends of the
#: committed reports meet their bounds to at most 2.6e-3 rad/s^2 (osqp cold at its default
#: ``eps_abs = 1e-3``; a first-order dynamic backend 6.5e-3), on limits of tens of rad/s^2, i.e.
#: below 1e-3 of the limit, and a bound met to ``delta`` moves the position by ``O(delta / kp)``
#: (qpbench.model.joint_limits); a backend that ignores the limits passes them by far more (the
#: elbow of pentagram-limited at 2.0065 rad against 2.0, 3.3e-3 of the limit).
LIMIT_TOLERANCE = 1e-3


#: What each limit kind of :func:`limit_violation` is of (the state or the QP's variable ``x = qdd``, an
#: acceleration in rad/s^2) and the rows of the QP it maps to (qpbench.model.joint_limits).
MEANING = {
    "position": (
        "q",
        "the state's joint angle; its limit maps to a bound on x = qdd (rad/s^2) through "
        "limits.position_stiffness and position_damping",
    ),
    "velocity": (
        "qd",
        "the state's joint speed; its limit maps to a bound on x = qdd (rad/s^2) through limits.velocity_gain",
    ),
    "acceleration": ("qdd", "the applied joint acceleration, x of the QP (rad/s^2), against its own bound"),
}


def limit_violation(
    limits,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    qp: QPSnapshot | None = None,
    tolerance: float = LIMIT_TOLERANCE,
    joints_per_arm: Sequence[int] | None = None,
) -> str | None:
    """The worst joint limit the state ``(q, qd)`` (rad, rad/s) or the acceleration ``qdd``
    (rad/s^2) of a step passes by more than ``tolerance max(1, |limit|)``, or None.

    ``limits`` is the builder's :class:`qpbench.model.limits.LimitSet`: its position limits
    ``q_min <= q <= q_max``, velocity limits ``|qd| <= v`` and acceleration limits ``|qdd| <= a``,
    and, with torque limits, the step's rows ``G qdd <= h`` of ``qp`` (each row scaled by its
    joint's ``tau_max``, N m). The message names the step, the joint (arm and joint, 1-based) and
    the amount (``joints_per_arm`` names the arms when ``qp`` carries no structure); computed
    from the limits alone, independently of what a backend reports."""
    worst, message = tolerance, None
    if joints_per_arm is not None:
        names = _arm_joint_names(joints_per_arm)
    else:
        names = _joint_names(qp) if qp is not None else (lambda j: "")
    step = qp.step if qp is not None else "?"

    def consider(value: np.ndarray, limit: np.ndarray, upper: bool, what: str, unit: str) -> None:
        nonlocal worst, message
        finite = np.isfinite(limit)
        if not finite.any():
            return
        excess = np.where(finite, (value - limit) if upper else (limit - value), -np.inf)
        excess = np.where(np.isnan(excess), np.inf, excess)  # a NaN state passes every limit
        relative = excess / np.maximum(1.0, np.abs(np.where(finite, limit, 1.0)))
        j = int(np.argmax(relative))
        if relative[j] > worst:
            worst = float(relative[j])
            side = "above its upper" if upper else "below its lower"
            symbol, maps = MEANING[what]
            message = (
                f"step {step}: the {what} {symbol}[{j}]{names(j)} = {value[j]:.6g} {unit} is {side} {what} limit "
                f"{limit[j]:.6g} {unit} by {abs(value[j] - limit[j]):.3g} {unit} (tolerance {tolerance:g} x "
                f"max(1, |limit|)); {maps}"
            )

    for limit in limits.limits.limits:
        if isinstance(limit, PositionLimit):
            consider(q, limit.upper, True, "position", "rad")
            consider(q, limit.lower, False, "position", "rad")
        elif isinstance(limit, VelocityLimit):
            consider(qd, limit.limit, True, "velocity", "rad/s")
            consider(qd, -limit.limit, False, "velocity", "rad/s")
        elif isinstance(limit, AccelerationLimit):
            consider(qdd, limit.limit, True, "acceleration", "rad/s^2")
            consider(qdd, -limit.limit, False, "acceleration", "rad/s^2")
    if qp is not None and qp.G is not None:
        return _row_violation(limits, qp, qdd, worst, tolerance) or message
    return message


def _arm_joint_names(joints_per_arm: Sequence[int]):
    """A joint's name, `` (arm a, joint i)`` (1-based), from the joint count of each arm."""
    offsets = np.concatenate([[0], np.cumsum(joints_per_arm)])

    def names(j: int) -> str:
        arm = int(np.searchsorted(offsets, j, side="right")) - 1
        return f" (arm {arm + 1}, joint {j - int(offsets[arm]) + 1})"

    return names


def _row_violation(limits, qp: QPSnapshot, qdd: np.ndarray, worst: float, tolerance: float) -> str | None:
    """The worst row of ``G qdd <= h`` when it passes ``h`` by more than ``worst`` (relative to
    ``max(1, tau_max)`` for a torque row, to ``max(1, |h|)`` otherwise), or None: a collision row
    (m/s^2) names its pair, a torque row (N m) its arm and joint, any other row its index."""
    step = qp.step
    scale = getattr(qp.structure, "torque_limit", None)
    if scale is None or len(scale) != qp.n_ineq:
        scale = np.asarray(qp.h)
    Gx = qp.G @ qdd
    excess = (Gx - qp.h) / np.maximum(1.0, np.abs(scale))
    excess = np.where(np.isnan(excess), np.inf, excess)
    if not (excess.size and float(np.max(excess)) > worst):
        return None
    r = int(np.argmax(excess))
    start, pairs = _collision_rows(limits, qp)
    if start is not None and r >= start:  # a collision row (qpbench.model.collision), m/s^2
        pair = describe_pair(pairs, r - start)
        return (
            f"step {step}: collision row {r} ({pair}): G qdd = {Gx[r]:.6g} m/s^2 passes h = {qp.h[r]:.6g} "
            f"m/s^2 by {Gx[r] - qp.h[r]:.3g} m/s^2 (tolerance {tolerance:g} x max(1, |h|))"
        )
    if getattr(limits, "torque", None) is None:  # no torque rows: a row the builder did not label
        return (
            f"step {step}: row {r} of G: G qdd = {Gx[r]:.6g} passes h = {qp.h[r]:.6g} by {Gx[r] - qp.h[r]:.3g} "
            f"(tolerance {tolerance:g} x max(1, |h|))"
        )
    return (
        f"step {step}: torque row {r}{_row_names(qp)(r)}: G qdd = {Gx[r]:.6g} N m passes h = {qp.h[r]:.6g} N m by "
        f"{Gx[r] - qp.h[r]:.3g} N m (tolerance {tolerance:g} x max(1, tau_max))"
    )


#: The kinds of :func:`worst_violation` (``violation_kind`` in the records), code -> name and unit.
VIOLATION_KINDS = {0: ("none", ""), 1: ("position", "rad"), 2: ("velocity", "rad/s"), 3: ("acceleration", "rad/s^2")}
VIOLATION_KINDS[4] = ("torque", "N m")
#: The collision margin between two arms' capsules (:func:`qpbench.analysis.collision.margin_violation`):
#: ``absolute`` how far inside the margin (m), the index the candidate pair's row.
COLLISION = 5
VIOLATION_KINDS[COLLISION] = ("collision", "m")


def worst_violation(limits, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, qp: QPSnapshot | None = None):
    """The worst limit of ``limits`` (the builder's :class:`qpbench.model.limits.LimitSet`) that the
    state ``(q, qd)`` (rad, rad/s) or the applied acceleration ``qdd`` (rad/s^2) of a step passes, as
    ``(relative, absolute, kind, index)``: ``absolute`` the excess in the limit's unit, ``relative``
    ``absolute / max(1, |limit|)`` (the measure :data:`LIMIT_TOLERANCE` bounds), ``kind`` a code of
    :data:`VIOLATION_KINDS` and ``index`` the joint (0-based, stacked over the arms) or, for a torque
    row ``G qdd <= h`` of ``qp`` (each row scaled by its joint's ``tau_max``, N m), the row.
    ``(-inf, 0, 0, -1)`` when nothing is limited; a negative ``relative`` is a margin (every limit
    held); a NaN value passes every limit (``inf``)."""
    best = (-np.inf, 0.0, 0, -1)

    def consider(excess: np.ndarray, limit: np.ndarray, kind: int) -> None:
        nonlocal best
        finite = np.isfinite(limit)
        if not finite.any():
            return
        excess = np.where(finite, excess, -np.inf)
        excess = np.where(np.isnan(excess), np.inf, excess)
        relative = excess / np.maximum(1.0, np.abs(np.where(finite, limit, 1.0)))
        j = int(np.argmax(relative))
        if relative[j] > best[0]:
            best = (float(relative[j]), float(excess[j]), kind, j)

    for limit in limits.limits.limits:
        if isinstance(limit, PositionLimit):
            consider(q - limit.upper, limit.upper, 1)
            consider(limit.lower - q, limit.lower, 1)
        elif isinstance(limit, VelocityLimit):
            consider(np.abs(qd) - limit.limit, limit.limit, 2)
        elif isinstance(limit, AccelerationLimit):
            consider(np.abs(qdd) - limit.limit, limit.limit, 3)
    torque = getattr(limits, "torque", None) if qp is not None and qp.G is not None else None
    if torque is not None:
        st = qp.structure
        scale = getattr(st, "torque_limit", None)
        if scale is None or len(scale) != qp.n_ineq:
            scale = np.asarray(qp.h)
        start = getattr(st, "collision_start", None)
        rows = qp.n_ineq if start is None else start  # the torque rows (the collision rows follow, m/s^2)
        excess = (qp.G @ qdd - qp.h)[:rows]
        consider(excess, np.asarray(scale, dtype=float)[:rows], 4)
    return best
