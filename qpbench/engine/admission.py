"""Whether a backend runs on a problem, and with which noise: decided once, before the loop.

:func:`admit` gives, for a problem and a created backend, the rollout's noise (the problem's, the
run's, or the dynamic backend's own) and either None (it runs) or why it does not (the rollout is
``not-applicable`` with that reason). A backend is not applicable when it lacks what the problem
needs: the noise's channel (a dynamic backend for the dynamics channel, the MuJoCo plant for
dynamics-side channels), inequalities for joint limits, coupled rows for collision avoidance, the
memory for a dense solve, or an iteration setting under ``realtime.iterations``
(:meth:`qpbench.backends.Backend.iteration_budget`).

:func:`admit_entries` is the harness's one decision, per problem and solver entry, before any loop
starts: for each loop role (``closed``: :func:`qpbench.engine.harness.closed_loop`; ``open``:
:func:`qpbench.engine.harness.open_loop`, one entry per warm/cold variant) it creates the backend
once, with its run settings (:func:`run_settings`), and admits it (:func:`admit` for the closed
loop; :func:`admit_replay` for the open loop, which replays the noise-free reference sequence).
The loops take these :class:`AdmittedEntry` and check nothing again; the run's metadata, memory
count and theory rows read the admitted backends, never a new instance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from qpbench.backends import Backend
from qpbench.core.budget import TimeBudget
from qpbench.core.noise import NoiseSetting
from qpbench.core.resources import dense_solver_reason
from qpbench.engine.realtime import budget_applies, budget_settings, check_budget
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.collision import coupled_rows_reason
from qpbench.model.plants import channel_applies
from qpbench.spec.problem import Problem


@dataclass(frozen=True)
class Admission:
    """The rollout's ``noise`` and, when the backend does not run, ``reason`` (None: it runs)."""

    noise: NoiseSetting | None
    reason: str | None = None

    @property
    def admitted(self) -> bool:
        """Whether the backend runs."""
        return self.reason is None


def resolve_noise(problem: Problem, noise: NoiseSetting | None | str = "problem") -> NoiseSetting | None:
    """The noise a run asks for: the problem's own ``[noise]`` for ``"problem"``, else ``noise``
    (a :class:`qpbench.core.noise.NoiseSetting` or None). The one place the string is read."""
    if isinstance(noise, str):
        if noise != "problem":
            raise ValueError(f"noise must be 'problem', a NoiseSetting or None, got {noise!r}")
        return problem.noise
    return noise


def admit(problem: Problem, backend: Backend, noise: NoiseSetting | None | str = "problem") -> Admission:
    """The admission of ``backend`` on ``problem``'s closed loop under ``noise`` (``"problem"``: the
    problem's own ``[noise]``), in the module docstring's order. Raises ``ValueError`` for a backend
    created with other settings than the run's (a dynamics noise or an iteration budget that differ)."""
    noise = run_noise(backend, resolve_noise(problem, noise))
    reason = _missing(problem, backend, noise)
    if reason is None:
        check_budget(backend, problem.realtime)
    return Admission(noise, reason)


def _missing(problem: Problem, backend: Backend, noise: NoiseSetting | None) -> str | None:
    """What ``backend`` lacks that ``problem`` under ``noise`` needs, or None."""
    if noise is not None and not noise.applies_to(backend.capabilities):
        return f"the {noise.channel} noise channel exists only in dynamic solvers; {backend.label} has none"
    if noise is not None and not channel_applies(problem.simulation.plant, noise.channel):
        return f"the {noise.channel} noise channel exists only in the mujoco plant (simulation.plant)"
    if problem.limits is not None and not backend.capabilities.inequalities:  # qpbench.model.limits
        return (
            f"{backend.label} cannot take bounds or inequalities "
            "(capabilities.inequalities is false); the problem has joint limits"
        )
    if problem.collision is not None and not backend.capabilities.coupled_rows:  # qpbench.model.collision
        return coupled_rows_reason(backend)
    too_large = dense_solver_reason(problem, backend.label) if backend.densifies else None
    if too_large is not None:  # (qpbench.core.resources: the other solvers of the run go on)
        return too_large
    return budget_applies(type(backend), problem.realtime)


def run_noise(backend: Backend, noise: NoiseSetting | None) -> NoiseSetting | None:
    """The noise of a rollout of ``backend`` asked to run under ``noise``: on the dynamics channel
    of a dynamic backend, the noise it was created with (its ``noise`` setting), which must be
    ``noise`` when one is asked for; a clear error when they differ (the harness gives a backend
    no setting after it is created)."""
    own = backend.noise if backend.capabilities.dynamic else None
    if own is None:
        if noise is not None and noise.channel == "dynamics" and backend.capabilities.dynamic:
            raise ValueError(
                f"{backend.label}: the run's noise is on the dynamics channel ({noise.label}), which is the "
                f"backend's own: create it with that noise, create_backend({backend.name!r}, "
                f"noise={noise.model.spec()!r}) (NoiseSetting.backend_settings), or run with noise=None"
            )
        return noise
    if noise is None:
        return NoiseSetting("dynamics", own)
    if noise.channel != "dynamics" or noise.model != own:
        raise ValueError(
            f"{backend.label}: it was created with the dynamics noise {own.spec()} but the run asks for "
            f"{noise.label}; a rollout has one noise: create the backend with the run's noise or without one"
        )
    return noise


def admit_replay(problem: Problem, backend: Backend) -> Admission:
    """The admission of ``backend`` on ``problem``'s open loop (the noise-free reference sequence,
    :func:`qpbench.engine.replay.replay`): what the QPs need (inequalities for joint limits,
    coupled rows for collision avoidance, the memory of a dense solve). A backend that cannot honour
    ``realtime.iterations`` replays without it, as in :func:`run_settings`."""
    reason = None
    if problem.limits is not None and not backend.capabilities.inequalities:
        reason = f"{backend.label} cannot take bounds or inequalities"
    elif problem.collision is not None and not backend.capabilities.coupled_rows:
        reason = coupled_rows_reason(backend)
    elif backend.densifies:
        reason = dense_solver_reason(problem, backend.label)
    return Admission(None, reason)


def run_settings(
    entry: SolverEntry, problem: Problem, budget: TimeBudget, noise: NoiseSetting | None | str = "problem"
) -> dict[str, Any]:
    """The run settings ``entry``'s backend is created with for ``problem``: its time ``budget``,
    the problem's ``[communication]`` channel, the noise (:func:`resolve_noise`) where its channel is the backend's own
    (:meth:`qpbench.core.noise.NoiseSetting.backend_settings`: the dynamics of a dynamic backend),
    and the problem's per-step iteration budget (``[realtime] iterations``) through the backend's
    own setting (:func:`qpbench.engine.realtime.budget_settings`)."""
    setting = resolve_noise(problem, noise)
    extra: dict[str, Any] = {} if setting is None else setting.backend_settings(entry.capabilities)
    if budget_applies(entry.backend, problem.realtime) is None:  # else the rollout is labelled not applicable
        overrides = budget_settings(entry.backend, entry.settings, problem.realtime)
        if overrides:
            extra["overrides"] = overrides
    return {"budget": budget, "communication": problem.communication, **extra}


@dataclass(frozen=True)
class AdmittedEntry:
    """A solver of one loop role, decided before the loop: its ``label`` (an open-loop variant's
    ``<label> (warm)``), ``mode`` (``closed``; in the open loop ``warm``, ``cold``, ``dynamic`` or
    ``-``), the configured ``entry`` (the variant's, with its ``warm_start``), the ``backend``
    created once with the run settings, its ``admission`` (noise, or why it does not run), the
    configured solver's label ``solver`` (the entry's of the configuration, whose variant it is)
    and ``iterations``, the per-step iteration budget it runs under (``[realtime] iterations``
    passed through its own setting, :func:`run_settings`; None: none, its solves run to the end)."""

    label: str
    mode: str
    entry: SolverEntry
    backend: Backend
    admission: Admission
    solver: str
    iterations: int | None = None


def admit_entries(
    problem: Problem,
    entries: Sequence[SolverEntry],
    role: str,
    budget: TimeBudget | None = None,
    noise: NoiseSetting | None | str = "problem",
) -> list[AdmittedEntry]:
    """The admitted entries of the loop ``role`` (``closed`` or ``open``; module docstring): one
    backend per entry (per warm/cold variant in the open loop), created once, under the time
    ``budget`` (None: unbounded). ``noise`` is the closed loop's; the open loop's QPs are the
    noise-free reference sequence, and a dynamic backend replays with the problem's own dynamics
    noise (its ``noise`` setting)."""
    if role not in ("closed", "open"):
        raise ValueError(f"admit_entries(): role must be 'closed' or 'open', got {role!r}")
    budget = TimeBudget() if budget is None else budget
    section = problem.realtime
    admitted = []
    for entry in entries:
        capped = section.iterations if section is not None and section.iterations else None
        iterations = capped if budget_applies(entry.backend, section) is None else None
        if role == "closed":
            backend = entry.create(**run_settings(entry, problem, budget, noise))
            admission = admit(problem, backend, noise)
            admitted.append(AdmittedEntry(entry.label, "closed", entry, backend, admission, entry.label, iterations))
            continue
        for label, mode, variant in warm_cold_variants(entry):
            backend = variant.create(**run_settings(variant, problem, budget))
            admission = admit_replay(problem, backend)
            admitted.append(AdmittedEntry(label, mode, variant, backend, admission, entry.label, iterations))
    return admitted


def warm_cold_variants(entry: SolverEntry) -> list[tuple[str, str, SolverEntry]]:
    """``(label, mode, entry)`` pairs from the backend's capabilities: a dynamic backend once
    (``dynamic``), a warm-startable one (``capabilities.warm_start``, which promises a
    ``warm_start`` setting) warm and, where its entry asks (:attr:`SolverEntry.cold`, the
    configuration's ``cold`` key), cold, any other once (``-``)."""
    caps = entry.capabilities
    if caps.dynamic:
        return [(entry.label, "dynamic", entry)]
    if caps.warm_start:
        warm = SolverEntry(f"{entry.label} (warm)", entry.backend, {**entry.settings, "warm_start": True})
        cold = SolverEntry(f"{entry.label} (cold)", entry.backend, {**entry.settings, "warm_start": False})
        return [(warm.label, "warm", warm), (cold.label, "cold", cold)] if entry.cold else [(warm.label, "warm", warm)]
    return [(entry.label, "-", entry)]
