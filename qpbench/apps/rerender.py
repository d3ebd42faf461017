"""``qpbench report DIR``: re-render whichever kind of output directory ``DIR`` is.

The kind is read from the files the directory holds: ``sweep.json`` (a sweep,
:func:`qpbench.apps.sweep.rerender`), ``robustness.csv`` (a robustness grid,
:func:`qpbench.report.robustness.render_robustness`), otherwise a run directory
(:func:`qpbench.report.run.render`, which names what is missing).
"""

from __future__ import annotations

from pathlib import Path

from qpbench.apps.sweep import rerender as rerender_sweep
from qpbench.core.errors import QPBenchError
from qpbench.report.robustness import render_robustness
from qpbench.report.run import render

#: the kinds of output directory, by the file that marks each (checked in this order)
KINDS = (("sweep", "sweep.json"), ("robustness", "robustness.csv"), ("run", "run.json"))


def directory_kind(path: str | Path) -> str:
    """``sweep``, ``robustness`` or ``run``: the kind of the output directory ``path`` (``run``
    when no marker is there, so that the run report says which of its files is missing)."""
    path = Path(path)
    return next((kind for kind, marker in KINDS if (path / marker).is_file()), "run")


def rerender(path: str | Path) -> Path:
    """Re-render the report of the output directory ``path`` from its files; returns the report's
    path. A directory that is not an output of qpbench, or whose files are missing or corrupt,
    raises a :class:`~qpbench.core.errors.QPBenchError` naming the directory or the file."""
    path = Path(path)
    if not path.is_dir():
        raise QPBenchError(
            f"{path}: no such directory; give the output directory of a qpbench run, robustness or sweep"
        )
    kind = directory_kind(path)
    if kind == "sweep":
        return rerender_sweep(path)
    if kind == "robustness":
        return render_robustness(path)

    try:
        return render(path)
    except FileNotFoundError as exc:
        raise QPBenchError(str(exc)) from None
