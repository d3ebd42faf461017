"""A qpbenchmark test set over a ``qpbench export`` directory: qpbenchmark runs qpbench's QP
sequences (every step of a closed-loop run, with its bounds when the problem has joint limits)
against every solver it knows, with its own settings, tolerances and reports.

One documented command (the directory is named by ``QPBENCH_EXPORT``)::

    qpbench export pentagram-limited --out seq --steps 200
    QPBENCH_EXPORT=seq qpbenchmark "$(python -m qpbench.apps.testing.qpbench_sequence)" \
        --results-path seq/results.csv run --author NAME

(``--results-path`` is required: qpbenchmark's command has no default results file and stops with
``no path to save results to``; ``--solver daqp`` restricts it to one solver; qpbenchmark 2.7
writes its report only when every settings group has run, so do not restrict ``--settings``;
docs/qpbenchmark.md.) qpbenchmark loads this file by path
and instantiates the class named after it (``QpbenchSequence``). Problems are named
``<problem>_step_<k>``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from qpbenchmark import Problem, TestSet

from qpbench.apps.export import load_manifest, load_states, load_step

ENVIRONMENT = "QPBENCH_EXPORT"


class QpbenchSequence(TestSet):
    """The steps of a qpbench export directory (``$QPBENCH_EXPORT``, or ``path``) as a test set."""

    def __init__(self, path: str | Path | None = None) -> None:
        where = path if path is not None else os.environ.get(ENVIRONMENT)
        if not where:
            raise ValueError(f"set {ENVIRONMENT} to a `qpbench export` directory (or pass path)")
        self.path = Path(where)
        if not (self.path / "manifest.json").is_file():
            raise ValueError(f"{self.path}: no manifest.json; is this a `qpbench export` directory?")
        self.manifest = load_manifest(self.path)
        super().__init__()

    @property
    def title(self) -> str:
        return f"qpbench sequence: {self.manifest['problem']['name']} ({self.manifest['steps']} steps)"

    @property
    def description(self) -> str:
        return (
            f"The QPs of a closed-loop run of qpbench's {self.manifest['problem']['name']} "
            f"(problem hash {self.manifest['problem_hash'][:12]}), one per control step."
        )

    @property
    def sparse_only(self) -> bool:
        return False

    def __iter__(self) -> Iterator[Problem]:
        name = self.manifest["problem"]["name"]
        for k in load_states(self.path)["step"]:
            yield Problem.from_qpsolvers(load_step(self.path, int(k)), name=f"{name}_step_{int(k):06d}")


if __name__ == "__main__":  # the path qpbenchmark takes
    print(Path(__file__).resolve())
