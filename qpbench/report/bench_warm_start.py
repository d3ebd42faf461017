"""``bench.md``'s section 10: warm start against cold, from ``bench.json``'s ``warm_start``
(:mod:`qpbench.apps.bench.warm_start`), in the run report's columns (:mod:`qpbench.report.warm_start`)."""

from __future__ import annotations

from typing import Any

import pandas as pd

from qpbench.report.markdown import markdown_table
from qpbench.report.warm_start import BY_CHANGES_COLUMNS, SUMMARY_COLUMNS


def warm_start_bench_section(results: dict[str, Any]) -> list[str]:
    """The section's Markdown lines, or none when the bench did not measure it."""
    gains = results.get("warm_start")
    if not gains or not gains.get("summary"):
        return []
    replayed = "every step" if gains.get("steps") is None else f"steps 0 to {gains['steps']}"
    lines = [
        "## 10. Warm start against cold on the time-varying sequences",
        "",
        f"Each solver that warm starts (high-accuracy settings) replays {replayed} of the reference sequence of "
        f"{', '.join(gains['problems'])} warm and cold, one run after the other in this process on the same QPs. "
        "At every step both solved: the ratio warm/cold of its iterations (steps where the cold solve counted at "
        "least one) and of its solve time, percentiles over the steps; then the medians by the number of bounds "
        "and rows entering or leaving the reference's active set at the step (`qpbench.analysis.warm_start`). "
        "Below 1 the warm start gains. The time ratios carry the machine's noise, the iteration ratios do not.",
        "",
        markdown_table(pd.DataFrame(gains["summary"]), ["problem", *SUMMARY_COLUMNS]),
        "",
    ]
    if gains.get("measured"):  # a section measured apart from the others (when, and on what load)
        lines[2:2] = [f"Measured {gains['measured']}.", ""]
    if gains.get("by_changes"):
        lines += [markdown_table(pd.DataFrame(gains["by_changes"]), ["problem", *BY_CHANGES_COLUMNS]), ""]
    return lines
