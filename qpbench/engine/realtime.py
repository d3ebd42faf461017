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
from qpbench.core.latency_trace import read_latencies
from qpbench.core.records import RealtimeTrace
from qpbench.model.plants.kinematic import semi_implicit_euler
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
        solver: the label of the solver that runs (whose latencies a ``trace`` file gives).
    """

    def __init__(self, section: RealtimeSection, period: float, joints: int, steps: int, solver: str = "") -> None:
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
        self._zero = np.zeros(joints)
        self._applied_from = -1
        self._applied_fallback = False  # the command is on_miss = "zero"'s zero acceleration
        self._missed_due = -1  # the newest source step whose missed answer was due by now
        self._misses: list[tuple[int, int]] = []  # (due step, source step) of missed answers
        # (arrival step, source step, answer, is the zero fallback)
        self._pending: list[tuple[int, int, np.ndarray, bool]] = []
        self._free_at = 0  # measured latency: the first step the solver is free again
        self._last_positions: np.ndarray | None = None  # end effectors at the last solve (s, 3), m
        self._active: np.ndarray | None = None  # the inequality rows active at the last solve
        self.deadline_steps = max(1, math.ceil(section.deadline / self.period - 1e-12))
        self._replayed = _replayed(section, solver, steps)
        self._profile = read_latencies(section.profile, solver, finite=True) if section.profile else None

    @property
    def compensates(self) -> bool:
        """Whether the QP of each step is built for the predicted state (``compensate``)."""
        return self.section.compensate == "predict"

    def horizon(self, k: int) -> int:
        """The steps after ``t_k`` at which the answer of step ``k`` acts when it is on time: the
        fixed delay, or (measured, trace) the deadline in whole periods plus the transport delay;
        0 for the start-up of a timed loop (step 0 acts at once)."""
        section = self.section
        if section.latency == "fixed":
            return section.delay_steps
        if section.timed:
            return 0 if k == 0 else self.deadline_steps + section.delay_steps
        return 0

    def pipeline(self, k: int, horizon: int) -> np.ndarray:
        """The commands that act during steps ``k, ..., k + horizon - 1`` as far as the loop knows
        at ``t_k`` (before step ``k``'s own solve): the answers already pending by their arrival,
        else the command held, ``(horizon, N)`` rad/s^2 (the rule of :meth:`command`, without
        changing the state)."""
        command, source = self._command, self._applied_from
        out = np.empty((horizon, command.size))
        for j in range(horizon):
            arrived = [p for p in self._pending if p[0] <= k + j and p[1] > source]
            if arrived:
                _, source, command, _ = max(arrived, key=lambda p: p[1])
            out[j] = command
        return out

    def build_point(self, k: int, q: np.ndarray, qd: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, int]:
        """Where the QP of step ``k`` is built from: ``(t_k, q, qd, k)`` itself, or, with
        ``compensate = "predict"``, the time ``t_{k+h}`` its answer will act (``h``:
        :meth:`horizon`) and the state predicted there from ``(q, qd)`` and the commands already
        in the pipeline (:meth:`pipeline`, :func:`predict_state`)."""
        if not self.compensates:
            return k * self.period, q, qd, k
        h = self.horizon(k)
        if h == 0:
            return k * self.period, q, qd, k
        q_h, qd_h = predict_state(q, qd, self.pipeline(k, h), self.period)
        return (k + h) * self.period, q_h, qd_h, k + h

    @property
    def lazy_build(self) -> bool:
        """Whether the loop asks :meth:`would_solve` before it builds a step's QP, and builds none
        for a step that does not solve (event triggering with the true state measured: the
        decision needs only the consensus state, :meth:`qpbench.model.scheme.SchemeBuilder.consensus_state`)."""
        return self.section.trigger == "error"

    def would_solve(self, k: int, worst_error: float, positions: np.ndarray) -> bool:
        """What :meth:`wants_solve` will answer for step ``k`` (the same rule, without recording)."""
        section = self.section
        if section.timed and k < self._free_at:
            return False
        if section.trigger == "error" and self._last_positions is not None:
            moved = float(np.max(np.linalg.norm(positions - self._last_positions, axis=1), initial=0.0))
            return max(worst_error, moved) >= section.threshold
        return True

    def wants_solve(self, k: int, worst_error: float, positions: np.ndarray) -> bool:
        """Whether to solve the QP of step ``k`` (``worst_error``: the largest tracking error at
        ``t_k``, m; ``positions``: the end effectors ``f_i(q_k)``, ``(s, 3)``, m)."""
        section = self.section
        if section.timed and k < self._free_at:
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

    def _periods(self, k: int, latency_ns: int, cpu_ns: int | None) -> float:
        """The latency of step ``k``'s solve in periods: measured (``clock``'s, over ``speed``,
        plus the profile's), or the trace's."""
        section, trace = self.section, self.trace
        if section.latency == "trace":
            periods = float(self._replayed[k])
            if not np.isfinite(periods):
                raise ValueError(
                    f"realtime.trace {section.trace}: step {k} solves in this run but started no solve in the "
                    "trace (NaN rt_latency): the trace is of another run (solver, trigger, deadline, speed)"
                )
            return periods
        with np.errstate(over="ignore", invalid="ignore"):  # (inf for a tiny speed: an answer past the run)
            wall = float(np.float64(latency_ns) * 1e-9 / section.speed / self.period)
            cpu = math.nan if cpu_ns is None else float(np.float64(cpu_ns) * 1e-9 / section.speed / self.period)
        trace.latency_wall[k], trace.latency_cpu[k] = wall, cpu
        periods = cpu if section.clock == "cpu" else wall
        if self._profile is not None:
            periods += float(self._profile[k % self._profile.size])
        return periods

    def submit(
        self,
        k: int,
        x: np.ndarray,
        latency_ns: int,
        budget_hit: bool,
        *,
        cpu_ns: int | None = None,
        duals: tuple[np.ndarray | None, ...] = (),
    ) -> None:
        """The answer ``x`` of step ``k``, whose solve took ``latency_ns`` on the wall clock and
        ``cpu_ns`` on the thread's CPU clock (conversion, solve and, when ``count_build``, the
        build; ns, as measured on this machine); ``duals``: its inequality and bound duals (the
        active-set changes, :func:`active_rows`)."""
        section, trace = self.section, self.trace
        self._record_active(k, duals)
        transport = section.delay_steps if section.timed else 0
        if section.timed:
            periods = self._periods(k, latency_ns, cpu_ns)
            if k == 0:  # the start-up (module docstring)
                delay = 0
                self._free_at = 1
            else:
                horizon = len(trace.delay)  # an answer due past the run's last step never acts
                if not periods <= horizon:  # (a tiny speed: past the run, or past the float range)
                    delay = horizon
                else:
                    delay = math.ceil(periods - 1e-12) if periods > 0 else 0
                self._free_at = k + max(delay, 1)
            late = k > 0 and periods > section.deadline / self.period * (1 + 1e-12)
        elif section.latency == "fixed":
            delay = section.delay_steps
            periods = float(delay)
            late = delay * self.period > section.deadline * (1 + 1e-12)
        else:
            delay, periods, late = 0, 0.0, False
        trace.latency[k], trace.delay[k], trace.miss[k], trace.budget_hit[k] = periods, delay, late, budget_hit
        arrival = k + delay + transport
        if self.compensates and not late:  # built for t_{k + horizon}: it acts exactly then
            arrival = max(arrival, k + self.horizon(k))
        if late:
            due = k + (self.deadline_steps + transport if section.timed else self.deadline_steps)
            self._misses.append((due, k))
            if section.on_miss == "zero":
                self._pending.append((due, k, self._zero, True))
            if section.on_miss != "late":
                return
        self._pending.append((arrival, k, np.array(x, dtype=float), False))

    def _record_active(self, k: int, duals: tuple[np.ndarray | None, ...]) -> None:
        """``active_changes[k]``: the rows whose activity changed since the previous solve."""
        active = active_rows(duals)
        if active is None:
            return
        previous = self._active
        if previous is not None and previous.size == active.size:
            self.trace.active_changes[k] = int(np.count_nonzero(previous != active))
        else:
            self.trace.active_changes[k] = int(np.count_nonzero(active))
        self._active = active

    def command(self, k: int) -> np.ndarray:
        """The command that acts during step ``k``: the newest arrived answer, else the last one
        (``fallback[k]`` says whether it stands in for a missed answer)."""
        if self._pending:
            arrived = [p for p in self._pending if p[0] <= k]
            if arrived:
                _, source, x, zero = max(arrived, key=lambda p: p[1])
                if source > self._applied_from:
                    self._command, self._applied_from, self._applied_fallback = x, source, zero
                self._pending = [p for p in self._pending if p[0] > k]
        if self._misses:
            self._missed_due = max([self._missed_due, *(s for due, s in self._misses if due <= k)])
            self._misses = [m for m in self._misses if m[0] > k]
        trace = self.trace
        trace.applied_from[k] = self._applied_from
        if self._applied_fallback:
            trace.fallback[k] = FALLBACK_ZERO
        elif self._missed_due > self._applied_from:
            trace.fallback[k] = FALLBACK_HELD
        return self._command

    def trimmed(self, steps: int) -> RealtimeTrace:
        """The trace of the first ``steps`` recorded steps."""
        return self.trace.sliced(slice(0, steps))


#: ``fallback`` of the trace: the last command held, zero acceleration commanded (on_miss = "zero")
FALLBACK_HELD, FALLBACK_ZERO = 1, 2
#: A dual counts as active when its magnitude passes this share of the largest one (and 1e-12):
#: interior-point solvers leave inactive duals small but nonzero.
ACTIVE_SHARE = 1e-6


def active_rows(duals: tuple[np.ndarray | None, ...]) -> np.ndarray | None:
    """Which inequality and bound rows are active in an answer, from its duals ``(y_ineq, y_box)``:
    ``|y_j| > max(1e-12, ACTIVE_SHARE max_j |y_j|)`` (bool, the rows of all given duals in order);
    None when it gives none."""
    given = [np.abs(np.asarray(y, dtype=float)).ravel() for y in duals if y is not None]
    if not given:
        return None
    values = np.concatenate(given)
    largest = float(np.max(values, initial=0.0)) if np.isfinite(values).all() else math.inf
    return values > max(1e-12, ACTIVE_SHARE * largest)


def _replayed(section: RealtimeSection, solver: str, steps: int) -> np.ndarray | None:
    """The latencies (periods) of ``trace`` for ``solver``, covering the run's ``steps``."""
    if section.latency != "trace":
        return None
    values = read_latencies(section.trace, solver or None)
    if values.size < steps:
        raise ValueError(
            f"realtime.trace {section.trace}: holds {values.size} steps of {solver or 'its solver'}, the run needs "
            f"{steps}: replay a run at least as long (or shorten this one, time.duration)"
        )
    return values


def predict_state(q: np.ndarray, qd: np.ndarray, commands: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The state after the ``commands`` (``(d, N)`` joint accelerations, rad/s^2, one per step),
    from ``(q, qd)``, by the loop's semi-implicit Euler step (``qd <- qd + tau a``, then
    ``q <- q + tau qd``; :func:`qpbench.model.plants.kinematic.semi_implicit_euler`, so that the
    prediction is the kinematic plant's own arithmetic, exact for it; the controller's model of
    the MuJoCo plant)."""
    q, qd = np.array(q, dtype=float), np.array(qd, dtype=float)
    for a in commands:
        semi_implicit_euler(q, qd, np.ascontiguousarray(a, dtype=float), period)
    return q, qd


def realtime_active(section: RealtimeSection | None) -> bool:
    """Whether ``section`` changes the loop (see :attr:`RealtimeSection.ideal`)."""
    return section is not None and not section.ideal
