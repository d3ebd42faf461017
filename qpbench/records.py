"""The per-step records of rollouts as a long-format table (``steps.parquet``).

One row per solver, step and arm. Columns and units:

========================  =====================================================================
``solver``, ``step``,     backend name, step index ``k``, time ``t = k tau`` (s), arm number
``t``, ``arm``            (1-based)
``x``, ``y``, ``z``       end-effector position ``f_i(q_i)`` in the world frame (m)
``ax``, ``ay``, ``az``    translated position ``A_i = f_i - h_i`` (m)
``rd_x/y/z``              desired path ``r_d(t)`` (m)
``tracking_error``        ``||A_i - r_d(t)||`` (m)
``ee_speed``              ``||J_i qd_i||`` (m/s)
``consensus_error``       ``||eps_i||``, the arm's block of the consensus error (m)
``qd_norm``, ``qdd_norm`` ``||qd_i||`` (rad/s), ``||qdd_i||`` (rad/s^2)
``solve_time_us``         the step's solve time (microseconds), same on every arm's row
``q_j, qd_j, qdd_j``      joint ``j`` (0-based) of the arm: rad, rad/s, rad/s^2; NaN past the
                          arm's own joint count
========================  =====================================================================
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd

from .metrics import arm_norms
from .simulate import Rollout


def steps_frame(rollout: Rollout, every: int = 1) -> pd.DataFrame:
    """The long-format per-step table of one rollout.

    ``every > 1`` keeps steps ``0, every, 2 every, ...`` and the last one (to keep reference
    reports small); the summary metrics are always computed from every step.
    """
    if every > 1:
        rollout = _every(rollout, every)
    K, s = rollout.tracking_error.shape
    nmax = max(rollout.joints_per_arm)
    steps = np.repeat(rollout.step, s)
    columns: dict[str, np.ndarray] = {
        "solver": np.full(K * s, rollout.solver),
        "step": steps.astype(np.int32),
        "t": np.repeat(rollout.t, s),
        "arm": np.tile(np.arange(1, s + 1), K).astype(np.int16),
    }
    for axis, label in enumerate("xyz"):
        columns[label] = rollout.position[:, :, axis].ravel()
    for axis, label in enumerate(("ax", "ay", "az")):
        columns[label] = rollout.translated[:, :, axis].ravel()
    for axis, label in enumerate(("rd_x", "rd_y", "rd_z")):
        columns[label] = np.repeat(rollout.desired[:, axis], s)
    columns["tracking_error"] = rollout.tracking_error.ravel()
    columns["ee_speed"] = np.linalg.norm(rollout.ee_velocity, axis=2).ravel()
    columns["consensus_error"] = np.linalg.norm(rollout.eps.reshape(K, s, -1), axis=2).ravel()
    columns["qd_norm"] = arm_norms(rollout, rollout.qd).ravel()
    columns["qdd_norm"] = arm_norms(rollout, rollout.qdd).ravel()
    columns["solve_time_us"] = np.repeat(rollout.solve_time_ns / 1e3, s)
    for name, data in (("q", rollout.q), ("qd", rollout.qd), ("qdd", rollout.qdd)):
        padded = np.full((K, s, nmax), np.nan)
        for i in range(s):
            sl = rollout.arm_slice(i)
            padded[:, i, : sl.stop - sl.start] = data[:, sl]
        for j in range(nmax):
            columns[f"{name}_{j}"] = padded[:, :, j].ravel()
    return pd.DataFrame(columns)


def _every(rollout: Rollout, every: int) -> Rollout:
    """A view of ``rollout`` with only every ``every``-th step (and the last)."""
    n = len(rollout.t)
    keep = np.unique(np.r_[np.arange(0, n, every), n - 1]) if n else np.arange(0)
    per_step = ("step", "t", "position", "translated", "desired", "ee_velocity", "tracking_error", "q", "qd", "qdd",
                "eps", "epsd", "solve_time_ns", "build_time_ns", "iterations")
    return replace(rollout, **{name: getattr(rollout, name)[keep] for name in per_step})
