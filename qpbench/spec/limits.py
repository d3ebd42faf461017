"""The ``[limits]`` section of a problem file: which joint limits apply, per-joint overrides, the
gains of the conversion and the task form. Validated here (:class:`LimitsSection`), in the style of every section
(every error names the file and the field).

```toml
[limits]
apply = ["position", "velocity", "acceleration"]   # which of the robots' limits bind
task = "hard"                 # "hard": A x = b kept; "soft": the task becomes a penalty
weight = 1.0e4                # soft task only: w of the penalty (rad^2/m^2)
position_stiffness = 25.0     # kp (1/s^2) of the position conversion
position_damping = 10.0       # kd (1/s)
velocity_gain = 1000.0        # kv (1/s); default 1/period
overrides = [{ joint = 3, position_upper = 2.0 }]   # optional `arm` (1-based): else every arm
torque = true                 # torque limits as rows G x <= h (qpbench.model.torque_limits)
torque_scale = 1.0            # factor on every torque limit (after the overrides)
```

An override may only narrow a robot's limit (a scenario makes a limit bind by narrowing it); it
may narrow a torque limit (`torque`, N m) too. With `torque = true`, `apply` may be empty (torque
limits only); the robots must carry torque limits (`[limits] torque` in the robot file, or a
URDF's `effort`) and inertial parameters (a positive definite `M(q)`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from qpbench.core.robot import LIMIT_KEYS, RobotDescription
from qpbench.spec.checker import Checker
from qpbench.spec.section import Section

KINDS = ("position", "velocity", "acceleration")
TASKS = ("hard", "soft")
KEYS = {
    "apply",
    "task",
    "weight",
    "position_stiffness",
    "position_damping",
    "velocity_gain",
    "overrides",
    "torque",
    "torque_scale",
}
#: the keys an override may narrow: the joint limits and the torque limit (N m)
NARROWED = (*LIMIT_KEYS, "torque")
OVERRIDE_KEYS = {"arm", "joint", *NARROWED}
DEFAULTS = {"position_stiffness": 25.0, "position_damping": 10.0}


def position_gains_problem(stiffness: float, damping: float, period: float) -> str | None:
    """Why ``(kp, kd)`` do not give the discrete guarantee of :class:`PositionLimit` at period
    ``tau``, or None when they do."""
    kp, kd, tau = stiffness, damping, period
    if not (kp > 0 and kd > 0):
        return "the position gains must be positive"
    if kd * tau >= 1:
        return f"position_damping * period = {kd * tau:.3g} must be below 1"
    if kd <= tau * kp:
        return f"position_damping ({kd}) must exceed position_stiffness * period ({tau * kp:.3g})"
    if (kd + tau * kp) ** 2 < 4 * kp:
        return (
            f"(position_damping + period * position_stiffness)^2 = {(kd + tau * kp) ** 2:.4g} must be at "
            f"least 4 * position_stiffness = {4 * kp:.4g} (critically damped or overdamped)"
        )
    return None


def validate_limits(
    ck,
    raw: dict[str, Any],
    robot_limits: list[dict[str, np.ndarray]],
    period: float,
    robots: list | None = None,
) -> dict[str, Any]:
    """The resolved ``[limits]`` section (defaults filled in), checked against the arms' robot
    limits ``robot_limits`` (one :meth:`~qpbench.core.robot.RobotDescription.joint_limits` per arm)
    and the control period; ``robots`` (one :class:`~qpbench.core.robot.RobotDescription` per arm)
    for the inertial check of torque limits; ``ck`` is the problem loader's checker (its
    ``fail`` raises :class:`~qpbench.core.errors.ProblemFileError`)."""
    table = raw.get("limits")
    if not isinstance(table, dict):
        ck.fail("limits", f"must be a table ([limits]) with keys {sorted(KEYS)}")
    unknown = set(table) - KEYS
    if unknown:
        ck.fail(f"limits.{sorted(unknown)[0]}", f"unknown key; known keys of [limits]: {sorted(KEYS)}")
    torque = table.get("torque", False)
    if not isinstance(torque, bool):
        ck.fail("limits.torque", f"must be true or false, got {torque!r}")
    out: dict[str, Any] = {"apply": _apply(ck, table, torque)}
    out["task"] = ck.choice("limits", "task", TASKS, "hard")
    if out["task"] == "soft":
        out["weight"] = ck.number("limits", "weight", positive=True)
    elif "weight" in table:
        ck.fail("limits.weight", 'applies to task = "soft" only')
    _gains(ck, out, period)
    out["overrides"] = _overrides(ck, table.get("overrides", []), torque, robot_limits)
    if torque:
        out["torque"] = True
        out["torque_scale"] = ck.number("limits", "torque_scale", 1.0, positive=True)
        _check_torque(ck, out, robot_limits, robots)
    elif "torque_scale" in table:
        ck.fail("limits.torque_scale", "applies with `torque = true` only")
    # the resulting ranges must stay non-empty
    for arm, limits in enumerate(team_limits(out["overrides"], robot_limits), start=1):
        bad = np.flatnonzero(limits["position_lower"] >= limits["position_upper"])
        if bad.size:
            ck.fail(
                "limits.overrides",
                f"arm {arm}, joint {int(bad[0]) + 1}: position_lower is not below position_upper after the overrides",
            )
    return out


def _apply(ck, table: dict[str, Any], torque: bool) -> list[str]:
    """``apply``: distinct names from :data:`KINDS`, in that order; non-empty unless ``torque``."""
    apply = table.get("apply", list(KINDS))
    if (
        not isinstance(apply, list)
        or (not apply and not torque)
        or any(k not in KINDS for k in apply)
        or len(set(apply)) != len(apply)
    ):
        what = "a list" if torque else "a non-empty list"
        ck.fail("limits.apply", f"must be {what} of distinct names from {list(KINDS)}, got {apply!r}")
    return [k for k in KINDS if k in apply]


def _gains(ck, out: dict[str, Any], period: float) -> None:
    """The position stiffness and damping (1/s^2, 1/s) and the velocity gain (1/s, default
    ``1/period``) into ``out``, checked against the control period ``period`` (s): the position
    gains by :func:`position_gains_problem`, ``velocity_gain * period <= 1``."""
    out["position_stiffness"] = ck.number("limits", "position_stiffness", DEFAULTS["position_stiffness"], positive=True)
    out["position_damping"] = ck.number("limits", "position_damping", DEFAULTS["position_damping"], positive=True)
    out["velocity_gain"] = ck.number("limits", "velocity_gain", 1.0 / period, positive=True)
    if "position" in out["apply"]:
        why = position_gains_problem(out["position_stiffness"], out["position_damping"], period)
        if why is not None:
            ck.fail("limits.position_damping", f"{why} (time.period = {period} s)")
    if "velocity" in out["apply"] and out["velocity_gain"] * period > 1 + 1e-12:
        ck.fail(
            "limits.velocity_gain",
            f"velocity_gain * period = {out['velocity_gain'] * period:.4g} must be at "
            "most 1 (the bound is exact for the integrator only then)",
        )


def _overrides(ck, overrides: Any, torque: bool, robot_limits: list[dict[str, np.ndarray]]) -> list[dict[str, Any]]:
    """The ``[[limits.overrides]]`` items, each checked (its keys, its arm, its joint, each limit
    it narrows: finite, narrower than the robot's, positive where a magnitude)."""
    if not isinstance(overrides, list):
        ck.fail(
            "limits.overrides",
            "must be a list of tables {arm?, joint, position_lower?, position_upper?, velocity?, acceleration?}",
        )
    count = len(robot_limits)
    resolved = []
    for k, item in enumerate(overrides, start=1):
        field = f"limits.overrides[{k}]"
        if not isinstance(item, dict) or "joint" not in item:
            ck.fail(field, "must be a table with `joint` (1-based) and the limits it narrows")
        extra = set(item) - OVERRIDE_KEYS
        if extra:
            ck.fail(f"{field}.{sorted(extra)[0]}", f"unknown key; an override takes {sorted(OVERRIDE_KEYS)}")
        if "torque" in item and not torque:
            ck.fail(f"{field}.torque", "narrows a torque limit, which applies with `torque = true` only")
        arms = [item["arm"]] if "arm" in item else list(range(1, count + 1))
        for arm in arms:
            if isinstance(arm, bool) or not isinstance(arm, int) or not 1 <= arm <= count:
                ck.fail(f"{field}.arm", f"must be an arm number in 1..{count}, got {arm!r}")
            _check_override(ck, field, item, arm, robot_limits[arm - 1])
        resolved.append({key: item[key] for key in item})
    return resolved


def _check_override(ck, field: str, item: dict[str, Any], arm: int, robot: dict[str, np.ndarray]) -> None:
    """One override ``item`` on arm ``arm`` (1-based) against that arm's robot limits ``robot``:
    its joint in range, each value it narrows finite, narrower than the robot's (a lower bound
    higher, an upper bound or a magnitude lower) and, for a magnitude, positive."""
    joint = item["joint"]
    n = robot["velocity"].size
    if isinstance(joint, bool) or not isinstance(joint, int) or not 1 <= joint <= n:
        ck.fail(f"{field}.joint", f"must be a joint number in 1..{n} (arm {arm}), got {joint!r}")
    for key in NARROWED:
        if key not in item:
            continue
        value = item[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            ck.fail(f"{field}.{key}", f"must be a finite number, got {value!r}")
        current = robot[key][joint - 1]
        narrower = value >= current if key == "position_lower" else value <= current
        if not narrower:
            ck.fail(
                f"{field}.{key}",
                f"{value} is not narrower than the robot's limit {current} "
                f"(arm {arm}, joint {joint}); an override may only narrow a limit",
            )
        if key in ("velocity", "acceleration", "torque") and value <= 0:
            ck.fail(f"{field}.{key}", f"must be positive, got {value}")


def team_limits(
    overrides: Sequence[Mapping[str, Any]], robot_limits: list[dict[str, np.ndarray]]
) -> list[dict[str, np.ndarray]]:
    """Each arm's limits after the ``[[limits.override]]`` items ``overrides`` (copies; the kinds
    not in ``apply`` stay as given)."""
    out = [{key: np.array(values, dtype=float) for key, values in limits.items()} for limits in robot_limits]
    for item in overrides:
        arms = [item["arm"]] if "arm" in item else range(1, len(out) + 1)
        for arm in arms:
            for key in NARROWED:
                if key in item and key in out[arm - 1]:
                    out[arm - 1][key][item["joint"] - 1] = float(item[key])
    return out


def torque_limits(
    overrides: Sequence[Mapping[str, Any]], scale: float | None, robot_limits: list[dict[str, np.ndarray]]
) -> np.ndarray:
    """``tau_max`` (N m) per stacked joint: each robot's torque limit after the overrides, times
    ``torque_scale`` (``scale``; None: 1)."""
    arms = team_limits(overrides, robot_limits)
    return (1.0 if scale is None else scale) * np.concatenate([arm["torque"] for arm in arms])


def _check_torque(ck, out: dict[str, Any], robot_limits: list[dict[str, np.ndarray]], robots: list | None) -> None:
    """Torque limits need each robot's limits (some finite) and inertias (``M(q)`` positive
    definite at the robot's home configuration)."""

    checked = set()
    for arm, limits in enumerate(team_limits(out["overrides"], robot_limits), start=1):
        robot = robots[arm - 1] if robots is not None else None
        name = robot.name if robot is not None else f"of arm {arm}"
        if "torque" not in limits or not np.any(np.isfinite(limits["torque"])):
            ck.fail(
                "limits.torque",
                f"robot {name} (arm {arm}) has no torque limits: give `[limits] torque` (N m, one per "
                "joint) in its robot file, or `<limit effort>` in its URDF",
            )
        if robot is None or robot.name in checked:
            continue
        checked.add(robot.name)
        model = robot.build_model()
        q = np.array(robot.home, dtype=float) if robot.home is not None else pin.neutral(model)
        M = pin.crba(model, model.createData(), q)
        M = np.triu(M) + np.triu(M, 1).T
        if not np.all(np.isfinite(M)) or np.min(np.linalg.eigvalsh(M)) <= 1e-12 * max(1.0, np.max(np.abs(M))):
            ck.fail(
                "limits.torque",
                f"robot {robot.name} has no usable inertial parameters (M(q) is not positive definite at its "
                "home configuration): give every row its `mass`, `com` and `inertia`, or use a URDF with "
                "<inertial> elements",
            )


@dataclass(frozen=True, kw_only=True)
class LimitsSection(Section):
    """``[limits]``: the joint limits that bind and the task's form (:mod:`qpbench.spec.limits`,
    whose docstring gives every key and unit; validated there); ``weight`` only for the soft
    task; ``overrides`` as the file gives them (each narrows a robot's limit)."""

    apply: tuple[str, ...]
    task: str
    weight: float | None = None
    position_stiffness: float
    position_damping: float
    velocity_gain: float
    overrides: tuple[dict[str, Any], ...] = ()
    torque: bool | None = None  # True: torque limits as rows G x <= h (qpbench.model.torque_limits)
    torque_scale: float | None = None  # with torque only: factor on every torque limit

    @classmethod
    def from_table(
        cls,
        ck: Checker,
        raw: dict[str, Any],
        robot_limits: list[dict[str, np.ndarray]],
        period: float,
        robots: list[RobotDescription] | None = None,
    ) -> LimitsSection:
        """Validate ``[limits]`` of ``raw`` against each arm's robot limits and the period (and,
        for torque limits, each arm's robot description)."""
        table = validate_limits(ck, raw, robot_limits, period, robots)
        table["apply"] = tuple(table["apply"])
        table["overrides"] = tuple(table["overrides"])
        return cls(**table)
