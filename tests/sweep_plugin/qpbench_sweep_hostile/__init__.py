"""Backends that misbehave on purpose (see this plugin's README): each solves like ``exact``
(the Schur-complement KKT solve) until step ``at_step`` of a run, then misbehaves."""

from __future__ import annotations

import faulthandler
import os
import time

from qpbench.backends import Solution
from qpbench.backends.exact import ExactCholesky


class _Hostile(ExactCholesky):
    DEFAULTS = {**ExactCholesky.DEFAULTS, "at_step": 2}

    def setup(self, dims, qp=None):
        super().setup(dims, qp)
        self.step = 0

    def solve(self, qp, prepared=None):
        step, self.step = self.step, self.step + 1
        if step >= self.settings["at_step"]:
            return self.misbehave(qp, prepared)
        return ExactCholesky.solve(self, qp, prepared)

    def misbehave(self, qp, prepared):
        raise NotImplementedError


class Abort(_Hostile):
    name = "sweep-abort"

    def misbehave(self, qp, prepared):
        faulthandler.disable()  # no stack dump in the test logs: the abort is the point
        os.abort()


class Exit(_Hostile):
    name = "sweep-exit"

    def misbehave(self, qp, prepared):
        raise SystemExit(3)


class Fail(_Hostile):
    name = "sweep-fail"

    def misbehave(self, qp, prepared):
        return Solution(None, "failed", reason=f"sweep-fail refuses step {self.step - 1}")


class Diverge(_Hostile):
    name = "sweep-diverge"

    def misbehave(self, qp, prepared):
        solution = ExactCholesky.solve(self, qp, prepared)
        solution.x = solution.x * 1e6
        return solution


class Slow(_Hostile):
    name = "sweep-slow"
    DEFAULTS = {**ExactCholesky.DEFAULTS, "at_step": 0, "delay": 0.02}

    def setup(self, dims, qp=None):
        super().setup(dims, qp)
        log = os.environ.get("QPBENCH_SWEEP_HOSTILE_LOG")
        if log:
            with open(log, "a") as handle:
                handle.write(f"{os.getpid()}\n")

    def misbehave(self, qp, prepared):
        time.sleep(self.settings["delay"])
        return ExactCholesky.solve(self, qp, prepared)
