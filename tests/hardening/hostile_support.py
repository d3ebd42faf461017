"""Helpers the hardening tests share: hostile plugins on the path, one-line errors, short problems."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from qpbench.backends import Backend, create_backend
from qpbench.engine.solver_config import SolverEntry

HOSTILE = Path(__file__).resolve().parents[1] / "fixtures" / "hostile_plugin"


SHORT = ["--set", "time.duration=0.05", "--set", "metrics.transient=0"]
#: ``qpbench run`` of the exact backend on a short three-axis circle (both loops unless a test adds
#: ``--mode``): the run the output tests write, rewrite and break.
EXACT_RUN = ["run", "three-axis-circle", "--solvers", "exact", *SHORT]


def cli(args, cwd, timeout=240):
    """``qpbench ARGS`` in a subprocess that finds the hostile plugins."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOSTILE), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", "qpbench.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


BRIEF = ["time.duration=0.02", "metrics.transient=0"]


ROOT = Path(__file__).resolve().parents[2]


EXACT = SolverEntry("exact", "exact", {})


class Answers(Backend):
    """The exact answer, changed by ``change(solution)``."""

    name = "answers"

    def __init__(self, change=None, **settings):
        super().__init__(**settings)
        self.change = change

    def solve(self, qp, prepared=None):
        sol = create_backend("exact-lu").solve(qp)
        return self.change(sol) if self.change else sol


def nan_duals(sol):
    sol.y_eq = np.full_like(sol.y_eq, np.nan)
    return sol


def one_line_error(capsys) -> str:
    """The command's stderr, checked to be one ``qpbench: error:`` line and no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith("qpbench: error: ") and err.count("\n") == 1, err
    return err


TINY = ["--set", "time.duration=0.05", "--quiet", "--no-cache"]
