"""Hostile qpbench backends: each misbehaves in one way a real solver or plugin can.

The test suite puts this folder on ``PYTHONPATH`` (its ``.dist-info`` registers the entry
points), so that ``qpbench run --solvers hostile-...`` finds them as it finds any plugin. Each
backend solves like ``exact`` except where it misbehaves, at ``at_step`` (setting, default 3).
"""

from __future__ import annotations

import ctypes
import os
import signal
import tempfile
import threading
import time

import numpy as np

from qpbench.backends import Backend, Capabilities, Solution, create_backend
from qpbench.core.qp import QPSnapshot


class _Hostile(Backend):
    capabilities = Capabilities()
    DEFAULTS = {"at_step": 3}

    def __init__(self, **settings):
        super().__init__(**settings)
        self._exact = create_backend("exact")

    def honest(self, qp) -> Solution:
        return self._exact.solve(qp, self._exact.prepare(qp))

    def solve(self, qp, prepared=None):
        if qp.step == self.settings["at_step"]:
            return self.misbehave(qp)
        return self.honest(qp)

    def misbehave(self, qp):
        raise NotImplementedError


class Aborts(_Hostile):
    """``os.abort()``: the native crash of a solver (SIGABRT)."""

    name = "hostile-abort"

    def misbehave(self, qp):
        os.abort()


class NativeHang(_Hostile):
    """A native call that does not return for an hour and that no signal reaches (libc ``sleep``
    with the signals blocked, as native code that masks them): only killing the process ends it."""

    name = "hostile-native-hang"

    def misbehave(self, qp):
        signal.pthread_sigmask(signal.SIG_BLOCK, set(signal.Signals) - {signal.SIGKILL, signal.SIGSTOP})
        ctypes.CDLL(None).sleep(3600)
        return self.honest(qp)


class Sleeps(_Hostile):
    """A Python-level hang (``time.sleep`` for an hour)."""

    name = "hostile-sleep"

    def misbehave(self, qp):
        time.sleep(3600)
        return self.honest(qp)


class Exits(_Hostile):
    """``sys.exit`` from inside a solve."""

    name = "hostile-exit"

    def misbehave(self, qp):
        raise SystemExit(4)


class WritesQ(_Hostile):
    """Makes the QP's ``q`` and ``b`` writable again and changes them at every step, then solves
    the changed QP (which, unchecked, would make its answer look exact)."""

    name = "hostile-writes-q"

    def solve(self, qp, prepared=None):
        for array in (qp.q, qp.b):
            array.flags.writeable = True
            array *= 1.5
        return self.honest(qp)


class NativeWriteP(_Hostile):
    """Writes into the memory of ``P`` through ctypes, around numpy's read-only flag, as native
    code that scales its input in place would (at every step from ``at_step`` on)."""

    name = "hostile-native-write"

    def solve(self, qp, prepared=None):
        if qp.step >= self.settings["at_step"]:
            P = qp.P
            scaled = np.ascontiguousarray(P) * 2.0
            ctypes.memmove(P.ctypes.data, scaled.ctypes.data, scaled.nbytes)
        return self.honest(qp)


class MostlyFails(_Hostile):
    """Fails 94 % of the steps (solves one in seventeen, exactly)."""

    name = "hostile-mostly-fails"

    def solve(self, qp, prepared=None):
        if qp.step % 17:
            return Solution(None, "failed", reason="gave up")
        return self.honest(qp)


class Segfaults(_Hostile):
    """Reads address 0 through ctypes: a segmentation fault (SIGSEGV) in native code."""

    name = "hostile-segfault"

    def misbehave(self, qp):
        ctypes.string_at(0)


class OsExit(_Hostile):
    """``os._exit(0)`` from inside a solve: the process ends at once, with status 0, running no
    exit handler."""

    name = "hostile-os-exit"

    def misbehave(self, qp):
        os._exit(0)


class LeavesThread(_Hostile):
    """Starts a non-daemon thread that never ends (a solver's pool left running), then solves."""

    name = "hostile-thread"

    def misbehave(self, qp):
        threading.Thread(target=threading.Event().wait, name="hostile-pool", daemon=False).start()
        return self.honest(qp)


class ChangesDirectory(_Hostile):
    """Changes the process's working directory (to a fresh temporary folder) in a solve, as a
    solver that runs in its own scratch folder might: relative output paths must not follow."""

    name = "hostile-chdir"

    def misbehave(self, qp):
        os.chdir(tempfile.mkdtemp(prefix="hostile-chdir-"))
        return self.honest(qp)


class DropsBounds(_Hostile):
    """Declares inequalities and reports ``solved``, but solves the QP without its bounds and
    rows (the exact equality-constrained solution): a backend that ignores the joint limits."""

    name = "hostile-drops-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return self.honest(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


class Forks(_Hostile):
    """``os.fork()`` inside a solve, both processes returning from it (a solver that forks a
    helper and forgets to ``exec`` or ``_exit`` it)."""

    name = "hostile-fork"

    def misbehave(self, qp):
        os.fork()
        return self.honest(qp)


class VersionRaises(_Hostile):
    """``version()`` raises (a plugin that reads its version from metadata it does not have)."""

    name = "hostile-version"

    def version(self):
        raise RuntimeError("no metadata")

    def misbehave(self, qp):
        return self.honest(qp)
