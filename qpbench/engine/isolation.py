"""Process isolation: one backend's rollout or replay in a worker process of its own.

In-process, :func:`qpbench.backends.guarded_solve` turns every Python-level failure of a backend
into a failed step, but native code can still take the process down (``abort``, a segmentation
fault) or hang without returning to the interpreter. With isolation (``qpbench run --isolate``)
each backend's work runs in a forked child:

- the child reports each finished step through a shared counter and sends its result back
  through a pipe;
- the parent watches it: a child that dies (any exit without a result, or a signal) gives a
  failed result naming the signal and the last step reached; a child with no progress for
  longer than the per-step budget, or past the run budget, is killed and recorded the same way.

The fork inherits the problem, the instance and the reference sequence, so nothing is pickled
on the way in; the result (a :class:`qpbench.engine.simulate.Rollout` or a
:class:`qpbench.engine.replay.ReplayResult`) is pickled on the way back. ``qpbench bench`` measures what
this costs against an in-process rollout.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from qpbench.core.budget import TimeBudget


@dataclass
class WorkerFailure:
    """Why an isolated worker produced no result: ``reason``, and the last step it finished
    (``step``, -1 before the first)."""

    reason: str
    step: int


def _context():
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


def _child(work: Callable[[Callable[[int], None]], Any], progress, connection) -> None:
    """The worker: run ``work`` with a progress callback, send its result (or the exception's
    text), exit without running the parent's exit handlers."""
    status = 0
    try:

        def tick(k: int) -> None:
            progress.value = k

        result = work(tick)
        connection.send(("ok", result))
    except BaseException as exc:  # reported to the parent, which records it
        try:
            connection.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}"))
        except BaseException:
            status = 1
    finally:
        connection.close()
    os._exit(status)


def run_isolated(
    work: Callable[[Callable[[int], None]], Any],
    budget: TimeBudget | None = None,
    poll: float = 0.05,
    unit: str = "step",
) -> Any:
    """``work(tick)`` in a worker process (``tick(k)`` reports that ``unit`` ``k`` finished: a
    step, or for the conformance suite a call of the backend); its return value, or a
    :class:`WorkerFailure` when the worker crashed, raised, or passed its time budget (it is then
    killed). Ctrl-C kills the worker and propagates."""
    budget = budget or TimeBudget(None, None)
    context = _context()
    progress = context.Value("q", -1, lock=False)
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(work, progress, sender), daemon=True)
    start = time.perf_counter()
    process.start()
    sender.close()
    last_step, last_change = -1, start
    try:
        while True:
            if receiver.poll(poll):
                try:
                    kind, payload = receiver.recv()
                except (EOFError, OSError):
                    break  # the worker died while sending: reported below
                except Exception as exc:  # not the worker's message: another process wrote the pipe
                    _kill(process)
                    return WorkerFailure(
                        f"the worker process's answer could not be read ({type(exc).__name__}: {str(exc)[:120]}): "
                        "something else wrote into its pipe (a process the backend forked?)",
                        int(progress.value),
                    )
                process.join()
                if kind == "ok":
                    return payload
                return WorkerFailure(f"the worker process raised {payload.strip()}", int(progress.value))
            if not process.is_alive():
                break
            now = time.perf_counter()
            step = int(progress.value)
            if step != last_step:
                last_step, last_change = step, now
            if budget.step is not None and now - last_change > budget.step:
                _kill(process)
                return WorkerFailure(
                    f"{unit} {step + 1} made no progress for {budget.step:g} s (the per-step time "
                    "budget, --step-budget); the worker process was killed",
                    step,
                )
            if budget.run is not None and now - start > budget.run:
                _kill(process)
                return WorkerFailure(
                    f"the run passed its time budget of {budget.run:g} s (--run-budget) at {unit} "
                    f"{step + 1}; the worker process was killed",
                    step,
                )
    except BaseException:
        _kill(process)
        raise
    finally:
        receiver.close()
    process.join()
    return WorkerFailure(
        f"the worker process {_death(process.exitcode)} after {unit} {int(progress.value)} "
        "(a crash in the solver's native code?)",
        int(progress.value),
    )


def _kill(process) -> None:
    if process.is_alive():
        process.kill()
    process.join()


def _death(exitcode: int | None) -> str:
    """How a process ended, in words: ``died of SIGABRT``, ``exited with status 3``."""
    if exitcode is None:
        return "vanished"
    if exitcode < 0:
        try:
            return f"died of {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"died of signal {-exitcode}"
    return f"exited with status {exitcode} without a result"
