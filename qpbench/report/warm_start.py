"""The run report's warm-start section: per solver that warm starts, the per-step paired ratios
warm/cold of iterations and solve time (percentiles), and the gain against the active-set changes
per step (:mod:`qpbench.analysis.warm_start`), from ``open_loop.parquet`` and ``run.json``'s
``active_set_changes`` (the reference's, recorded for sequences with bounds or rows)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from qpbench.analysis.warm_start import gain_by_changes, gain_summary, paired_steps, warm_cold_pairs
from qpbench.core.atomic import write_with
from qpbench.report.markdown import markdown_table

FIGURE = "warm_start_gain.png"
SUMMARY_COLUMNS = [
    "solver",
    "steps",
    "iteration_ratio_p10",
    "iteration_ratio_p50",
    "iteration_ratio_p90",
    "time_ratio_p10",
    "time_ratio_p50",
    "time_ratio_p90",
]
BY_CHANGES_COLUMNS = ["solver", "changes_per_step", "steps", "iteration_ratio_median", "time_ratio_median"]


def warm_start_tables(
    frame: pd.DataFrame, changes: dict[str, list[int]] | None
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, pd.DataFrame]]:
    """The summary (one row per solver), the medians by changes per step (empty without
    ``changes``) and each solver's paired steps."""
    pairs = {base: paired_steps(frame, base, changes) for base in warm_cold_pairs(frame)}
    summary = pd.DataFrame([gain_summary(p, base) for base, p in pairs.items()], columns=SUMMARY_COLUMNS)
    rows = [row for base, p in pairs.items() if changes is not None for row in gain_by_changes(p, base)]
    return summary, pd.DataFrame(rows, columns=BY_CHANGES_COLUMNS), pairs


def gain_figure(pairs: dict[str, pd.DataFrame], target: Path, title: str) -> None:
    """The time ratio warm/cold of each paired step against its active-set changes (log scale;
    the points jittered sideways by up to 0.3 so that equal counts stay visible), medians per count
    joined by a line."""
    fig, ax = plt.subplots(figsize=(7, 4))
    rng = np.random.default_rng(0)
    for k, (base, p) in enumerate(pairs.items()):
        ratio = p["time_ratio"].to_numpy()
        ok = np.isfinite(ratio) & (ratio > 0)
        x, y = p["changes"].to_numpy()[ok], ratio[ok]
        colour = f"C{k % 10}"
        ax.scatter(x + rng.uniform(-0.3, 0.3, x.size), y, s=4, alpha=0.3, color=colour)
        counts = np.unique(x)
        ax.plot(counts, [np.median(y[x == c]) for c in counts], "-o", ms=3, color=colour, label=f"{base} (median)")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("bounds and rows entering or leaving the reference active set at the step")
    ax.set_ylabel("solve time warm / cold")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    write_with(target, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def warm_start_section(meta: dict[str, Any], frame: pd.DataFrame | None, figures_dir: Path) -> str:
    """The section (Markdown), or ``""`` when no solver ran both warm and cold."""
    if frame is None or not len(frame) or not warm_cold_pairs(frame):
        return ""
    changes = meta.get("active_set_changes")
    summary, by_changes, pairs = warm_start_tables(frame, changes)
    lines = [
        "## Warm start against cold, step by step",
        "",
        "Each solver that warm starts ran twice on the same QPs; at every step both solved, the ratio warm/cold "
        "of its iterations (steps where the cold solve counted at least one) and of its solve time "
        "(`qpbench.analysis.warm_start`). Below 1 the warm start gains; percentiles over the steps.",
        "",
        markdown_table(summary, SUMMARY_COLUMNS),
        "",
    ]
    if changes is not None and len(by_changes):
        gain_figure(pairs, figures_dir / FIGURE, f"{meta['problem']}: warm-start gain against active-set changes")
        lines += [
            "Medians by the number of bounds and rows entering or leaving the reference's active set at the step "
            "(`qpbench.analysis.inequality_reference`); the figure plots every paired step.",
            "",
            markdown_table(by_changes, BY_CHANGES_COLUMNS),
            "",
            f"![warm-start gain](figures/{FIGURE})",
            "",
        ]
    return "\n".join(lines) + "\n"
