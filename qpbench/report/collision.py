"""The collision section of a run report (:mod:`qpbench.model.collision`): per closed-loop solver,
the share of recorded steps on which a collision row binds and the least distance between the
capsules of two arms over the run, recomputed from the recorded ``q``, ``qd``, ``qdd`` of
``steps.parquet`` with coal (:mod:`qpbench.analysis.collision`), so that ``qpbench report DIR``
renders it again from the directory alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from qpbench.analysis.collision import binding_steps, check_trajectory
from qpbench.model.arms import build_arms
from qpbench.model.collision import CollisionAvoidance
from qpbench.report.markdown import markdown_table
from qpbench.spec.problem import Problem


def avoidance_of(meta: dict[str, Any]) -> tuple[Problem, CollisionAvoidance]:
    """The problem of ``run.json`` and its collision rows (:class:`CollisionAvoidance`)."""
    problem = Problem.from_resolved(meta["resolved_problem"])
    col = problem.collision
    arms = build_arms(problem)
    avoidance = CollisionAvoidance(
        arms, col.links, col.radius, col.margin, col.stiffness, col.damping, problem.period, col.pairs
    )
    return problem, avoidance


def trajectory(rows: pd.DataFrame, sizes: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``q``, ``qd``, ``qdd`` (K x N) of one solver's rows of ``steps.parquet`` (one row per step
    and arm, columns ``q_j``, ``qd_j``, ``qdd_j``), steps in order."""
    steps = np.sort(rows["step"].unique())
    out = []
    for prefix in ("q", "qd", "qdd"):
        parts = []
        for arm, n in enumerate(sizes, start=1):
            frame = rows[rows["arm"] == arm].set_index("step").reindex(steps)
            parts.append(frame[[f"{prefix}_{j}" for j in range(n)]].to_numpy(dtype=float))
        out.append(np.hstack(parts))
    return out[0], out[1], out[2]


def collision_rows(meta: dict[str, Any], summary: pd.DataFrame, steps: pd.DataFrame) -> pd.DataFrame:
    """One row per closed-loop solver with recorded steps: ``binding_share`` (the share of its
    recorded steps on which a collision row binds), ``distance_min`` (m), where it occurs, and the
    margin check of the recorded run."""
    problem, avoidance = avoidance_of(meta)
    tolerance = problem.collision.tolerance
    out = []
    for _, row in summary.iterrows():
        rows = steps[steps["solver"] == row["solver"]]
        if rows.empty:  # not applicable (coupled_rows false), or failed before its first step
            reason = row.get("reason", "")
            out.append(
                {
                    "solver": row["solver"],
                    "status": row.get("status", ""),
                    "steps": 0,
                    "binding_share": np.nan,
                    "distance_min": np.nan,
                    "at_step": "",
                    "pair": "",
                    "margin_check": str(reason) if isinstance(reason, str) else "",
                }
            )
            continue
        q, qd, qdd = trajectory(rows, avoidance.sizes)
        check = check_trajectory(avoidance, q, tolerance)
        binds = binding_steps(avoidance, q, qd, qdd)
        out.append(
            {
                "solver": row["solver"],
                "status": row.get("status", ""),
                "steps": int(q.shape[0]),
                "binding_share": float(np.mean(binds)),
                "distance_min": check.minimum,
                "at_step": int(rows["step"].sort_values().unique()[check.step]),
                "pair": check.pair,
                "margin_check": "held" if check.violation is None else check.violation,
            }
        )
    return pd.DataFrame(out)


def collision_section(meta: dict[str, Any], summary: pd.DataFrame | None, steps: pd.DataFrame | None) -> str:
    """The Markdown of the section."""
    spec = meta["resolved_problem"]["collision"]
    lines = [
        "## Collision avoidance between arms",
        "",
        f"Capsules of radius {spec['radius']:g} m on bodies {spec['links']} of every arm, kept at least "
        f"d_s = {spec['margin']:g} m apart by the discrete damper of `qpbench.model.collision` (kp = "
        f"{spec['stiffness']:g} 1/s^2, kd = {spec['damping']:g} 1/s), arm pairs: {spec['pairs']}. "
        "Recomputed from the recorded states with coal: `binding_share`, the share of recorded steps on "
        "which the applied qdd meets a collision row with equality (within 1e-6 max(1, |h|) m/s^2); "
        "`distance_min`, the least distance between two capsules of different arms over the run (m), and "
        "where; "
        f"`margin_check`, the recorded run against d_s - {spec['tolerance']:g} m.",
        "",
    ]
    if summary is None or steps is None or not len(steps):
        return "\n".join([*lines, "No closed-loop records.", ""])
    table = collision_rows(meta, summary, steps)
    if table.empty:
        return "\n".join([*lines, "No solver recorded steps.", ""])
    table = table.assign(
        binding_share=table["binding_share"].map(lambda v: f"{100 * v:.1f} %" if np.isfinite(v) else "-"),
        distance_min=table["distance_min"].map(lambda v: f"{v:.5f}" if np.isfinite(v) else "-"),
    )
    lines += [markdown_table(table, list(table.columns)), ""]
    return "\n".join(lines)
