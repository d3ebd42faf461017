"""``qpbench robustness``: closed-loop task metrics against noise amplitude.

For each noise model (constant, linear, uniform, Gaussian), channel (dynamics, acceleration,
measurement) and amplitude, every solver drives the problem with that noise; a channel that does
not exist in a backend (the dynamics channel outside the dynamic solvers) is recorded as
``not-applicable``, never silently skipped. With the dynamics channel, the ``ntznn`` and ``znn``
solvers with linear activation also get a theory-vs-measured row (:mod:`qpbench.analysis.theory`):
the closed forms of Theorems 2-3 for constant and linear noise, the bound of Theorem 4 on the
residual's 2-norm for uniform and Gaussian noise (Gaussian: at 0.99 confidence over the run's
draws).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd
from threadpoolctl import threadpool_limits

from qpbench.apps.orchestrate import RunSpec, execute, linear_activation, solver_metadata
from qpbench.core.budget import TimeBudget
from qpbench.core.errors import QPBenchError
from qpbench.core.noise import NOISE_CHANNELS, NOISE_KINDS, Noise, NoiseSetting
from qpbench.engine.harness import Guard
from qpbench.engine.rundir import OutputDirectory
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.robustness import DATA_FILES, render_robustness, write_robustness  # noqa: F401 - its names too
from qpbench.spec.problem import Problem

#: ``qpbench.apps.robustness._linear``, as it was named before :mod:`qpbench.apps.orchestrate`.
_linear = linear_activation


def sweep_noise(
    problem: Problem,
    entries: list[SolverEntry],
    models: list[str],
    channels: list[str],
    amplitudes: list[float],
    seed: int | None = None,
    progress: Callable[[], None] | None = None,
    budget: TimeBudget | None = None,
    guard: Guard | None = None,
    threads: int = 1,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Run every (model, channel, amplitude, solver); return the robustness and theory tables.

    Each (model, channel, amplitude) is one closed-loop :class:`qpbench.apps.orchestrate.RunSpec`
    with that noise (seed ``seed``, default the problem's), run by
    :func:`qpbench.apps.orchestrate.execute` from one shared instance; the noise-free twins of the
    theory rows are rolled out once per solver. ``guard`` (or ``budget`` alone) bounds each
    rollout's steps and run; ``progress()`` is called after each rollout."""
    seed = problem.seed if seed is None else seed
    guard = guard or Guard(budget or TimeBudget())
    instance = instantiate(problem)
    tick = None if progress is None else (lambda label, total: lambda k: progress() if k < 0 else None)
    rows, theory, twins = [], [], {}
    for model in models:
        for channel in channels:
            for amplitude in amplitudes:
                setting = NoiseSetting(channel, Noise(model, float(amplitude), seed))
                spec = RunSpec(problem, tuple(entries), "closed-loop", guard, threads, noise=setting, limit_costs=False)
                result = execute(spec, progress=tick, say=lambda message: None, twins=twins, instance=instance)
                table = result.summary
                table.insert(1, "model", model)
                table.insert(2, "channel", channel)
                table.insert(3, "amplitude", float(amplitude))
                rows.append(table)
                if result.theory is not None:
                    theory.append(result.theory)
    return pd.concat(rows, ignore_index=True), (pd.concat(theory, ignore_index=True) if theory else pd.DataFrame())


def run_robustness(
    problem: Problem,
    entries: list[SolverEntry],
    models: list[str],
    channels: list[str],
    amplitudes: list[float],
    out: str | Path,
    guard: Guard | None = None,
    threads: int = 1,
    force: bool = False,
    progress: Callable[[], None] | None = None,
    say: Callable[[str], None] = lambda message: None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``qpbench robustness``: check the models and channels, :func:`sweep_noise`, and write the
    robustness directory ``out`` (:func:`qpbench.report.robustness.write_robustness`; checked
    before any work, replaced whole). Returns the robustness and theory tables."""

    for model in models:
        if model not in NOISE_KINDS:
            raise QPBenchError(f"unknown noise model {model!r}; known: {list(NOISE_KINDS)}")
    for channel in channels:
        if channel not in NOISE_CHANNELS:
            raise QPBenchError(f"unknown noise channel {channel!r}; known: {list(NOISE_CHANNELS)}")
    guard = guard or Guard()
    output = OutputDirectory(Path(out), "robustness", problem.hash, force=force, problem_name=problem.name)
    if output.replaces:
        say(f"qpbench: note: {output.replaces}")
    for stale in output.removed:
        say(f"qpbench: note: removed {stale.name}, left beside --out by a run that was killed")
    try:
        with threadpool_limits(limits=threads):
            table, theory = sweep_noise(
                problem, entries, models, channels, amplitudes, progress=progress, guard=guard, threads=threads
            )
        write_robustness(
            output.staging,
            problem,
            table,
            theory,
            solver_metadata(entries, threads, communication=problem.communication),
            threads,
            run_id=output.run_id,
            extra={"guard": guard.spec()},
        )
        output.commit()
    except BaseException:
        output.discard()
        raise
    return table, theory
