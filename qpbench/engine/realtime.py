"""The real-time closed loop's model: when each answer acts on the arms, and which steps are solved.

The loop (:func:`qpbench.engine.simulate.rollout`) builds the QP of step ``k`` from the state at
``t_k = k tau`` and asks a :class:`Scheduler` two things:

1. :meth:`Scheduler.wants_solve`: whether to solve it. Not when the event trigger holds
   (``trigger = "error"``: ``e_k < threshold``, with ``e_k`` the larger of the worst tracking error
   and the worst end-effector displacement since the last solve, both in m), nor, under measured
   latency, while the one solver is still busy with an earlier step (its answer has not arrived).
2. :meth:`Scheduler.command`: the joint accelerations that act during ``[t_k, t_{k+1})``: the
   newest answer that has arrived by ``t_k`` (the one computed from the latest state), else the
   last one applied (zero before the first arrives). Answers computed from older states than the
   one applied are never applied.

When it solves, the loop hands the answer to :meth:`Scheduler.submit` with its latency:

- ``latency = "none"``: delay 0, the answer acts from ``t_k`` (the ideal loop);
- ``"fixed"``: delay ``d = delay_steps`` (a transport delay; the solver is free at every step);
- ``"measured"``: latency ``L_k = (t_convert + t_solve [+ t_build]) / speed`` (s), delay
  ``d_k = ceil(L_k / tau)``; the solver is busy until ``k + max(d_k, 1)`` (a native solve cannot be
  interrupted, so it runs to its end even when its answer is dropped).

Step 0 is the start-up: the controller computes its first command before the arms move (that
solve carries one-time costs: loading compiled kernels, allocating workspaces), so under measured
latency its answer acts from ``t_0``; its latency is recorded, and it is never a deadline miss.

The answer of step ``k`` arrives at step ``k + d_k``. It misses its deadline when its latency
(``d tau`` for a fixed delay, ``L_k`` measured) exceeds ``deadline``; a missed answer is dropped
under ``on_miss = "hold"`` and applied when it arrives under ``"late"``.

A measured run depends on this machine's timings: it is not bit-reproducible, and its trace
(:class:`qpbench.core.records.RealtimeTrace`) records the latencies it had. A fixed delay and
event triggering are deterministic.

The iteration budget (``iterations``) is set where the backend is created
(:func:`budget_settings`): the backend's own iteration setting, the rounds of a distributed
solver, nothing for a dynamic solver (one update per step by construction) or a direct solve.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qpbench.backends import Backend, backend_class
from qpbench.core.records import RealtimeTrace
from qpbench.spec.realtime import RealtimeSection

SOLVED_HERE, SKIPPED_TRIGGER, SKIPPED_BUSY = 0, 1, 2


def _backend_type(backend: str | type[Backend]) -> type[Backend]:
    return backend if isinstance(backend, type) else backend_class(backend.split(":", 1)[0])


def budget_applies(backend: str | type[Backend], section: RealtimeSection | None) -> str | None:
    """Why ``backend`` (a registered name or a backend class) cannot run under ``section``'s
    iteration budget, or None when it can (no budget, or :meth:`Backend.iteration_budget` gives
    its settings)."""
    if section is None or section.iterations == 0:
        return None
    cls = _backend_type(backend)
    if cls.iteration_budget(section.iterations, {}) is not None:
        return None
    return (
        f"{cls.name} has no setting that caps its iterations per solve (Backend.iteration_budget), "
        f"so it cannot honour realtime.iterations = {section.iterations}"
    )


def budget_settings(
    backend: str | type[Backend], settings: dict[str, Any], section: RealtimeSection | None
) -> dict[str, Any]:
    """The settings that give ``backend`` the per-step iteration budget of ``section`` (merged over
    its own ``settings``, :meth:`Backend.iteration_budget`); none without a budget."""
    if section is None or section.iterations == 0:
        return {}
    return _backend_type(backend).iteration_budget(section.iterations, settings) or {}


def check_budget(backend: Backend, section: RealtimeSection | None) -> None:
    """Raise ``ValueError`` when ``backend`` has an iteration setting but was not created with the
    budget of ``section`` (the harness creates it so, :func:`budget_settings`)."""
    if section is None or section.iterations == 0 or backend.iteration_setting is None:
        return
    given = backend.settings.get(backend.iteration_setting)
    if given is None or given > section.iterations:
        raise ValueError(
            f"{backend.label}: the problem's realtime.iterations = {section.iterations} is passed through its "
            f"setting {backend.iteration_setting!r}, which is {given!r}: create it with "
            f"create_backend({backend.name!r}, {backend.iteration_setting}={section.iterations})"
        )


class Scheduler:
    """The per-step decisions of the real-time loop (module docstring) and their trace.

    Args:
        section: the problem's ``[realtime]`` section.
        period: the control period ``tau`` (s).
        joints: ``N``, the length of a command.
        steps: ``K + 1``, the number of steps the loop may record.
    """

    def __init__(self, section: RealtimeSection, period: float, joints: int, steps: int) -> None:
        self.section = section
        self.period = float(period)
        self.trace = RealtimeTrace(
            section.to_table(),
            np.zeros(steps, dtype=bool),
            np.zeros(steps, dtype=np.int8),
            np.full(steps, np.nan),
            np.full(steps, -1, dtype=np.int64),
            np.zeros(steps, dtype=bool),
            np.zeros(steps, dtype=bool),
            np.full(steps, -1, dtype=np.int64),
        )
        self._command = np.zeros(joints)
        self._applied_from = -1
        self._pending: list[tuple[int, int, np.ndarray]] = []  # (arrival step, source step, answer)
        self._free_at = 0  # measured latency: the first step the solver is free again
        self._last_positions: np.ndarray | None = None  # end effectors at the last solve (s, 3), m

    def wants_solve(self, k: int, worst_error: float, positions: np.ndarray) -> bool:
        """Whether to solve the QP of step ``k`` (``worst_error``: the largest tracking error at
        ``t_k``, m; ``positions``: the end effectors ``f_i(q_k)``, ``(s, 3)``, m)."""
        section = self.section
        if section.latency == "measured" and k < self._free_at:
            self.trace.skip[k] = SKIPPED_BUSY
            return False
        if section.trigger == "error" and self._last_positions is not None:
            moved = float(np.max(np.linalg.norm(positions - self._last_positions, axis=1), initial=0.0))
            if max(worst_error, moved) < section.threshold:
                self.trace.skip[k] = SKIPPED_TRIGGER
                return False
        self._last_positions = np.array(positions, dtype=float)
        self.trace.solved[k] = True
        return True

    def submit(self, k: int, x: np.ndarray, latency_ns: int, budget_hit: bool) -> None:
        """The answer ``x`` of step ``k``, whose solve took ``latency_ns`` (conversion, solve and,
        when ``count_build``, the build; ns, as measured on this machine)."""
        section, tau, trace = self.section, self.period, self.trace
        with np.errstate(over="ignore"):  # (inf for a tiny speed: an answer past the run, below)
            measured = float(np.float64(latency_ns) * 1e-9 / section.speed)
        if section.latency == "measured" and k == 0:  # the start-up (module docstring)
            seconds, periods, delay = 0.0, measured / tau, 0
            self._free_at = 1
        elif section.latency == "measured":
            seconds = measured
            periods = seconds / tau
            horizon = len(trace.delay)  # an answer due past the run's last step never acts
            if not periods <= horizon:  # (a tiny speed: past the run, or past the float range)
                delay = horizon
            else:
                delay = math.ceil(periods - 1e-12) if periods > 0 else 0
            self._free_at = k + max(delay, 1)
        elif section.latency == "fixed":
            delay = section.delay_steps
            periods, seconds = float(delay), delay * tau
        else:
            delay, periods, seconds = 0, 0.0, 0.0
        miss = seconds > section.deadline * (1 + 1e-12)
        trace.latency[k], trace.delay[k], trace.miss[k], trace.budget_hit[k] = periods, delay, miss, budget_hit
        if miss and section.on_miss == "hold":
            return
        self._pending.append((k + delay, k, np.array(x, dtype=float)))

    def command(self, k: int) -> np.ndarray:
        """The command that acts during step ``k``: the newest arrived answer, else the last one."""
        if self._pending:
            arrived = [p for p in self._pending if p[0] <= k]
            if arrived:
                _, source, x = max(arrived, key=lambda p: p[1])
                if source > self._applied_from:
                    self._command, self._applied_from = x, source
                self._pending = [p for p in self._pending if p[0] > k]
        self.trace.applied_from[k] = self._applied_from
        return self._command

    def trimmed(self, steps: int) -> RealtimeTrace:
        """The trace of the first ``steps`` recorded steps."""
        return self.trace.sliced(slice(0, steps))


def realtime_active(section: RealtimeSection | None) -> bool:
    """Whether ``section`` changes the loop (see :attr:`RealtimeSection.ideal`)."""
    return section is not None and not section.ideal
