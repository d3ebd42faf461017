"""The ``[realtime]`` section of a problem file: when the answer of each step's QP acts on the arms.

Without the section (or with ``latency = "none"``, ``trigger = "always"`` and ``iterations = 0``)
the closed loop is the ideal one: the QP built from the state at ``t_k`` is solved and its answer
acts from ``t_k`` itself, whatever the solve took. The section makes time, latency and compute
budgets act on the arms (the loop's model is in :mod:`qpbench.engine.realtime`):

- ``latency``: ``"none"`` (the ideal loop), ``"fixed"`` (a transport delay: the command computed
  from the state at ``t_k`` acts from ``t_{k + delay_steps}``; every step is solved) or
  ``"measured"`` (a compute latency: the step's measured time, conversion and solve, plus the
  build of the QP when ``count_build``, divided by ``speed``, rounded up to whole periods; one
  solver, busy until its answer arrives). ``speed = 0.1`` emulates a controller ten times slower
  than this machine. The arms keep the last applied command meanwhile (zero acceleration before
  the first arrives).
- ``deadline`` (s; default the period, and under ``latency = "fixed"`` the delay itself,
  ``max(delay_steps, 1)`` periods, so that a known pipeline delay is on time) and ``on_miss``: a
  step whose latency exceeds the deadline is a miss; ``"hold"`` drops the late answer and keeps the
  last command, ``"late"`` applies it when it arrives.
- ``iterations`` (0 = no cap): a per-step iteration budget, passed to every backend that iterates
  through its own setting (``Backend.iteration_setting``: OSQP's, ProxQP's and Clarabel's
  ``max_iter``, ...; the rounds of the distributed solvers); the dynamic solvers make one update
  per step by construction; a direct (KKT) solve has no iterations to cap; any other backend is
  labelled not applicable.
- ``trigger``: ``"always"`` or ``"error"`` (event-triggered solving): with ``"error"`` the QP of step
  ``k`` is solved only when ``e_k >= threshold`` (m), with ``e_k`` the larger of the worst tracking
  error ``max_i ||A_i(t_k) - r_d(t_k)||`` and the worst end-effector displacement since the last
  solve ``max_i ||f_i(q_k) - f_i(q_last)||``; otherwise the last command is kept. A threshold of 0
  solves every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.spec.checker import Checker

#: The keys of ``[realtime]``.
KEYS = {"latency", "delay_steps", "speed", "count_build", "deadline", "on_miss", "iterations", "trigger", "threshold"}
LATENCIES = ("none", "fixed", "measured")
ON_MISS = ("hold", "late")
TRIGGERS = ("always", "error")
#: Hard ceilings that keep a typo from asking for a run that cannot mean anything.
MAX_DELAY_STEPS = 100_000
MAX_ITERATIONS = 1_000_000


@dataclass(frozen=True)
class RealtimeSection:
    """``[realtime]``: latency (``none``, ``fixed`` with ``delay_steps``, ``measured`` with ``speed``
    and ``count_build``), ``deadline`` (s; None in the file means the period, or ``max(delay_steps, 1)`` periods under a fixed
    latency) and ``on_miss``, the
    per-step ``iterations`` budget, and the ``trigger`` with its ``threshold`` (m). The module
    docstring gives the model."""

    latency: str = "none"
    delay_steps: int = 0
    speed: float = 1.0
    count_build: bool = True
    deadline: float = 0.0  # resolved: the period when the file gives none
    on_miss: str = "hold"
    iterations: int = 0
    trigger: str = "always"
    threshold: float = 0.0

    @property
    def ideal(self) -> bool:
        """Whether the section leaves the loop as the ideal one (no latency, every step solved, no
        budget): the closed loop is then today's, bit for bit."""
        return self.latency == "none" and self.trigger == "always" and self.iterations == 0

    def to_table(self) -> dict[str, Any]:
        """The resolved table (every default filled in)."""
        return {
            "latency": self.latency,
            "delay_steps": self.delay_steps,
            "speed": self.speed,
            "count_build": self.count_build,
            "deadline": self.deadline,
            "on_miss": self.on_miss,
            "iterations": self.iterations,
            "trigger": self.trigger,
            "threshold": self.threshold,
        }

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], period: float) -> RealtimeSection:
        """Validate ``[realtime]`` (``period``: the control period, s, from which the default deadline
        is made)."""
        latency = ck.choice("realtime", "latency", LATENCIES, "none")
        delay = ck.integer("realtime", "delay_steps", 0)
        if delay > MAX_DELAY_STEPS:
            ck.fail("realtime.delay_steps", f"must be at most {MAX_DELAY_STEPS}, got {delay}")
        if delay and latency != "fixed":
            ck.fail("realtime.delay_steps", f'applies to latency = "fixed" only (latency is "{latency}")')
        speed = ck.number("realtime", "speed", 1.0, positive=True)
        if speed != 1.0 and latency != "measured":
            ck.fail("realtime.speed", f'applies to latency = "measured" only (latency is "{latency}")')
        count_build = table.get("count_build", True)
        if not isinstance(count_build, bool):
            ck.fail("realtime.count_build", f"must be true or false, got {count_build!r}")
        # a fixed delay is a pipeline: its answers are due when they act (docs/verdicts.md)
        default_deadline = max(delay, 1) * period if latency == "fixed" else period
        deadline = ck.number("realtime", "deadline", default_deadline, positive=True)
        iterations = ck.integer("realtime", "iterations", 0)
        if iterations > MAX_ITERATIONS:
            ck.fail("realtime.iterations", f"must be at most {MAX_ITERATIONS} (0 for no cap), got {iterations}")
        trigger = ck.choice("realtime", "trigger", TRIGGERS, "always")
        threshold = ck.number("realtime", "threshold", 0.0)
        if threshold and trigger != "error":
            ck.fail("realtime.threshold", f'applies to trigger = "error" only (trigger is "{trigger}")')
        return cls(
            latency,
            delay,
            speed,
            count_build,
            deadline,
            ck.choice("realtime", "on_miss", ON_MISS, "hold"),
            iterations,
            trigger,
            threshold,
        )
