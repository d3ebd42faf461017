"""Local worker processes that survive each other's crashes and die with their parent.

:class:`WorkerPool` runs one function over many items in ``workers`` processes, one item at a
time per process, and yields each item with its result as it finishes. Unlike
``concurrent.futures.ProcessPoolExecutor`` (whose pool is broken for good when one worker dies):

- a worker that dies while running an item (a native abort, a segmentation fault, a kill) yields
  that item with a :class:`WorkerCrash` naming the signal or exit code, and a fresh worker takes
  the remaining items; the other items are not affected;
- workers never outlive the parent: each asks the kernel to kill it when the parent dies
  (``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux) and also checks once a second that its parent is
  still the one that started it, so a parent killed with ``SIGKILL`` leaves no orphan blocked on
  a pipe;
- workers ignore ``SIGINT`` (a Ctrl-C in a terminal reaches the whole process group): the parent
  decides, and on an interrupt, an error or the end of the iteration it terminates every worker
  (``SIGTERM``, then ``SIGKILL`` after a grace period) before returning.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any

#: Seconds a terminated worker is given to exit before it is killed.
GRACE_SECONDS = 2.0
#: Seconds between a worker's checks that its parent is alive (the fallback to PR_SET_PDEATHSIG).
PARENT_CHECK_SECONDS = 1.0


@dataclass(frozen=True)
class WorkerCrash:
    """The result of an item whose worker process died while running it."""

    reason: str


def describe_exit(exitcode: int | None) -> str:
    """``killed by SIGABRT`` or ``exited with code 3``, from a process's exit code."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _die_with_parent(parent: int) -> None:
    """Make this process exit when ``parent`` (the pool's process) dies: the kernel's
    parent-death signal where available, and everywhere a watchdog thread that checks once a
    second that this process was not re-parented and that ``parent`` still exists (with a
    ``forkserver`` start the direct parent is the fork server, which exits with ``parent``)."""
    if sys.platform.startswith("linux"):
        try:
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    direct = os.getppid()

    def orphaned() -> bool:
        return os.getppid() != direct or not _alive(parent)

    if orphaned():  # the parent died before the request took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_CHECK_SECONDS)
            if orphaned():
                os._exit(1)

    threading.Thread(target=watch, name="qpbench-parent-watch", daemon=True).start()


def _worker_main(function: Callable[[Any], Any], conn, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not a handler inherited from the parent
    _die_with_parent(parent)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        index, item = message
        conn.send((index, function(item)))


class _Worker:
    def __init__(self, context, function: Callable[[Any], Any]) -> None:
        self.conn, child = context.Pipe(duplex=True)
        self.process = context.Process(
            target=_worker_main, args=(function, child, os.getpid()), name="qpbench-worker", daemon=True
        )
        self.process.start()
        child.close()
        self.task: tuple[int, Any] | None = None

    def stop(self) -> None:
        """Terminate the process (SIGTERM, then SIGKILL) and release its pipe."""
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(GRACE_SECONDS)
            if self.process.is_alive():
                self.process.kill()
        self.process.join()
        self.conn.close()


class WorkerPool:
    """``workers`` processes running ``function``; see the module docstring."""

    def __init__(self, function: Callable[[Any], Any], workers: int | None = None, context=None) -> None:
        self.function = function
        self.workers = max(1, workers or os.cpu_count() or 1)
        self.context = context or multiprocessing.get_context()

    def imap_unordered(self, items: Iterable[Any]) -> Iterator[tuple[Any, Any]]:
        """Yield ``(item, result)`` as items finish; ``result`` is a :class:`WorkerCrash` when the
        worker died. Every worker is terminated when this generator ends, is closed or raises
        (a ``KeyboardInterrupt`` in the parent included)."""
        pending = deque(enumerate(items))
        live: list[_Worker] = []
        idle: list[_Worker] = []
        try:
            while pending or any(w.task is not None for w in live):
                while pending and (idle or len(live) < self.workers):
                    worker = idle.pop() if idle else _Worker(self.context, self.function)
                    if worker not in live:
                        live.append(worker)
                    worker.task = pending.popleft()
                    try:
                        worker.conn.send(worker.task)
                    except OSError:  # it died while idle: the item goes to a fresh worker
                        pending.appendleft(worker.task)
                        live.remove(worker)
                        worker.stop()
                busy = [w for w in live if w.task is not None]
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
                for worker in busy:
                    index, item = worker.task
                    if worker.conn in ready:
                        try:
                            _, result = worker.conn.recv()
                        except Exception:  # noqa: BLE001 - died mid-message, or an unreadable one
                            pass
                        else:
                            worker.task = None
                            idle.append(worker)
                            yield item, result
                            continue
                    elif worker.process.sentinel not in ready:
                        continue
                    worker.process.join(GRACE_SECONDS)
                    live.remove(worker)
                    worker.task = None
                    worker.stop()
                    yield item, WorkerCrash(f"worker process {describe_exit(worker.process.exitcode)}")
        finally:
            for worker in live:
                try:
                    worker.stop()
                except Exception:  # noqa: BLE001 - the others must still be stopped
                    pass
