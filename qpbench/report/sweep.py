"""The report of a sweep directory (``qpbench sweep``): counts, failed cells and solver runs,
success rates, shifted geometric means and performance profiles across cells."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from qpbench.analysis.aggregate import (
    CELL_FAILED,
    CELL_STATUSES,
    INTERRUPTED,
    PENDING,
    RUN_OK,
    count,
    performance_profiles,
    shifted_geometric_means,
    success_rates,
)
from qpbench.analysis.settings_groups import GROUPS, relative_to_best
from qpbench.report.figures import performance_profile_figure
from qpbench.report.markdown import markdown_table


def render_sweep(name: str, results: pd.DataFrame, out: Path) -> str:
    """The report of the sweep ``name``: counts, failed cells and solver runs, success rates, shifted geometric
    means, performance profiles (the figure written under ``out / "figures"``)."""

    status = results["status"].astype(str) if len(results) else pd.Series(dtype=str)
    counts = count(results)
    lines = [f"# qpbench sweep: {name}", "", counts.describe() + ".", ""]
    lines += _missing_cells(results, status, counts) + _repeats(results)
    done = results[~status.isin(CELL_STATUSES)] if len(results) else results
    bad_runs = done[~done["status"].astype(str).isin(RUN_OK)] if len(done) else done
    if len(bad_runs):
        lines += [
            "## Failed or diverged solver runs",
            "",
            markdown_table(bad_runs, ["cell", "solver", "status", "failed_step", "reason"]),
            "",
        ]
    if len(done):
        lines += _settings_groups(done) + _across_cells(name, done.copy(), out)
    return "\n".join(lines)


def _missing_cells(results: pd.DataFrame, status: pd.Series, counts) -> list[str]:
    """The sections of the cells without a result: failed (with the reason), interrupted or not run."""
    lines: list[str] = []
    failed = results[status == CELL_FAILED] if len(results) else results
    if len(failed):
        lines += ["## Failed cells", ""] + [f"- {r.cell}: {r.reason}" for r in failed.itertuples()] + [""]
    not_run = results[status.isin((INTERRUPTED, PENDING))] if len(results) else results
    if len(not_run):
        lines += [
            "## Cells without results",
            "",
            f"{len(not_run)} cell(s) {'interrupted' if counts.interrupted else 'not run yet'}; "
            "`qpbench sweep` on the same file runs them (finished cells are kept).",
            "",
        ]
        lines += [f"- {r.cell}: {r.status}" for r in not_run.itertuples()] + [""]
    return lines


def _repeats(results: pd.DataFrame) -> list[str]:
    """The section of the cells that repeat another's result (``same_as``: seeds that cannot
    change a deterministic cell; :func:`qpbench.apps.sweep.seed_draws`)."""
    if "same_as" not in results.columns:
        return []
    repeated = results[results["same_as"].notna() & (results["same_as"].astype(str) != "")]
    first = repeated.groupby("cell", sort=False)["same_as"].first()
    if not len(first):
        return []
    return (
        [
            "## Cells that repeat another's result",
            "",
            f"{len(first)} cell(s) were not run: their seed cannot change the cell (the problem draws nothing from it: "
            "no random initial configuration, graph, noise or loss, nor a measured latency), so each records "
            "the result of the cell run with "
            "the first seed (its rows in results.csv are that cell's, but for its own cell, seed, problem_hash and "
            "noise_seed; column same_as names it); they count as cells "
            "below.",
            "",
        ]
        + [f"- {cell}: same as {source}" for cell, source in first.items()]
        + [""]
    )


def settings_groups_across_cells(done: pd.DataFrame) -> pd.DataFrame:
    """Per settings group (qpbenchmark's order) and solver, across the cells that report it
    (``qpbench sweep --settings-groups``; columns ``g_success_rate``, ``g_shgeom_time_s``,
    ``g_steps`` of :func:`qpbench.apps.sweep.cell_groups`): ``success_rate`` (%), the steps found
    over every cell's steps (each cell weighted by its steps); ``shgeom_time_s``, the geometric
    mean over the cells of each cell's shifted geometric mean of the runtimes (each cell weighs
    the same), and its ratio to the group's best; ``cells``, the cells it was replayed in."""
    rows = []
    for group in GROUPS:
        if f"{group}_success_rate" not in done.columns:
            continue
        part = done[["solver", f"{group}_success_rate", f"{group}_shgeom_time_s", f"{group}_steps"]].dropna()
        part.columns = ["solver", "rate", "time", "steps"]
        group_rows = []
        for solver, cells in part.groupby("solver", sort=False):
            steps = cells["steps"].astype(float)
            times = cells["time"][cells["time"] > 0]
            group_rows.append(
                {
                    "group": group,
                    "solver": solver,
                    "success_rate": float((cells["rate"] * steps).sum() / steps.sum()) if steps.sum() else np.nan,
                    "shgeom_time_s": float(np.exp(np.log(times).mean())) if len(times) else np.nan,
                    "cells": len(cells),
                }
            )
        for row, ratio in zip(group_rows, relative_to_best([r["shgeom_time_s"] for r in group_rows])):
            row["shgeom_time_ratio"] = ratio
        rows += group_rows
    return pd.DataFrame(
        rows, columns=["group", "solver", "success_rate", "shgeom_time_ratio", "shgeom_time_s", "cells"]
    )


def _settings_groups(done: pd.DataFrame) -> list[str]:
    """The section of qpbenchmark's metrics per settings group across cells, when the sweep has them."""
    table = settings_groups_across_cells(done)
    if not len(table):
        return []
    return [
        "## qpbenchmark's metrics per settings group",
        "",
        "Each cell replays its reference sequence in open loop with every solver (warm where it warm starts) at "
        "each group's settings, judged as qpbenchmark does (the run report's section of the same name). Across "
        "cells: `success_rate` is the percentage of all the cells' steps found within the group's tolerances; "
        "`shgeom_time_s` the geometric mean over the cells of each cell's shifted geometric mean of the runtimes "
        "(each cell weighs the same), `shgeom_time_ratio` that divided by the group's best.",
        "",
        markdown_table(table, list(table.columns)),
        "",
    ]


#: The columns of the report's table of every cell.
CELL_COLUMNS = [
    "problem",
    "seed",
    "noise_seed",
    "noise",
    "solver",
    "status",
    "success",
    "tracking_error_max",
    "joint_drift_max",
    "solve_time_median_us",
]


def _across_cells(name: str, done: pd.DataFrame, out: Path) -> list[str]:
    """The sections of the solver runs that finished: success rate and shifted geometric mean of
    the median solve time (us) per solver across instances, the performance profiles' figure, and
    every cell."""
    done["instance"] = (
        done["problem"].astype(str)
        + " / seed "
        + done["seed"].astype(str)
        + done["noise"].astype("string").fillna("").map(lambda n: f" / {n}" if n else "")
    )
    success = done.pivot_table(index="instance", columns="solver", values="success", aggfunc="first")
    cost = done.assign(cost=done["solve_time_median_us"].where(done["success"].astype(bool))).pivot_table(
        index="instance", columns="solver", values="cost", aggfunc="first", dropna=False
    )
    table = pd.DataFrame(
        {
            "success_rate": success_rates(success.fillna(False)),
            "shifted_geomean_time": shifted_geometric_means(cost),
        }
    ).reset_index(names="solver")
    performance_profile_figure(
        performance_profiles(cost),
        out / "figures" / "performance_profile.png",
        f"{name}: performance profiles (median solve time)",
    )
    return [
        "## Across cells",
        "",
        "`success_rate`: fraction of instances (problem, seed, noise) solved; `shifted_geomean_time`: "
        "shifted geometric mean of the median solve time (shift 10 µs, failures at 10 times the worst), "
        "relative to the best solver (see `qpbench.analysis.aggregate`).",
        "",
        markdown_table(table, ["solver", "success_rate", "shifted_geomean_time"]),
        "",
        "![performance profiles](figures/performance_profile.png)",
        "",
        "## Every cell",
        "",
        markdown_table(done, CELL_COLUMNS),
        "",
    ]
