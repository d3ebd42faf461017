"""The memory a run needs is estimated before anything is allocated, and a run that would not fit
is refused with the estimate and the way out; validation builds graphs sparse and one pinocchio
model per robot kind."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp

from qpbench.backends import create_backend
from qpbench.cli import main
from qpbench.core.records import auto_record_every
from qpbench.core.resources import (
    BUDGET_VARIABLE,
    TEAM_COLUMNS,
    MemoryBudgetError,
    check_run_memory,
    output_estimate,
    problem_estimate,
    run_estimate,
    size_of,
)
from qpbench.core.topology import Topology, sparse_chain, sparse_from_edges
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem


def test_two_hundred_thousand_arms_are_refused_before_any_graph_is_built(monkeypatch):
    """It used to hang in validation (a pinocchio model and a robot file parsed per arm) and then
    form a dense 298 GiB adjacency."""
    import qpbench.core.topology as topology

    def dense(*args, **kwargs):
        raise AssertionError("validation built a dense graph")

    for name in ("chain", "grid", "ring", "star", "complete"):
        monkeypatch.setitem(topology.GRAPHS, name, dense)
    with pytest.raises(MemoryBudgetError) as info:
        load_problem("swarm", ["arms.count=200000"])
    message = str(info.value)
    # above 1024 arms the graph stays sparse (qpbench.core.topology.DENSE_TOPOLOGY_ARMS): the
    # records of 200000 arms and the team's pinocchio models are what does not fit
    assert message.startswith("built-in problem swarm: field 'arms.count': the run needs at least")
    assert "x 200000 arms" in message and "kinematics" in message and "for 200000 arms (arms.count)" in message
    assert "nothing was run" in message and "fewer arms" in message
    assert "needs at least" in message  # refused before the per-arm tables are built


def test_a_microsecond_period_is_refused_naming_the_period(monkeypatch):
    """time.period = 1e-6 makes 2e7 steps of records (45 GiB for the pentagram); refused on any
    machine below that, here under an 8 GiB budget."""
    monkeypatch.setenv(BUDGET_VARIABLE, "8")
    with pytest.raises(MemoryBudgetError) as info:
        load_problem("pentagram", ["time.period=1e-6"])
    message = str(info.value)
    # refused by the lower bound (one joint per arm) before the per-arm tables are built
    assert "field 'time.period'" in message and "needs at least 27.6 GiB: records 27.6 GiB (20000001 steps" in message
    assert "more than the 8 GiB available" in message and "fewer steps" in message


def test_run_refuses_with_the_record_every_way_out(monkeypatch, tmp_path, capsys):
    """Two solvers on the 10 s three-axis task at --record-every 1: about 214 MiB (19 MiB of
    records, 17 MiB of steps tables written one rollout at a time, 170 MiB of the report's share:
    every step's per-arm rows read back) against a 200 MiB budget; 175 MiB at --record-every 10
    (the default keeps about 1000 steps: every 11th)."""
    monkeypatch.setenv(BUDGET_VARIABLE, str(200 / 1024))
    out = tmp_path / "out"
    command = ["run", "three-axis-circle", "--solvers", "exact,exact-lu", "--out", str(out), "--quiet"]
    assert main([*command, "--record-every", "1"]) == 2
    err = capsys.readouterr().err
    assert "report" in err and "--record-every N" in err and "more than the 0.195 GiB available" in err
    assert not out.exists()  # refused before any work
    problem = load_problem("three-axis-circle")
    with pytest.raises(MemoryBudgetError):
        check_run_memory(problem, 2, record_every=1, open_loop=True)
    # the way out the message gives fits
    estimate = check_run_memory(problem, 2, record_every=10, open_loop=True)
    assert estimate.total < 200 * 1024**2


def test_the_open_loop_sequence_counts_only_the_replayed_steps():
    problem = load_problem("pentagram")
    whole = check_run_memory(problem, 1, closed_loop=False, open_loop=True, steps=None)
    short = check_run_memory(problem, 1, closed_loop=False, open_loop=True, steps=99)
    ratio = whole.parts["reference sequence"] / short.parts["reference sequence"]
    assert ratio == pytest.approx(20001 / 100)


def test_the_records_estimate_matches_what_a_rollout_allocates():
    """The estimate's records part against the arrays of an actual rollout (mixed team: UR5 and
    three-axis arms): within 10 %, never below."""
    problem = load_problem(
        "swarm",
        [
            "arms.count=4",
            "time.duration=0.02",
            "arms.robot=['ur5', 'ur5', 'three-axis', 'three-axis']",
            "path.kind='point'",
            "path.point=[0.2, 0.2, 0.3]",
            "initial.mode='given'",
            "initial.q=[[0,-1,1,0,1,0],[0,-1,1,0,1,0],[0,0.5,0.5],[0,0.5,0.5]]",
        ],
    )
    run = rollout(problem, create_backend("exact"))
    arrays = [v for v in vars(run).values() if isinstance(v, np.ndarray) and v.shape[:1] == (len(run.t),)]
    allocated = sum(a.nbytes for a in arrays)
    estimated = problem_estimate(size_of(problem)).parts["records"]
    assert allocated <= estimated <= 1.1 * allocated


def test_sparse_validation_finds_the_arms_cut_off_in_a_large_graph():
    s = 100_000
    edges = [[i, i + 1] for i in range(1, s) if i not in (40_000, 70_000)]
    topology = Topology(sparse_from_edges(s, edges), np.r_[1.0, np.zeros(s - 1)])
    cut = topology.unreachable_arms()
    assert cut == list(range(40_001, s + 1))
    pinned = np.zeros(s)
    pinned[[0, 40_000, 70_000]] = 1.0
    assert Topology(sparse_from_edges(s, edges), pinned).unreachable_arms() == []
    assert sp.issparse(Topology(sparse_chain(s), pinned).consensus)


def test_validation_builds_one_model_per_robot_kind(monkeypatch):
    from qpbench.core.robot import RobotDescription

    built = []
    original = RobotDescription.build_model

    def counting(self):
        built.append(self.name)
        return original(self)

    monkeypatch.setattr(RobotDescription, "build_model", counting)
    load_problem("swarm", ["arms.count=256"])
    assert built == ["ur5"]


def test_estimate_parts_follow_the_options():
    size = size_of(load_problem("pentagram"))
    one = run_estimate(size, 1, 1)
    thin = run_estimate(size, 1, 50)
    # the per-arm table thinned, the team's (every step, 8 bytes x TEAM_COLUMNS a step, twice) kept
    assert 2 * 8 * size.steps * TEAM_COLUMNS < thin.parts["steps tables"] < one.parts["steps tables"] / 10
    assert run_estimate(size, 3, 1).parts["records"] == 3 * one.parts["records"]
    # rollouts recorded as each finishes (an output directory): one whole, the others at their kept steps
    recorded = run_estimate(size, 3, 20, recorded=True).parts["records"]
    assert recorded == one.parts["records"] + 2 * one.parts["records"] // 20
    assert "reference sequence" not in one.parts and "reference sequence" in run_estimate(size, 1, 1, True, True).parts


def test_a_billion_arms_are_refused_before_any_per_arm_list():
    with pytest.raises(MemoryBudgetError, match=r"field 'arms.count'.*s = arms.count = 1000000000"):
        load_problem("swarm", ["arms.count=1000000000"])


def test_the_output_estimate_is_within_a_factor_of_two_of_a_short_run(tmp_path):
    """The files a short run writes (three-axis circle, 2 s, two solvers, both loops, at the
    default --record-every) against :func:`output_estimate`: each Parquet file and the figures
    within a factor of 2 (the bytes a value were measured on the pentagram's default run; a short
    run's files carry their footers, its figures fewer points)."""
    out = tmp_path / "run"
    args = ["run", "three-axis-circle", "--solvers", "exact,osqp", "--set", "time.duration=2", "--no-cache"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    problem = load_problem("three-axis-circle", ["time.duration=2"])
    replays = len(pd.read_csv(out / "open_loop.csv"))  # (osqp warm and cold)
    estimate = output_estimate(size_of(problem), 2, auto_record_every(problem.steps), True, True, replays)
    measured = {name: (out / name).stat().st_size for name in estimate if name != "figures"}
    measured["figures"] = sum(f.stat().st_size for f in (out / "figures").iterdir())
    for name, nbytes in estimate.items():
        assert measured[name] / 2 <= nbytes <= 2 * measured[name], (name, nbytes, measured[name])
    total = sum(measured.values())
    assert total / 2 <= sum(estimate.values()) <= 2 * total
