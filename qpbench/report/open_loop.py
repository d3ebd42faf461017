"""The open loop's qpbenchmark metrics per settings group, rendered from ``run.json``'s
``settings_groups`` rows (:mod:`qpbench.apps.settings_groups`, :mod:`qpbench.analysis.settings_groups`)."""

from __future__ import annotations

from typing import Any

import pandas as pd

from qpbench.analysis.settings_groups import GROUPS, SHIFT, TIME_LIMIT
from qpbench.report.markdown import markdown_table

COLUMNS = ["group", "solver", "settings", "success_rate", "shgeom_time_ratio", "shgeom_time_s", "steps"]


def settings_groups_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The rows as a table, groups in qpbenchmark's order, solvers in the run's."""
    frame = pd.DataFrame(rows, columns=COLUMNS)
    return frame


def settings_groups_section(meta: dict[str, Any]) -> list[str]:
    """The report's section (Markdown lines), or nothing when the run has no open loop."""
    rows = meta.get("settings_groups")
    if not rows:
        return []
    tolerances = "; ".join(f"`{g}`: {t.primal:g}" for g, t in GROUPS.items())
    return [
        "### qpbenchmark's metrics per settings group",
        "",
        "As qpbenchmark computes them (`qpbench.analysis.settings_groups`): `success_rate` is the percentage of "
        "steps found (`solved`) with the primal residual, the dual residual and the duality gap all below the "
        f"group's tolerance ({tolerances}); `shgeom_time_ratio` is the shifted geometric mean of the runtimes "
        f"(solve plus conversion, s, after the warm-up steps; shift {SHIFT:g} s, a step not found counted at the "
        f"time limit {TIME_LIMIT:g} s) "
        "divided by the group's best. With that shift, runtimes of microseconds average almost arithmetically "
        "and a failed step weighs as much as a million solves. `settings`: `run` (the run's own), the group's "
        "configuration file whose entry the solver took, or `own` (not listed there).",
        "",
        markdown_table(settings_groups_frame(rows), COLUMNS),
        "",
    ]


def settings_groups_text(rows: list[dict[str, Any]]) -> str:
    """What ``qpbench run`` prints of the rows."""
    frame = settings_groups_frame(rows)
    return frame[["group", "solver", "success_rate", "shgeom_time_ratio"]].to_string(
        index=False, float_format=lambda v: f"{v:.4g}"
    )
