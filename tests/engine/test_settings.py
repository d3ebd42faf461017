"""Settings are the only way into a backend (noise, label and time budget arrive when it is
created), and the harness acts on every capability flag a backend declares."""

from __future__ import annotations

import sys
from dataclasses import replace
from types import MappingProxyType

import numpy as np
import pytest

import qpbench.backends as backends
from qpbench.apps.robustness import sweep_noise
from qpbench.backends import Backend, backend_capabilities, create_backend
from qpbench.backends.exact import ExactCholesky
from qpbench.backends.neural import NTZNN
from qpbench.backends.structured import ExactStructured
from qpbench.core.budget import TimeBudget
from qpbench.core.errors import BackendCreationError, BackendSettingError, UnknownBackendError
from qpbench.core.noise import Noise, NoiseSetting
from qpbench.core.qp import SchemeStructure
from qpbench.engine.harness import Guard, closed_loop, open_loop, warm_cold_variants
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.simulate import NOT_APPLICABLE, rollout
from qpbench.engine.solver_config import SolverConfigError, SolverEntry, load_solver_config
from qpbench.spec.problem import load_problem

SHORT = ["time.duration=0.05", "metrics.transient=0"]


class Sealed:
    """A backend whose attributes only its own methods may assign (``self`` of the assigning
    frame is the backend), and whose settings are read-only once it is created: the harness,
    the factory and the solver configuration can configure it only through its settings."""

    def __setattr__(self, name, value):
        caller = sys._getframe(1)
        if caller.f_locals.get("self") is not self:
            raise AttributeError(
                f"{type(self).__name__}.{name} assigned from outside the backend "
                f"({caller.f_code.co_filename}:{caller.f_lineno})"
            )
        object.__setattr__(self, name, value)

    def seal(self):
        self.settings = MappingProxyType(dict(self.settings))


class SealedExact(Sealed, ExactCholesky):
    name = "sealed-exact"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.seal()


class SealedNTZNN(Sealed, NTZNN):
    name = "sealed-ntznn"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.seal()


@pytest.fixture
def registry(monkeypatch):
    """Test backends registered beside the installed ones (as an entry point would)."""
    extra: dict[str, type[Backend]] = {}
    real = backends.backend_class
    monkeypatch.setattr(backends, "backend_class", lambda name: extra[name] if name in extra else real(name))
    extra.update({"sealed-exact": SealedExact, "sealed-ntznn": SealedNTZNN})
    return extra


def test_the_sealed_backend_refuses_an_assignment_from_outside():
    backend = SealedExact()
    with pytest.raises(AttributeError, match="from outside"):
        backend.name = "renamed"
    with pytest.raises(AttributeError, match="from outside"):
        backend.noise = Noise("constant", 1.0)
    with pytest.raises(TypeError):
        backend.settings["noise"] = {}


def test_the_harness_configures_a_sealed_backend_only_through_its_settings(registry):
    """Closed loop under dynamics noise with a time budget: the dynamic backend gets the noise
    and the budget as settings, the other is labelled not-applicable; the open loop and the
    robustness sweep likewise. Nothing raises: nobody assigned an attribute from outside."""
    problem = load_problem("pentagram-noisy", SHORT)
    entries = [SolverEntry("ntznn (sealed)", "sealed-ntznn"), SolverEntry("exact (sealed)", "sealed-exact")]
    budget = TimeBudget(step=30.0, run=600.0)
    runs = closed_loop(problem, entries, guard=Guard(budget))
    assert [run.solver for run in runs] == ["ntznn (sealed)", "exact (sealed)"]
    assert runs[0].completed and runs[0].noise == problem.noise.spec()
    assert runs[1].status == NOT_APPLICABLE and "dynamics noise channel" in runs[1].reason
    # the same backend as the harness creates it: the noise and the budget are its settings
    created = entries[0].create(budget=budget, noise=problem.noise.model.spec())
    assert created.noise == problem.noise.model and created.budget == budget
    assert created.settings["noise"] == problem.noise.model.spec()

    plain = load_problem("three-axis-circle", SHORT)
    replays = open_loop(plain, entries, guard=Guard(budget))
    assert [(run.label, run.mode) for run in replays] == [("ntznn (sealed)", "dynamic"), ("exact (sealed)", "-")]
    assert all(status == "solved" for run in replays for status in run.result.status)

    table, _ = sweep_noise(plain, entries, ["constant"], ["dynamics"], [1.0], budget=budget)
    rows = table.set_index("solver")
    assert rows.loc["ntznn (sealed)", "status"] == "solved"
    assert rows.loc["exact (sealed)", "status"] == NOT_APPLICABLE


def test_run_settings_are_validated_with_clear_errors():
    with pytest.raises(BackendSettingError, match="'label'.*non-empty string"):
        create_backend("exact", label="")
    with pytest.raises(BackendSettingError, match="'budget'.*positive"):
        create_backend("exact", budget={"step": -1})
    with pytest.raises(BackendSettingError, match="unknown key"):
        create_backend("exact", budget={"steps": 1})
    with pytest.raises(BackendSettingError, match="'noise'.*unknown noise kind"):
        create_backend("ntznn", noise={"kind": "pink", "amplitude": 1.0})
    with pytest.raises(UnknownBackendError, match="dynamics channel of a dynamic backend"):
        create_backend("osqp", noise={"kind": "constant", "amplitude": 1.0})
    with pytest.raises(UnknownBackendError, match="unknown setting"):
        create_backend("exact", tolerance=1.0)
    backend = create_backend("osqp", label="osqp-tight", budget={"step": 2.0}, eps_abs=1e-9)
    assert backend.label == "osqp-tight" and backend.name == "osqp"
    assert backend.budget == TimeBudget(step=2.0, run=None)
    assert "label" not in backend.settings and "budget" not in backend.settings  # not solver options


def test_a_solver_file_may_give_a_budget_but_not_a_label(tmp_path):
    path = tmp_path / "solvers.toml"
    path.write_text('[[solver]]\nbackend = "exact"\nlabel = "fast"\nsettings = { budget = { step = 0.5 } }\n')
    (entry,) = load_solver_config(str(path))
    backend = entry.create(budget=TimeBudget())  # the file's own budget is kept over the run's
    assert backend.label == "fast" and backend.budget == TimeBudget(step=0.5, run=None)
    path.write_text('[[solver]]\nbackend = "exact"\nsettings = { label = "other" }\n')
    with pytest.raises(SolverConfigError, match="'label' is not a setting"):
        load_solver_config(str(path))


def test_a_rollout_asks_the_dynamic_backend_for_its_own_noise():
    problem = load_problem("pentagram-noisy", SHORT)
    with pytest.raises(ValueError, match="create it with that noise"):
        rollout(problem, create_backend("ntznn"))
    other = NoiseSetting("dynamics", Noise("constant", 2.0))
    with pytest.raises(ValueError, match="one noise"):
        rollout(
            problem,
            create_backend("ntznn", **problem.noise.backend_settings(backend_capabilities("ntznn"))),
            noise=other,
        )


# --- each capability flag changes what the harness does ---------------------------------------


def _with(cls, **flags):
    """``cls`` with other capabilities (the same code otherwise)."""
    suffix = "_".join(f"{k}{int(v)}" for k, v in flags.items())
    return type(f"{cls.__name__}_{suffix}", (cls,), {"capabilities": replace(cls.capabilities, **flags)})


class Looks(ExactStructured):
    """Solves as exact-structured, and records what the harness hands it."""

    name = "looks"

    def setup(self, dims, qp=None):
        super().setup(dims, qp)
        self.seen = [dims.structured]

    def solve(self, qp, prepared=None):
        self.seen.append(qp.structure)
        return super().solve(qp, prepared)


@pytest.mark.parametrize("structure", [True, False])
def test_structure_decides_whether_the_structure_is_handed_over(structure):
    """With the flag the backend sees the scheme's structure (rollout and replay), without it
    each QP comes without it, and its answers are still exact-structured's to 1e-12 (the
    structured solve falls back to its dense path)."""
    problem = load_problem("three-axis-circle", SHORT)
    cls = _with(Looks, structure=structure)
    backend = cls()
    run = rollout(problem, backend)
    assert run.completed
    assert backend.seen[0] is structure
    assert all(isinstance(s, SchemeStructure) if structure else s is None for s in backend.seen[1:])
    sequence = reference_sequence(problem)
    backend = cls()
    result = replay(backend, sequence)
    assert all(s == "solved" for s in result.status) and np.nanmax(result.primal_error_rel) < 1e-9
    assert all(isinstance(s, SchemeStructure) if structure else s is None for s in backend.seen[1:])
    assert all(qp.structure is not None for qp in sequence.qps)  # the reference keeps its own


@pytest.mark.parametrize("inequalities", [True, False])
def test_inequalities_decides_not_applicable(inequalities):
    problem = load_problem("pentagram-limited", SHORT)
    run = rollout(problem, _with(ExactStructured, inequalities=inequalities)())
    if inequalities:
        assert run.completed
    else:
        assert run.status == NOT_APPLICABLE and "capabilities.inequalities is false" in run.reason


class Warmable(ExactCholesky):
    name = "warmable"
    DEFAULTS = {**ExactCholesky.DEFAULTS, "warm_start": True}


@pytest.mark.parametrize("warm_start", [True, False])
def test_warm_start_decides_the_warm_cold_split(registry, warm_start):
    registry["warmable"] = _with(Warmable, warm_start=warm_start)
    variants = warm_cold_variants(SolverEntry("w", "warmable"))
    if warm_start:
        assert [(label, mode, e.settings["warm_start"]) for label, mode, e in variants] == [
            ("w (warm)", "warm", True),
            ("w (cold)", "cold", False),
        ]
    else:
        assert [(label, mode) for label, mode, _ in variants] == [("w", "-")]
    runs = open_loop(load_problem("three-axis-circle", SHORT), [SolverEntry("w", "warmable")])
    assert [run.label for run in runs] == [label for label, _, _ in variants]
    assert [run.settings["warm_start"] for run in runs] == ([True, False] if warm_start else [True])


def test_a_warm_start_capability_needs_its_setting():
    with pytest.raises(BackendCreationError, match="no 'warm_start' setting"):
        _with(ExactCholesky, warm_start=True)()


class Drifts(ExactCholesky):
    """exact's answer plus its dynamics noise (when it has a dynamics channel)."""

    name = "drifts"

    def solve(self, qp, prepared=None):
        sol = super().solve(qp, prepared)
        if sol.ok and self.noise is not None:
            sol.x = sol.x + self.noise.sample(qp.t, qp.step, qp.n)
        return sol


@pytest.mark.parametrize("dynamic", [True, False])
def test_dynamic_decides_which_noise_channels_apply(registry, dynamic):
    registry["drifts"] = _with(Drifts, dynamic=dynamic)
    problem = load_problem("pentagram-noisy", SHORT)
    (run,) = closed_loop(problem, [SolverEntry("drifts", "drifts")])
    clean = rollout(problem, create_backend("exact"), noise=None)
    if dynamic:  # the noise reached it, as its setting: n(t) = iota t on top of exact's answer
        assert run.completed and run.noise == problem.noise.spec()
        np.testing.assert_array_equal(run.qdd[0], clean.qdd[0])  # n(0) = 0: the same state at step 1
        np.testing.assert_allclose(run.qdd[1] - clean.qdd[1], problem.period, rtol=1e-9, atol=1e-12)
        assert [mode for _, mode, _ in warm_cold_variants(SolverEntry("drifts", "drifts"))] == ["dynamic"]
    else:
        assert run.status == NOT_APPLICABLE and "dynamics noise channel" in run.reason
        with pytest.raises(UnknownBackendError, match="noise"):
            create_backend("drifts", noise=problem.noise.model.spec())
    # the other channels apply either way, and leave the backend's settings alone
    measured = rollout(
        problem, create_backend("drifts"), noise=NoiseSetting("measurement", Noise("gaussian", 1e-3, seed=1))
    )
    assert measured.completed and measured.noise["channel"] == "measurement"


def test_pdnn_takes_dynamics_noise_in_its_network():
    """``du/dt + n(t)``: after the first step the state moved by ``tau n`` more than without it."""
    problem = load_problem("pentagram-limited", SHORT)
    sequence = reference_sequence(problem)
    noise = {"kind": "constant", "amplitude": 0.5}
    clean = replay(create_backend("pdnn"), sequence)
    noisy = replay(create_backend("pdnn", noise=noise), sequence)
    step = clean.solutions[0].x - noisy.solutions[0].x
    np.testing.assert_allclose(-step, problem.period * 0.5, rtol=0, atol=1e-12)
