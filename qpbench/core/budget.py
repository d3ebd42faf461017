"""Time budgets of a backend's run: how long one solve, and one whole run, may take.

A :class:`TimeBudget` has a per-step budget (s, the solve of one QP, conversion included; the
closed loop's plant step is held to it too) and a per-run budget (s, a whole rollout or replay,
the backend's setup and the building of the QPs included). Both are checked after each step.
A solve that does not return is interrupted by a watchdog thread when the run is on the main
thread: the thread sends ``SIGUSR1`` to the main thread, whose handler raises
:class:`BudgetExceeded` inside the solve, and :func:`qpbench.backends.guarded_solve` turns it
into a failed step. That reaches Python code (a sleeping or looping solver); native code that
never returns to the interpreter is out of its reach: run such a backend with process isolation
(``--isolate``, :mod:`qpbench.engine.isolation`), where the parent kills the worker.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

#: The progress listeners of this process (:func:`listening`): each is called after every
#: guarded call of a backend (:func:`qpbench.backends.guarded_solve`, ``guarded_setup``) returns.
_LISTENERS: list[Callable[[], None]] = []


def backend_call_returned() -> None:
    """Tell this process's progress listeners that a guarded call of a backend returned (an
    isolated worker's parent counts them as progress, :mod:`qpbench.engine.isolation`)."""
    for listener in _LISTENERS:
        listener()


@contextmanager
def listening(listener: Callable[[], None]) -> Iterator[None]:
    """Call ``listener`` after every guarded call of a backend while the block runs."""
    _LISTENERS.append(listener)
    try:
        yield
    finally:
        _LISTENERS.remove(listener)


#: Defaults (s): generous for the QPs qpbench builds (microseconds to milliseconds a step).
DEFAULT_STEP_BUDGET = 60.0
DEFAULT_RUN_BUDGET = 3600.0


class BudgetExceeded(BaseException):
    """Raised inside a solve that passed its budget (a BaseException, so that a backend's own
    ``except Exception`` does not swallow it)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


@dataclass(frozen=True)
class TimeBudget:
    """Per-step and per-run wall-clock budgets in seconds (None: unbounded).

    Attributes:
        step: the longest one solve (``prepare`` and ``solve``) may take, s.
        run: the longest one backend's rollout or replay may take, s.
    """

    step: float | None = DEFAULT_STEP_BUDGET
    run: float | None = DEFAULT_RUN_BUDGET

    def __post_init__(self) -> None:
        for name in ("step", "run"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ValueError(f"the {name} time budget must be a positive number of seconds, got {value!r}")

    def spec(self) -> dict[str, Any]:
        """The budgets as recorded in ``run.json``."""
        return {"step_s": self.step, "run_s": self.run}

    def step_message(self, seconds: float, what: str = "the solve") -> str:
        return f"{what} took {seconds:.3g} s, over the per-step time budget of {self.step:g} s (--step-budget)"

    def run_message(self, step: int) -> str:
        return (
            f"the run passed its time budget of {self.run:g} s (--run-budget) at step {step}; "
            "the remaining steps were not run"
        )


class Watchdog:
    """Interrupts a solve that passes the per-step budget, or the run budget, on the main thread.

    Use as a context manager around a rollout or a replay, and hand it to
    :func:`qpbench.backends.guarded_solve`, which calls :meth:`begin` and :meth:`end` around each
    solve. Off the main thread (no signal
    handler can be installed there) it only keeps the clock: the budgets are then checked after
    each step.
    """

    POLL = 0.05  # s between the watchdog thread's checks

    def __init__(self, budget: TimeBudget | None) -> None:
        self.budget = budget or TimeBudget(None, None)
        self.run_start = time.perf_counter()
        self.run_deadline = math.inf if self.budget.run is None else self.run_start + self.budget.run
        self._solve_start: float | None = None
        self._what = "the solve"
        self._per_step = True
        self._armed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._previous = None
        self._main = threading.main_thread().ident

    def __enter__(self) -> Watchdog:
        self.run_start = time.perf_counter()
        self.run_deadline = math.inf if self.budget.run is None else self.run_start + self.budget.run
        active = self.budget.step is not None or self.budget.run is not None
        if active and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGUSR1, self._interrupt)
            self._armed = True
            self._thread = threading.Thread(target=self._watch, name="qpbench-watchdog", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._armed:
            signal.signal(signal.SIGUSR1, self._previous)
            self._armed = False

    def begin(self, what: str = "the solve", per_step: bool = True) -> None:
        """A solve starts (or, named by ``what``, another guarded part of a run: ``"the plant
        step"``, held to the same budgets; ``"the setup"``, with ``per_step`` false, held to the
        run budget alone, since a setup may rightly take longer than one solve)."""
        self._what = what
        self._per_step = per_step
        self._solve_start = time.perf_counter()

    def end(self) -> None:
        """The solve returned."""
        self._solve_start = None

    def expired(self) -> bool:
        """True once the run has passed its budget."""
        return time.perf_counter() > self.run_deadline

    def _overdue(self) -> str | None:
        start = self._solve_start
        if start is None:
            return None
        now = time.perf_counter()
        if self._per_step and self.budget.step is not None and now - start > self.budget.step:
            return self.budget.step_message(now - start, self._what) + " and was interrupted"
        if now > self.run_deadline:
            return (
                f"{self._what} was interrupted: the run passed its time budget of {self.budget.run:g} s (--run-budget)"
            )
        return None

    def _watch(self) -> None:
        while not self._stop.wait(self.POLL):
            if self._overdue() is not None:
                signal.pthread_kill(self._main, signal.SIGUSR1)
                self._stop.wait(self.POLL)  # one signal per poll at most

    def _interrupt(self, signum, frame) -> None:
        reason = self._overdue()
        if reason is not None:  # (the solve may have returned since the signal was sent)
            self._solve_start = None
            raise BudgetExceeded(reason)
