"""The ``[metrics]`` section of a problem file: the window of the task metrics and success."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.spec.checker import Checker
from qpbench.spec.section import Section


@dataclass(frozen=True)
class MetricsSection(Section):
    """``[metrics]``: the task metrics are taken for ``t >= transient`` (s), solve times after
    ``warmup_steps``; a rollout succeeds with a largest tracking error of ``success_error`` (m).
    A transient as long as the run (a run shortened with ``--set time.duration=...``) is not an
    error: the metrics clip it to half the run and say so (:func:`qpbench.analysis.metrics.clipped_transient`)."""

    transient: float = 0.0
    warmup_steps: int = 10
    success_error: float = 1e-3

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> MetricsSection:
        return cls(
            ck.number("metrics", "transient", 0.0),
            ck.integer("metrics", "warmup_steps", 10),
            ck.number("metrics", "success_error", 1e-3, positive=True),
        )
