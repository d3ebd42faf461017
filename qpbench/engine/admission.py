"""Whether a backend runs on a problem, and with which noise: decided once, before the loop.

:func:`admit` gives, for a problem and a created backend, the rollout's noise (the problem's, the
run's, or the dynamic backend's own) and either None (it runs) or why it does not (the rollout is
``not-applicable`` with that reason). A backend is not applicable when it lacks what the problem
needs: the noise's channel (a dynamic backend for the dynamics channel, the MuJoCo plant for
dynamics-side channels), inequalities for joint limits, coupled rows for collision avoidance, the
memory for a dense solve, or an iteration setting under ``realtime.iterations``
(:meth:`qpbench.backends.Backend.iteration_budget`). The closed loop
(:func:`qpbench.engine.simulate.rollout`) calls it once and does not check again.
"""

from __future__ import annotations

from dataclasses import dataclass

from qpbench.backends import Backend
from qpbench.core.noise import NoiseSetting
from qpbench.core.resources import dense_solver_reason
from qpbench.engine.realtime import budget_applies, check_budget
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


def admit(problem: Problem, backend: Backend, noise: NoiseSetting | None | str = "problem") -> Admission:
    """The admission of ``backend`` on ``problem`` under ``noise`` (``"problem"``: the problem's own
    ``[noise]``), in the module docstring's order. Raises ``ValueError`` for a backend created with
    other settings than the run's (a dynamics noise or an iteration budget that differ)."""
    noise = run_noise(backend, problem.noise if noise == "problem" else noise)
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
