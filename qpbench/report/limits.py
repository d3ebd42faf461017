"""The joint-limits section of a run's ``report.md`` (problems with a ``[limits]`` section), drawn
from the run's saved records alone:

- the limited joints against their limits over time, per closed-loop solver: position as the
  fraction of the range used, ``(q - mid) / half-range`` (``±1`` on a limit), speed
  ``|qd_j| / v_j`` and acceleration ``|qdd_j| / a_j`` (1 on the limit), the largest over the
  joints that carry that limit, with the share of steps each limit type binds
  (``{type}_active`` of ``summary.csv``, :mod:`qpbench.analysis.binding`);
- the limit types one by one (``limit_costs.csv``, :mod:`qpbench.engine.limit_cost`): position,
  velocity, acceleration and torque, each with the share of steps it binds and the joint drift,
  task residual and tracking error it costs (the ``exact-structured`` closed loop against the
  same problem without that type);
- the active-set timeline of the open loop: bounds and rows of ``G x <= h`` (the torque limits)
  active per step (``active_bounds``, ``active_rows``, within ``1e-9 max(1, |bound|)``), per
  solver, and the share of steps with any bound or row active;
- the violation table (largest bound, inequality-row and equality violation, task residual), the infeasibility
  tables of a hard task (open loop and closed loop, :mod:`qpbench.analysis.infeasibility`) and the
  warm/cold table (for solvers that really warm start).
"""

from __future__ import annotations

import string
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from qpbench.analysis.binding import BOUND_TYPES, TOLERANCE
from qpbench.analysis.infeasibility import COLUMNS
from qpbench.core.robot import description_from_table, team_joint_limits
from qpbench.core.status import NOT_APPLICABLE
from qpbench.report.figures import envelope, save_figure
from qpbench.report.markdown import markdown_table
from qpbench.spec.limits import team_limits


def _team(resolved: dict[str, Any]) -> list[dict[str, np.ndarray]]:
    """Each arm's limits after the problem's overrides (the kinds not applied set to inf)."""
    robots = {
        name: description_from_table({k: v for k, v in table.items() if k != "name"}, name, "run.json")
        for name, table in resolved["robots"].items()
    }
    arms = team_limits(
        resolved["limits"]["overrides"], team_joint_limits([robots[name] for name in resolved["arms"]["robot"]])
    )
    applied = resolved["limits"]["apply"]
    for arm in arms:
        if "position" not in applied:
            arm["position_lower"][:], arm["position_upper"][:] = -np.inf, np.inf
        for kind in ("velocity", "acceleration"):
            if kind not in applied:
                arm[kind][:] = np.inf
    return arms


def _overrides(items: list[dict[str, Any]]) -> str:
    """``arm 2 joint 3: position_upper 2`` per override (every arm when no arm is named)."""
    if not items:
        return "none"
    parts = []
    for item in items:
        where = (f"arm {item['arm']} " if "arm" in item else "") + f"joint {item['joint']}"
        values = ", ".join(f"{k} {v:g}" for k, v in item.items() if k not in ("arm", "joint"))
        parts.append(f"{where}: {values}")
    return "; ".join(parts)


def usage(rows: pd.DataFrame, arms: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per step (sorted), the largest normalised usage of each limit over the joints and arms
    (module docstring), NaN where no joint carries that limit."""
    steps = np.sort(rows["step"].unique())
    out = {key: np.full(steps.size, np.nan) for key in ("position", "velocity", "acceleration")}
    by_arm = {int(arm): frame for arm, frame in rows.groupby("arm", sort=False)}  # one pass, not one per arm
    for arm_no, limits in enumerate(arms, start=1):
        frame = by_arm.get(arm_no)
        if frame is None or frame.empty:
            continue
        frame = frame.sort_values("step")
        for j in range(limits["velocity"].size):
            lo, hi = limits["position_lower"][j], limits["position_upper"][j]
            series = {}
            if np.isfinite(lo) and np.isfinite(hi):
                series["position"] = np.abs(frame[f"q_{j}"].to_numpy() - (lo + hi) / 2) / ((hi - lo) / 2)
            if np.isfinite(limits["velocity"][j]):
                series["velocity"] = np.abs(frame[f"qd_{j}"].to_numpy()) / limits["velocity"][j]
            if np.isfinite(limits["acceleration"][j]):
                series["acceleration"] = np.abs(frame[f"qdd_{j}"].to_numpy()) / limits["acceleration"][j]
            for key, values in series.items():
                out[key] = np.fmax(out[key], values)
    out["t"] = rows.drop_duplicates("step").sort_values("step")["t"].to_numpy()
    return out


#: How the usage table is read; the binding shares' columns add :data:`ACTIVE_TEXT`.
USAGE_TEXT = (
    "Largest normalised usage over the joints and the run (1: on the limit; the test suite holds "
    "every joint to its limits to 1e-9)"
)
ACTIVE_TEXT = string.Template(
    ", and the share of the closed-loop steps each limit type binds (`*_active`: some joint's "
    "acceleration on that type's bound, or its torque on its limit, within $tolerance "
    "max(1, |bound|); `qpbench.analysis.binding`)"
)
ACTIVE_SET_TEXT = (
    "Share of the steps with a bound (or a row of `G x <= h`, the torque limits) active at the "
    "solver's point, and the most active at once."
)
VIOLATIONS_TEXT = (
    "Largest violation over the steps of each constraint family and the task residual `||A_eq x - b_eq||` (m/s^2)."
)
#: The limit types of the usage figure and table, in order.
USAGE_KINDS = ("position", "velocity", "acceleration")
WARM_COLUMNS = ["solver", "warm_start", "iterations_mean", "solve_time_median_us", "solve_time_p95_us"]


def limits_section(
    meta: dict[str, Any],
    summary: pd.DataFrame | None,
    steps: pd.DataFrame | None,
    table: pd.DataFrame | None,
    replays: pd.DataFrame | None,
    figures_dir: Path,
    costs: pd.DataFrame | None = None,
) -> str:
    """The Markdown of the section (figures written into ``figures_dir``); ``costs`` is the run's
    ``limit_costs.csv`` (None when the run has none)."""

    spec = meta["resolved_problem"]["limits"]
    lines = [
        "## Joint limits",
        "",
        f"Limits applied: {', '.join(spec['apply'])}; task: {spec['task']}"
        + (f" (penalty weight w = {spec['weight']:g})" if spec["task"] == "soft" else "")
        + f"; conversion gains kp = {spec['position_stiffness']:g} 1/s^2, kd = {spec['position_damping']:g} 1/s, "
        f"kv = {spec['velocity_gain']:g} 1/s; overrides: {_overrides(spec['overrides'])} "
        '(see the README, "Joint limits").',
        "",
    ]
    if summary is not None and steps is not None and len(steps):
        lines += _usage_lines(meta, summary, steps, figures_dir)
    lines += cost_lines(spec, costs)
    if table is not None and replays is not None and "active_bounds" in replays.columns:
        lines += _open_loop_lines(meta, table, replays, figures_dir)
    lines += closed_loop_infeasibility_lines(summary)
    return "\n".join(lines)


def _usage_lines(meta: dict[str, Any], summary: pd.DataFrame, steps: pd.DataFrame, figures_dir: Path) -> list[str]:
    """The limited joints against their limits: each solver's largest normalised usage per limit
    type (:func:`usage`, 1 on the limit), the share of the steps each type binds, and the usage
    figure (nothing when no solver of the summary has records)."""
    resolved = meta["resolved_problem"]
    spec, arms = resolved["limits"], _team(resolved)
    solvers = [row["solver"] for _, row in summary.iterrows() if (steps["solver"] == row["solver"]).any()]
    if not solvers:
        return []
    usages = {label: usage(steps[steps["solver"] == label], arms) for label in solvers}
    kinds = [k for k in USAGE_KINDS if any(np.isfinite(u[k]).any() for u in usages.values())]
    peaks = [
        {
            "solver": label,
            **{f"{k}_usage_max": float(np.nanmax(u[k])) if np.isfinite(u[k]).any() else np.nan for k in USAGE_KINDS},
        }
        for label, u in usages.items()
    ]
    if kinds:  # (none when every rollout stopped before a step's joints were recorded)
        _usage_figure(meta["problem"], usages, kinds, figures_dir / "limits_usage.png")
    active = [f"{kind}_active" for kind in BOUND_TYPES if kind in _applied(spec)]
    active = [c for c in active if c in summary.columns]
    peaks_frame = pd.DataFrame(peaks)
    if active:
        peaks_frame = peaks_frame.join(summary.set_index("solver")[active], on="solver")
    return [
        "### The limited joints against their limits",
        "",
        USAGE_TEXT + (ACTIVE_TEXT.substitute(tolerance=f"{TOLERANCE:g}") if active else "") + ":",
        "",
        markdown_table(peaks_frame, ["solver", *(f"{k}_usage_max" for k in USAGE_KINDS), *active]),
        "",
        *(["![limits](figures/limits_usage.png)", ""] if kinds else []),
    ]


def _usage_figure(problem: str, usages: dict[str, dict[str, np.ndarray]], kinds: list[str], target: Path) -> None:
    """One panel per limit type in ``kinds``: each solver's usage against time (s), the limit at 1."""
    fig, axes = plt.subplots(len(kinds), 1, figsize=(9, 2.7 * len(kinds)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for label, u in usages.items():
        for ax, key in zip(axes, kinds):
            ax.plot(u["t"], u[key], label=label, lw=1)
    for ax, key in zip(axes, kinds):
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{key} / limit")
    for ax in axes:
        if any(not line.get_label().startswith("_") for line in ax.lines):
            ax.legend(fontsize=7, ncol=2)
            break
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"{problem}: limited joints against their limits (largest over joints; 1 = limit)")
    save_figure(fig, target)


def _open_loop_lines(meta: dict[str, Any], table: pd.DataFrame, replays: pd.DataFrame, figures_dir: Path) -> list[str]:
    """The open loop's active set (shares of the steps, the timeline figure), its violations per
    constraint family, the infeasibility scores and warm against cold."""
    applicable = (
        table[table.get("status", pd.Series(index=table.index, dtype=object)).fillna("") != NOT_APPLICABLE]
        if "status" in table.columns
        else table
    )
    has_rows = "active_rows" in replays.columns and bool((replays["active_rows"].fillna(0) > 0).any())
    shares = _active_set_figure(meta["problem"], replays, figures_dir / "active_set_timeline.png")
    rows = ["steps_with_active_rows", "active_rows_max"] if has_rows else []
    lines = [
        "### Active set (open loop)",
        "",
        ACTIVE_SET_TEXT,
        "",
        markdown_table(pd.DataFrame(shares), ["solver", "steps_with_active_bounds", "active_bounds_max", *rows]),
        "",
        "![active set](figures/active_set_timeline.png)",
        "",
        "### Violations (open loop)",
        "",
        VIOLATIONS_TEXT,
        "",
        markdown_table(
            applicable,
            [
                "solver",
                "bound_violation_max",
                *(["inequality_violation_max"] if has_rows else []),
                "equality_violation_max",
                "task_residual_median",
                "task_residual_max",
                "primal_error_rel_max",
            ],
        ),
        "",
    ]
    lines += infeasibility_lines(applicable)
    warm = table[table["warm_start"].isin(["warm", "cold"])]
    if len(warm):
        lines += [
            "### Warm against cold (solvers that use a warm start)",
            "",
            markdown_table(warm, [*WARM_COLUMNS, "primal_error_rel_max"]),
            "",
        ]
    return lines


def _active_set_figure(problem: str, replays: pd.DataFrame, target: Path) -> list[dict[str, Any]]:
    """The open loop's active bounds and rows against time (s), one line per solver with a solved
    step (its envelope past :data:`~qpbench.report.figures.MAX_POINTS` steps:
    :func:`~qpbench.report.figures.envelope`), drawn to ``target``; each such solver's share of
    the steps with an active bound (row) and the most active at once, from every step."""
    fig, ax = plt.subplots(figsize=(9, 3.5))
    shares = []
    for label, rows in replays.groupby("solver"):
        rows = rows.sort_values("step")
        if (rows["status"] != "solved").all():
            continue
        rows_on = rows["active_rows"] if "active_rows" in rows.columns else pd.Series(0.0, index=rows.index)
        active = (rows["active_bounds"] + rows_on).to_numpy(dtype=float)
        drawn = envelope(active)  # (every step's count in the shares below; each run's extremes drawn)
        ax.plot(rows["t"].to_numpy()[drawn], active[drawn], lw=1, label=label)
        shares.append(
            {
                "solver": label,
                "steps_with_active_bounds": float((rows["active_bounds"] > 0).mean()),
                "active_bounds_max": float(rows["active_bounds"].max()),
                "steps_with_active_rows": float((rows_on > 0).mean()),
                "active_rows_max": float(rows_on.max()),
            }
        )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("active bounds and rows")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{problem}, open loop: active-set timeline")
    save_figure(fig, target)
    return shares


def _applied(spec: dict[str, Any]) -> list[str]:
    """The limit types a resolved ``[limits]`` section applies, in the order of :data:`BOUND_TYPES`."""
    return [kind for kind in BOUND_TYPES if kind in spec["apply"] or (kind == "torque" and spec.get("torque"))]


def cost_lines(spec: dict[str, Any], costs: pd.DataFrame | None) -> list[str]:
    """The table of the limit types one by one (``limit_costs.csv``): a row for each of position,
    velocity, acceleration and torque, with the share of steps it binds and what it costs
    (:mod:`qpbench.engine.limit_cost`); empty when the run recorded no costs."""
    if costs is None or not len(costs):
        return []
    applied = _applied(spec)
    by_kind = {row["limit"]: row for _, row in costs.iterrows()}
    rows = []
    for kind in BOUND_TYPES:
        if kind in by_kind:
            rows.append({**by_kind[kind].to_dict(), "applied": "yes"})
        else:
            rows.append({"limit": kind, "applied": "yes" if kind in applied else "no"})
    frame = pd.DataFrame(rows)
    first = costs.iloc[0]
    return [
        "### Each limit type: how often it binds and what it costs",
        "",
        "The share of the steps of the `exact-structured` closed loop at which each limit type binds "
        "(`steps_active`; as above), and what it costs: the same closed loop on the problem without that "
        "type (`without`: the types left), run with the report's run (`limit_costs.csv`, "
        "`qpbench.engine.limit_cost`). `drift_cost` = joint drift `max_j |q_j(T) - q_d,j|` (rad) with every "
        "limit minus without this one; `residual_cost` the same for the largest task residual "
        "`||A_eq x - b_eq||` (m/s^2). With every limit: joint drift "
        f"{first['joint_drift_max']:.3g} rad, task residual max {first['task_residual_max']:.3g} m/s^2 "
        f"(median {first['task_residual_median']:.3g}), tracking error max {first['tracking_error_max']:.3g} m.",
        "",
        markdown_table(
            frame,
            [
                "limit",
                "applied",
                "steps_active",
                "without",
                "joint_drift_max_without",
                "drift_cost",
                "task_residual_max_without",
                "residual_cost",
                "task_residual_median_without",
                "tracking_error_max_without",
            ],
        ),
        "",
    ]


def infeasibility_lines(table: pd.DataFrame) -> list[str]:
    """The open-loop infeasibility table (:mod:`qpbench.analysis.infeasibility`), when the
    reference certified steps infeasible (empty otherwise)."""

    if "infeasible_steps" not in table.columns or not (table["infeasible_steps"].fillna(0) > 0).any():
        return []
    return [
        "### Infeasible steps (open loop)",
        "",
        "Steps the reference certifies infeasible (both the interior-point and the active-set solver report "
        "it), and what each solver made of them: reported them infeasible (`detected`), returned a point "
        "(`wrong_point`, with the largest violation of a bound, inequality or equality such a point made, "
        "and its step) or failed without saying why (`failed`). The hard task's closed loop stops at its first "
        "infeasible step, so this sequence holds the hard QPs along the states of the task's soft form "
        "(`qpbench.analysis.infeasibility`).",
        "",
        markdown_table(table, ["solver", *COLUMNS]),
        "",
    ]


def closed_loop_infeasibility_lines(summary: pd.DataFrame | None) -> list[str]:
    """The closed-loop infeasibility table of a hard task (``infeasibility`` column of the
    summary, :func:`qpbench.analysis.infeasibility.closed_loop_stop`), when any rollout stopped."""

    if summary is None or "infeasibility" not in summary.columns:
        return []
    said = summary["infeasibility"].map(lambda v: v if isinstance(v, str) else "")  # NaN in a float column
    if not (said.ne("") & said.ne("completed")).any():
        return []
    return [
        "### Infeasible steps (closed loop)",
        "",
        "Each solver meets its own states; a rollout stops at the first step its solver does not solve, and "
        "that step is certified with the reference: `detected` (reported infeasible, and it is), "
        "`false-alarm` (reported infeasible, the reference solves it), `failed` (failed at an infeasible "
        "step without saying so), `failed-feasible`; `completed`: the rollout met no step its solver "
        "refused (the steps it met are not certified).",
        "",
        markdown_table(summary, ["solver", "status", "failed_step", "infeasibility"]),
        "",
    ]
