"""The ``[time]`` section of a problem file: the task's duration and the control period."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.spec.checker import Checker
from qpbench.spec.section import Section


@dataclass(frozen=True)
class TimeSection(Section):
    """``[time]``: the task's duration ``T`` and the control period ``tau`` (s), ``T / tau`` whole."""

    duration: float
    period: float = 0.001

    @property
    def steps(self) -> int:
        """Number of control periods; a run solves ``steps + 1`` QPs, at ``t = 0, tau, ..., T``."""
        return int(round(self.duration / self.period))

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> TimeSection:
        duration = ck.number("time", "duration", positive=True)
        period = ck.number("time", "period", 0.001, positive=True)
        steps = duration / period
        if not steps < 2**53:  # also inf: no whole number of steps to check, nor to run
            ck.fail(
                "time.period",
                f"{period} s makes {steps:.3g} steps of the duration {duration} s; a run has at most 2^53",
            )
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            ck.fail("time.period", f"{period} s does not divide the duration {duration} s into whole steps")
        return cls(duration, period)
