"""The pre-flight of a run with collision rows (qpbench.engine.preflight): its work counted and
estimated before any rollout, and the run refused, with the estimate, when it would not finish in
its time budgets. A 10 000-arm swarm printed nothing for five minutes: 23 s of Python per step to
build its rows, then a first Clarabel solve of 118 s past the 60 s per-step budget, in native code
the watchdog cannot interrupt."""

from __future__ import annotations

import numpy as np
import pytest
from hostile_support import cli, one_line_error
from shared import SWARM_COLLISION

from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.core.resources import COST_SCATTER, SOLVE_COSTS, WorkBudgetError, WorkEstimate, work_refusal
from qpbench.engine.harness import Guard
from qpbench.engine.preflight import collision_work, qp_nonzeros
from qpbench.engine.solver_config import SolverEntry, resolve_solvers
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

SWARM = SWARM_COLLISION


def swarm_args(arms: int) -> list[str]:
    sets = [f"arms.count={arms}", *SWARM]
    return ["run", "swarm", *[x for s in sets for x in ("--set", s)], "--mode", "closed-loop", "--solvers", "clarabel"]


def work(**sizes) -> WorkEstimate:
    base = dict(pairs=10, rows=250, entries=3000, variables=60, constraints=250, nonzeros=4000, steps=11, build_s=0.1)
    return WorkEstimate(**{**base, **sizes})


def test_the_refusal_rule_allows_for_the_fits_scatter():
    """A first solve estimated over the per-step budget is refused only when it passes it by more
    than the cost model's scatter (a run the fit overestimates is not refused); the run budget
    holds the steps' builds and solves; nothing is refused without an estimate over a budget."""
    step = 60.0
    assert work_refusal(work(solves={"clarabel": (1.0, 0.99 * COST_SCATTER * step)}), step, None) is None
    why = work_refusal(work(solves={"clarabel": (1.0, 1.01 * COST_SCATTER * step)}), step, None)
    assert "clarabel's first solve" in why and "per-step budget of 60 s" in why and "nothing was run" in why
    assert "--step-budget" in why and "arms.count" in why
    # eleven steps of 10 s builds and solves, against a run budget of 100 s (the scatter allowed)
    long_run = work(build_s=5.0, solves={"clarabel": (1.0, 5.0)})
    assert "run budget" in work_refusal(long_run, None, 100.0 / COST_SCATTER / 1.01)
    assert work_refusal(long_run, None, 100.0) is None
    assert "building the 11 steps' QPs" in work_refusal(work(build_s=100.0), None, 500.0)
    assert work_refusal(work(build_s=100.0, solves={"x": (1.0, 1.0)}), None, None) is None


def test_the_estimate_counts_the_rows_of_the_collision_module_and_the_qps_nonzeros():
    """Pairs, rows and entries are the collision rows' own; the nonzeros the first QP's (P's upper
    triangle, A, G, the finite bounds); Clarabel's estimate is its cost model's at them; the
    builder's timing counters are left as they were."""
    problem = load_problem("swarm", ["arms.count=12", *SWARM])
    inst = instantiate(problem)
    avoidance = inst.builder.limits.collision
    counters = inst.builder.kinematics_ns, inst.builder.assembly_ns
    estimate = collision_work(problem, inst, {"clarabel": "clarabel", "osqp": "osqp"})
    assert (inst.builder.kinematics_ns, inst.builder.assembly_ns) == counters
    assert (estimate.pairs, estimate.rows, estimate.entries) == (
        len(avoidance.arm_pairs),
        avoidance.count,
        avoidance.entries,
    )
    assert estimate.rows == 25 * estimate.pairs > 0  # five capsules a UR5, every pair of them
    qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0, 0)
    P = qp.P.toarray() if hasattr(qp.P, "toarray") else qp.P
    G = qp.G.toarray() if hasattr(qp.G, "toarray") else qp.G
    bounds = np.isfinite(qp.lb).sum() + np.isfinite(qp.ub).sum()
    assert qp_nonzeros(qp) == estimate.nonzeros == np.count_nonzero(np.triu(P)) + np.count_nonzero(G) + bounds
    assert set(estimate.solves) == {"clarabel"}  # osqp has no measured cost model: its budgets alone
    cost = SOLVE_COSTS["clarabel"]
    assert estimate.solves["clarabel"] == (cost.setup(estimate.nonzeros), cost.solve(estimate.nonzeros))
    assert estimate.steps == problem.steps + 1


def test_a_run_past_its_step_budget_is_refused_before_any_rollout_with_its_estimate(tmp_path, capsys):
    """A 12-arm swarm under a per-step budget its first Clarabel solve cannot meet: exit 2, one
    line with the counts, the estimate and what to change; no output folder."""
    out = tmp_path / "out"
    assert main([*swarm_args(12), "--step-budget", "1e-6", "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert "field 'arms.count'" in err and "clarabel's first solve (about" in err, err
    assert "per-step budget of 1e-06 s" in err and "collision rows" in err and "measured" in err, err
    assert "--step-budget" in err and not out.exists()


def test_a_run_within_its_budgets_runs_and_says_its_estimate(tmp_path):
    """The same swarm under the default budgets runs (the real run, every step solved) and says
    its estimate first; the library's execute refuses the same way as the command line."""
    problem = load_problem("swarm", ["arms.count=12", *SWARM])
    said = []
    solvers = resolve_solvers("clarabel", problem)
    result = execute(RunSpec(problem, solvers, "closed-loop", theory=False, limit_costs=False), say=said.append)
    assert result.rollouts[0].status == "solved" and len(result.rollouts[0].t) == problem.steps + 1
    assert any(line.startswith("pre-flight: ") and "collision rows" in line for line in said), said
    tight = RunSpec(problem, solvers, "closed-loop", guard=Guard(TimeBudget(step=1e-6)))
    with pytest.raises(WorkBudgetError, match="per-step budget"):
        execute(tight, say=said.append)


@pytest.mark.slow  # about 30 s on a shared 2-core machine: the 10 000 arms' instance and first QP
def test_the_10000_arm_swarm_with_collision_rows_answers_with_its_estimate(tmp_path):
    """The command of the issue: refused with its estimate (Clarabel's first solve, measured 118 s,
    estimated about 155 s against the 60 s per-step budget), exit 2, one line, nothing written."""
    result = cli([*swarm_args(10000), "--out", str(tmp_path / "out")], tmp_path, timeout=600)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    for words in ("39402 candidate arm pairs", "985050 collision rows", "clarabel's first solve", "60 s"):
        assert words in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()


def test_a_solver_off_its_default_settings_is_held_by_its_budget_alone():
    """The cost model is Clarabel's at its defaults: an entry with its own settings is not
    estimated (not refused before the run), and the watchdog's budget judges it: its first step
    fails over the per-step budget, a recorded failure that names it."""
    problem = load_problem("swarm", ["arms.count=12", *SWARM])
    entry = SolverEntry("clarabel-50", "clarabel", {"max_iter": 50})
    said = []
    spec = RunSpec(problem, [entry], "closed-loop", guard=Guard(TimeBudget(step=1e-6)), theory=False, limit_costs=False)
    result = execute(spec, say=said.append)
    assert not any(line.startswith("pre-flight: ") and "clarabel-50's" in line for line in said), said
    run = result.rollouts[0]
    assert run.status != "solved" and "per-step time budget" in run.reason, (run.status, run.reason)
