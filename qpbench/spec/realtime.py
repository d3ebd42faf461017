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
  last command, ``"late"`` applies it when it arrives, ``"zero"`` drops it and commands zero acceleration (the velocity held) from
  the step its answer was due until a newer answer arrives.
- ``clock``: ``"wall"`` (``time.perf_counter_ns``) or ``"cpu"`` (the loop thread's CPU time,
  ``time.thread_time_ns``: what the solve cost, not what else the machine ran meanwhile) counts
  toward a measured latency; both are recorded.
- ``delay_steps`` under ``latency = "measured"`` or ``"trace"``: a fixed transport delay after
  the compute (the answer of step ``k`` acts ``ceil(L_k / tau) + delay_steps`` steps later); the
  deadline applies to the compute ``L_k``.
- ``latency = "trace"`` with ``trace`` (a file, :mod:`qpbench.core.latency_trace`): the latencies of
  a recorded run of the same solver (its ``steps.parquet``) replayed step by step; the backend
  re-solves every step. ``profile`` (a file of the same form) under ``latency = "measured"``:
  a platform profile, its latency of step ``k`` (periods, cycled) added to each measured one.
- ``compensate``: ``"none"`` or ``"predict"`` (the QP of step ``k`` built for the state predicted,
  from the commands already in the pipeline, at the time its answer will act).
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
from pathlib import Path
from typing import Any

from qpbench.core.latency_trace import LatencyFileError, read_latencies, solvers_in
from qpbench.spec.checker import Checker

#: The keys of ``[realtime]``.
KEYS = {"latency", "delay_steps", "speed", "count_build", "deadline", "on_miss", "iterations", "trigger", "threshold"}
KEYS |= {"clock", "trace", "profile", "compensate"}
LATENCIES = ("none", "fixed", "measured", "trace")
ON_MISS = ("hold", "late", "zero")
CLOCKS = ("wall", "cpu")
COMPENSATE = ("none", "predict")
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
    clock: str = "wall"
    trace: str = ""  # a latency file (latency = "trace"), resolved to an absolute path
    profile: str = ""  # a latency file added to each measured latency (latency = "measured")
    compensate: str = "none"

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
            "clock": self.clock,
            "trace": self.trace,
            "profile": self.profile,
            "compensate": self.compensate,
        }

    @property
    def timed(self) -> bool:
        """Whether each solve's latency comes from a clock or a file (measured or trace), with one
        solver busy until it answers."""
        return self.latency in ("measured", "trace")

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], period: float) -> RealtimeSection:
        """Validate ``[realtime]`` (``period``: the control period, s, from which the default deadline
        is made)."""
        latency = ck.choice("realtime", "latency", LATENCIES, "none")
        delay = ck.integer("realtime", "delay_steps", 0)
        if delay > MAX_DELAY_STEPS:
            ck.fail("realtime.delay_steps", f"must be at most {MAX_DELAY_STEPS}, got {delay}")
        if delay and latency == "none":
            ck.fail("realtime.delay_steps", 'applies to latency = "fixed", "measured" or "trace" (latency is "none")')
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
        clock = ck.choice("realtime", "clock", CLOCKS, "wall")
        if clock != "wall" and latency != "measured":
            ck.fail("realtime.clock", f'applies to latency = "measured" only (latency is "{latency}")')
        trace = _latency_file(ck, table, "trace", latency, "trace", finite=False)
        profile = _latency_file(ck, table, "profile", latency, "measured", finite=True)
        compensate = ck.choice("realtime", "compensate", COMPENSATE, "none")
        if compensate != "none" and latency == "none":
            ck.fail("realtime.compensate", 'needs a latency to compensate (latency is "none")')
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
            clock,
            trace,
            profile,
            compensate,
        )


def _latency_file(ck: Checker, table: dict[str, Any], key: str, latency: str, needs: str, finite: bool) -> str:
    """The absolute path of ``[realtime]``'s latency file ``key`` (a path relative to the current
    folder, or absolute), checked to hold a latency sequence
    (:func:`qpbench.core.latency_trace.read_latencies`); "" when not given. It is required with
    ``latency = needs`` (for ``trace``) and refused with any other latency."""
    value = table.get(key, "")
    field = f"realtime.{key}"
    if not isinstance(value, str):
        ck.fail(field, f"must be the path of a latency file (.parquet or .csv), got {value!r}")
    if not value:
        if key == "trace" and latency == "trace":
            ck.fail(field, 'is required with latency = "trace" (a run\'s steps.parquet, or a .csv of step, rt_latency)')
        return ""
    if latency != needs:
        ck.fail(field, f'applies to latency = "{needs}" only (latency is "{latency}")')
    path = Path(value).expanduser().resolve()
    if not path.is_file():
        ck.fail(field, f"{value!r} is not a file")
    try:
        for solver in solvers_in(path) or [None]:
            read_latencies(path, solver, finite=finite)
    except LatencyFileError as exc:
        ck.fail(field, str(exc))
    return str(path)
