"""Each configured backend is created at most once per loop role (closed loop; open loop, per
warm/cold variant) in a ``qpbench run``: the run's metadata, memory count and theory rows read the
admitted backends (qpbench.engine.admission.admit_entries), and the loops take the admission as
decided, without admitting again."""

from __future__ import annotations

import collections

import pytest

import qpbench.engine.admission as admission_module
import qpbench.engine.simulate as simulate_module
from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.backends.base import BackendType
from qpbench.cli import main
from qpbench.engine.admission import admit_entries
from qpbench.engine.harness import closed_loop
from qpbench.engine.solver_config import resolve_solvers
from qpbench.spec.problem import load_problem

SHORT = ["time.duration=0.05"]


@pytest.fixture
def constructions(monkeypatch):
    """Counts of backend constructions, keyed by the label a backend is created under."""
    counts: collections.Counter = collections.Counter()
    create = BackendType.__call__

    def counting(cls, *args, **settings):
        counts[settings.get("label")] += 1
        return create(cls, *args, **settings)

    monkeypatch.setattr(BackendType, "__call__", counting)
    return counts


def test_a_run_in_both_modes_creates_each_backend_once_per_loop_role(tmp_path, constructions):
    """exact-structured (no warm start: one open-loop entry) and osqp (warm and cold variants), a
    run with an output directory (memory count, run.json metadata): from the spec on, one backend
    per closed-loop entry and one per open-loop entry; none for metadata or memory."""
    problem = load_problem("pentagram", overrides=SHORT)
    entries = resolve_solvers("exact-structured,osqp", problem)
    constructions.clear()  # (loading validates each entry by creating it: counted below)
    result = execute(RunSpec(problem, tuple(entries), mode="both", out=tmp_path / "run", cache=None))
    assert result.exit_status == 0
    assert set(result.solvers) == {"exact-structured", "osqp"}  # run.json's metadata, read after the run
    solvers = {label: n for label, n in constructions.items() if label is not None}  # (None: the reference's)
    # closed + open; closed; open warm; open cold
    assert solvers == {"exact-structured": 2, "osqp": 1, "osqp (warm)": 1, "osqp (cold)": 1}


def test_the_command_line_adds_only_the_load_check(tmp_path, constructions):
    """``qpbench run`` also validates each entry when it loads (one more construction under the
    solver's label), and no more."""
    args = ["run", "pentagram", "--solvers", "exact-structured,osqp", "--mode", "both", "--quiet", "--no-cache"]
    assert main([*args, "--out", str(tmp_path / "run"), "--set", SHORT[0]]) == 0
    solvers = {label: n for label, n in constructions.items() if label is not None}
    assert solvers == {"exact-structured": 3, "osqp": 2, "osqp (warm)": 1, "osqp (cold)": 1}


def test_the_closed_loop_takes_the_admission_and_does_not_admit_again(monkeypatch):
    """The harness admits once, before the loop; the rollout is handed that admission and never
    calls admit itself (a rollout without one still admits, for a bare backend)."""
    problem = load_problem("pentagram", overrides=SHORT)
    entries = resolve_solvers("exact-structured,exact", problem)
    admitted = admit_entries(problem, entries, "closed")
    assert [a.admission.admitted for a in admitted] == [True, True]

    def refuse(*args, **kwargs):
        raise AssertionError("admit called inside the loop")

    monkeypatch.setattr(simulate_module, "admit", refuse)
    runs = closed_loop(problem, admitted)
    assert [run.status for run in runs] == ["solved", "solved"]
    with pytest.raises(AssertionError, match="inside the loop"):
        simulate_module.rollout(problem, admitted[0].entry.create(), steps=2)


def test_an_entry_not_applicable_says_why_before_any_loop():
    """On a limited problem ``exact`` (no inequalities) is admitted in neither role, with the reason,
    before any loop; exact-structured is admitted in both."""
    problem = load_problem("pentagram-limited", overrides=SHORT)
    entries = resolve_solvers("exact,exact-structured", problem)
    closed = admit_entries(problem, entries, "closed")
    opened = admit_entries(problem, entries, "open")
    for role in (closed, opened):
        reasons = {a.label: a.admission.reason for a in role}
        assert "cannot take bounds or inequalities" in reasons["exact"]
        assert reasons["exact-structured"] is None
    with pytest.raises(ValueError, match="role"):
        admission_module.admit_entries(problem, entries, "both")


def test_the_iteration_budget_is_decided_with_the_admission_in_both_roles():
    """Under ``realtime.iterations = 3`` osqp is created, once per role and variant, with its own
    cap ``max_iter = 3`` and admitted with that budget (:attr:`AdmittedEntry.iterations`, which
    :attr:`RunResult.ok` reads to accept an ``iteration-limit`` step as an answer)."""
    problem = load_problem("pentagram", ["time.duration=0.05", "realtime.iterations=3"])
    entries = resolve_solvers("osqp", problem)
    items = admit_entries(problem, entries, "closed") + admit_entries(problem, entries, "open")
    assert [(a.label, a.mode) for a in items] == [("osqp", "closed"), ("osqp (warm)", "warm"), ("osqp (cold)", "cold")]
    assert all(a.admission.admitted and a.iterations == 3 and a.backend.settings["max_iter"] == 3 for a in items)
    assert [a.backend.settings["warm_start"] for a in items[1:]] == [True, False]
