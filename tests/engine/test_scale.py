"""Large teams (issue 21, part 5; issue 23, the memory estimate): the arms share one pinocchio
model per robot, the team's kinematics is split into models sized by a memory budget, the graph
stays sparse above ``DENSE_TOPOLOGY_ARMS`` arms, and each of these gives the results of the
dense, one-model-per-arm forms; the memory estimate follows real runs and refuses what does not
fit before anything is allocated."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
import scipy.sparse as sp

import qpbench.model.arms as model_arms
import qpbench.spec.arms as spec_arms
import qpbench.spec.topology as spec_topology
from qpbench.apps.bench.suite import scaling
from qpbench.apps.sweep import load_sweep
from qpbench.backends import create_backend
from qpbench.cli import main
from qpbench.core.kinematics import Arm, ArmModel, TeamKinematics, placement
from qpbench.core.records import Rollout
from qpbench.core.resources import (
    GIB,
    MemoryBudgetError,
    check_memory,
    chunk_joints,
    dense_solver_reason,
    dense_workspace,
    kinematics_bytes,
    problem_estimate,
    run_estimate,
    size_of,
)
from qpbench.core.robot import EE_FRAME, load_builtin_robot
from qpbench.engine.simulate import rollout
from qpbench.model.arms import build_arms, problem_topology
from qpbench.model.instance import instantiate
from qpbench.report.bench import targets
from qpbench.report.figures import MAX_ARMS_DRAWN, shown_arms
from qpbench.spec.problem import load_problem

LIMITED = ['limits.apply=["position", "velocity", "acceleration"]']


def _own_model_position(arm: Arm, q: np.ndarray) -> np.ndarray:
    """The end effector of ``arm`` from a model of its own placed at its base (as before)."""
    model = pin.appendModel(pin.Model(), arm.robot.build_model(), 0, arm.base)
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    return pin.updateFramePlacement(model, data, model.getFrameId(EE_FRAME)).translation.copy()


def test_arms_sharing_one_model_give_the_results_of_a_model_each():
    """Three arms of one robot at bases with rotations about every axis, evaluated in turns on
    the shared model: positions, Jacobians, drifts and inverse kinematics equal (bit for bit) to
    those of a model of their own, and the dynamics' model (``arm.model``) is the arm's own."""
    robot = load_builtin_robot("ur5")
    shared = ArmModel(robot)
    bases = [placement([0.0, 0.0, 0.0], [0, 0, 0]), placement([1.5, -0.5, 0.2], [0.3, -0.2, 2.0])]
    bases.append(placement([-1.0, 2.0, 0.5], [3.14159, 0.1, -1.2]))
    arms = [Arm(i + 1, robot, base, np.zeros(3), shared) for i, base in enumerate(bases)]
    rng = np.random.default_rng(7)
    for _ in range(3):
        for arm in arms:  # interleaved: each call places the shared model at its own base
            q, qd = rng.uniform(-2, 2, arm.nq), rng.uniform(-1, 1, arm.nq)
            assert np.array_equal(arm.position(q), _own_model_position(arm, q))
            own = Arm(arm.index, robot, arm.base, np.zeros(3))  # a model of its own
            mine, theirs = arm.evaluate(q, qd), own.evaluate(q, qd)
            assert np.array_equal(mine.jacobian, theirs.jacobian)
            assert np.array_equal(mine.drift, theirs.drift)
    target = arms[2].position(arms[2].home + 0.3)
    q_ik = arms[2].inverse_kinematics(target)
    assert np.linalg.norm(arms[2].position(q_ik) - target) < 1e-10
    # gravity in the base's frame: the arm's own model (what the dynamics reads) is placed at its base
    assert arms[2].model.jointPlacements[1].isApprox(bases[2] * shared.robot_model.jointPlacements[1])
    with pytest.raises(ValueError, match="shared model is of robot 'ur5', not 'three-axis'"):
        Arm(1, load_builtin_robot("three-axis"), bases[0], np.zeros(3), shared)


def test_a_problem_builds_one_model_per_robot_for_its_arms():
    problem = load_problem(
        "swarm", ["arms.count=4", "arms.robot=['ur5', 'three-axis', 'ur5', 'three-axis']", "initial.mode='random'"]
    )
    arms = build_arms(problem)
    assert arms[0].shared is arms[2].shared and arms[1].shared is arms[3].shared
    assert arms[0].shared is not arms[1].shared
    assert "model" not in vars(arms[0])  # an arm's own model is made only when read


@pytest.mark.parametrize("budget", [1, 2 * 1024**2])
def test_team_kinematics_in_small_models_equal_the_large_ones(monkeypatch, budget):
    """The team's kinematics of 70 arms in one-arm models (budget 1 byte) or a few arms a model,
    against the 96-joint models of before: the same numbers, bit for bit."""
    problem = load_problem("swarm", ["arms.count=70"])
    arms = build_arms(problem)
    rng = np.random.default_rng(3)
    q, qd = rng.uniform(-2, 2, 6 * 70), rng.uniform(-1, 1, 6 * 70)
    large = TeamKinematics(arms).evaluate(q, qd)
    monkeypatch.setattr(TeamKinematics, "CHUNK_TENSOR_BYTES", budget)
    team = TeamKinematics(arms)
    assert team.chunk_joints == chunk_joints(6 * 70, 96, budget) < 96
    small = team.evaluate(q, qd)
    for field in ("positions", "velocities", "drifts", "stacked"):
        assert np.array_equal(getattr(small, field), getattr(large, field)), field


def test_chunk_sizes_keep_the_models_memory_linear_in_the_arms():
    assert chunk_joints(384) == 96  # the small teams keep their 96-joint models
    assert chunk_joints(60_000) == 8  # ten thousand UR5 arms: one arm a model
    assert chunk_joints(10**9) == 1
    per_arm = [kinematics_bytes(size_of(load_problem("swarm", [f"arms.count={n}"]))) / n for n in (4096, 10_000)]
    assert max(per_arm) < 0.25 * 2**20 and abs(per_arm[1] / per_arm[0] - 1) < 0.25


def _rollouts(monkeypatch, dense_up_to: int, backend: str, overrides: list[str]) -> Rollout:
    monkeypatch.setattr(model_arms, "DENSE_TOPOLOGY_ARMS", dense_up_to)
    problem = load_problem("swarm", ["arms.count=70", "time.duration=0.02", *overrides])
    topology = problem_topology(problem)
    assert sp.issparse(topology.adjacency) == (dense_up_to < 70)
    return rollout(problem, create_backend(backend))


@pytest.mark.parametrize(
    "backend, overrides",
    [("exact-structured", []), ("exact-structured", LIMITED), ("best-response", []), ("best-response", LIMITED)],
)
def test_a_sparse_graph_gives_the_dense_graphs_closed_loop(monkeypatch, backend, overrides):
    """70 arms (above exact-structured's dense limit of 64) with the graph kept sparse against
    the dense graph: the same closed loop, unbounded and with joint limits."""
    dense = _rollouts(monkeypatch, 10**9, backend, overrides)
    sparse = _rollouts(monkeypatch, 0, backend, overrides)
    assert dense.status == sparse.status == "solved"
    for field in ("q", "qd", "qdd", "tracking_error"):
        np.testing.assert_allclose(getattr(sparse, field), getattr(dense, field), rtol=0, atol=1e-12)


def test_a_large_problem_keeps_its_graph_sparse_through_the_builder():
    problem = load_problem("swarm", ["arms.count=1100", "time.duration=0.002"])
    topology = problem_topology(problem)
    assert sp.issparse(topology.adjacency) and not topology.adjacency.data.flags.writeable
    builder = instantiate(problem).builder
    assert sp.issparse(builder.consensus)
    snapshot, _ = builder.build(0.0, builder.q_desired, np.zeros(builder.N))
    assert sp.issparse(snapshot.structure.consensus) and snapshot.frozen
    assert snapshot.tampered() is None
    assert builder.shared_digest() == builder.shared_digest()


def test_figures_draw_a_sample_of_a_large_team():
    assert shown_arms(64).tolist() == list(range(64))
    shown = shown_arms(10_000)
    assert shown.size == MAX_ARMS_DRAWN and shown[0] == 0 and shown[-1] == 9_999
    assert np.all(np.diff(shown) > 0)


def test_arm_slices_follow_the_joint_counts():
    run = Rollout.__new__(Rollout)
    run.joints_per_arm = (6, 3, 6, 3)
    assert [run.arm_slice(i) for i in range(4)] == [slice(0, 6), slice(6, 9), slice(9, 15), slice(15, 18)]
    assert run.arm_slice(-1) == slice(15, 18)
    run.joints_per_arm = (2, 2)  # another team: the offsets follow
    assert run.arm_slice(1) == slice(2, 4)


def test_ten_thousand_arms_fit_and_ten_million_are_refused_before_any_allocation(monkeypatch, tmp_path, capsys):
    """10000 arms on a grid fit a 24 GiB machine with the solvers that stay sparse (and not with
    a dense one); ten million arms are refused while validating, before any per-arm table, graph
    or model is made, naming the arm count, the estimate and the memory available."""
    problem = load_problem("swarm", ["arms.count=10000", "time.duration=0.01"])
    estimate = run_estimate(size_of(problem), solvers=2)
    assert estimate.total < 4 * GIB
    check_memory(estimate, problem.source, available=22 * GIB)  # accepted
    with pytest.raises(MemoryBudgetError, match="solver workspaces"):
        check_memory(run_estimate(size_of(problem), 3, dense_solvers=1), problem.source, available=22 * GIB)

    def never(*args, **kwargs):
        raise AssertionError("allocated before the refusal")

    monkeypatch.setattr(model_arms, "ArmModel", never)
    monkeypatch.setattr(spec_arms.RobotDescription, "build_model", never)
    monkeypatch.setattr(spec_arms, "_layout", never)
    for name in list(spec_topology.SPARSE_GRAPHS):
        monkeypatch.setitem(spec_topology.SPARSE_GRAPHS, name, never)
    monkeypatch.setenv("QPBENCH_MEMORY_GIB", "20")
    with pytest.raises(MemoryBudgetError) as info:
        load_problem("swarm", [f"arms.count={10**7}"])
    message = str(info.value)
    assert "field 'arms.count'" in message and "x 10000000 arms" in message and "needs at least" in message
    assert "more than the" in message and "GiB available" in message and "nothing was run" in message
    out = tmp_path / "out"
    assert main(["run", "swarm", "--set", f"arms.count={10**7}", "--out", str(out), "--quiet"]) == 2
    assert "10000000 arms" in capsys.readouterr().err
    assert not out.exists()


def test_a_dense_solver_that_does_not_fit_is_labelled_and_the_others_run(monkeypatch, tmp_path):
    """A solver that densifies the QP beyond the memory (``QPBENCH_MEMORY_GIB`` caps it) is
    recorded ``not-applicable`` with the reason, closed and open loop, and allocates nothing;
    the run goes on with the solvers that fit and writes its report (exit 0). At 1024 arms the
    dense copies are 0.84 GiB, one rollout 0.22 GiB, the run without them 0.36 GiB."""
    overrides = ["arms.count=1024", "time.duration=0.005"]
    problem = load_problem("swarm", overrides)
    size = size_of(problem)
    assert dense_workspace(size) == 2 * 8 * (size.joints**2 + 3 * size.arms * size.joints)
    room = problem_estimate(size).total + dense_workspace(size)
    assert dense_solver_reason(problem, "exact", available=room) is None
    why = dense_solver_reason(problem, "exact", available=room - 1)
    assert why is not None and "exact densifies the QP" in why and f"{size.joints} variables" in why
    budget = run_estimate(size, 2, 1, True, False).total + dense_workspace(size) // 4
    assert budget < room  # the run without the dense copies fits, with them it does not
    monkeypatch.setenv("QPBENCH_MEMORY_GIB", f"{budget / GIB:.6f}")
    labelled = rollout(problem, create_backend("exact"))
    assert labelled.status == "not-applicable" and "densifies the QP" in labelled.reason
    out = tmp_path / "run"
    command = ["run", "swarm", *(a for o in overrides for a in ("--set", o)), "--solvers", "exact-structured,exact"]
    code = main([*command, "--mode", "closed-loop", "--out", str(out), "--quiet", "--no-cache"])
    assert code == 0
    status = pd.read_csv(out / "summary.csv").set_index("solver")["status"]
    assert status.to_dict() == {"exact-structured": "solved", "exact": "not-applicable"}


_MEASURE = """
import json, resource, sys
from qpbench.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


@pytest.mark.slow  # three closed loops of 64 to 1024 arms in subprocesses, twice each, about 3 minutes
@pytest.mark.parametrize("arms", [64, 256, 1024])
def test_the_memory_estimate_follows_real_runs(tmp_path, arms):
    """``qpbench run swarm`` at 64, 256 and 1024 arms (exact-structured, 11 steps) in a fresh
    process: the estimate it was admitted with is within a factor 1.5 of what the run added to
    its resident memory (its peak RSS, report included, less its RSS when admitted: what
    ``MemAvailable`` did not already count). Measured: 0.95-1.35."""
    out = tmp_path / "run"
    command = ["run", "swarm", "--set", f"arms.count={arms}", "--set", "time.duration=0.01"]
    command += ["--set", "metrics.transient=0.0", "--mode", "closed-loop", "--solvers", "exact-structured"]
    command += ["--quiet", "--no-cache"]
    # the same run once before, so that the measured one loads its kernels from numba's cache: the
    # estimate is of the run's data, not of a first run's compilation (913 MiB of peak at 64 arms)
    warming = [sys.executable, "-c", _MEASURE, *command, "--out", str(tmp_path / "warm")]
    warm = subprocess.run(warming, capture_output=True, text=True, timeout=900)
    assert warm.returncode == 0, warm.stderr
    command += ["--out", str(out)]
    done = subprocess.run([sys.executable, "-c", _MEASURE, *command], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    assert measured["code"] == 0
    memory = json.loads((out / "run.json").read_text())["memory"]
    grown = measured["peak_kib"] / 1024 - memory["rss_at_check_mib"]
    assert memory["peak_rss_mib"] <= measured["peak_kib"] / 1024 + 1
    assert grown > 0
    assert 1 / 1.5 <= memory["estimate_mib"] / grown <= 1.5, (memory, grown)
    assert "- memory: peak resident memory" in (out / "report.md").read_text()


@pytest.mark.slow  # two instance builds in fresh processes (each importing qpbench) and two bounded rows
def test_the_scaling_section_measures_build_memory_and_the_bounded_ratio():
    """Bench section 4 at 8 and 16 arms: each size's instance build time and peak memory from a
    fresh process, the bounded/unbounded ratio, a slow solver stopped above its size (said in the
    section), and the targets judged from the largest size."""
    result = scaling(
        sizes=(8, 16), repeats=2, backends=("exact-structured", "osqp"), fit_from=8, slow_limits={"osqp": 8}
    )
    small, large = result["table"]
    assert np.isfinite(small["osqp"]) and np.isnan(large["osqp"])
    assert result["stopped"] == ["osqp: not run above 8 arms (slow: see the last size it ran)"]
    for row in result["table"]:
        assert row["build_s"] > 0 and row["build_peak_mib"] > 0 and row["bounded_ratio"] > 0
        assert row["build_mib_per_arm"] == pytest.approx(row["build_peak_mib"] / row["arms"])
    assert {"build_s", "build_peak_mib", "bounded_us"} <= set(result["exponents"])
    placeholders = {  # the rows the other targets read, measured nowhere here
        "solver_ratios": [{"solver": "exact-structured", "ours_median_us": float("nan")}],
        "exact_vs_numpy": [{"solver": "exact-structured", "speedup": float("nan")}],
        "rollout": [{"solver": "exact", "wall_s": float("nan")}],
    }
    judged = {row["target"]: row for row in targets({"scaling": result, **placeholders})}
    assert judged["instance build at 16 arms"]["measured"] == f"{large['build_s']:.3g} s"
    worst = max(small["bounded_ratio"], large["bounded_ratio"])
    assert judged["bounded solve over the unconstrained one, largest over the sizes"]["measured"] == f"{worst:.3f} x"
    assert judged["bounded solve over the unconstrained one, largest over the sizes"]["met"] == (
        "yes" if worst <= 2 else "no"
    )


def test_the_swarm_sweep_and_its_committed_report():
    """``sweeps/swarm-scaling.toml``: the swarm at 64, 256 and 1024 arms (the built-in problem but
    for its name and count), two backends; its committed report ran on a Dask cluster of two
    workers with every solver run solved."""
    root = Path(__file__).resolve().parents[2]
    sweep = load_sweep(root / "sweeps" / "swarm-scaling.toml")
    counts = [load_problem(cell.problem).arms.count for cell in sweep.cells]
    assert counts == [64, 256, 1024] and {cell.solvers for cell in sweep.cells} == {"exact-structured,best-response"}
    base = load_problem("swarm").resolved
    for cell in sweep.cells:
        resolved = load_problem(cell.problem).resolved
        differ = {key for key in base if base[key] != resolved[key]}
        assert differ <= {"name", "description", "arms"}, differ
    manifest = json.loads((root / "reports" / "sweep-swarm-scaling" / "sweep.json").read_text())
    assert manifest["executor"] == "dask" and manifest["workers"] >= 2
    assert manifest["counts"]["solved"] == 6 and manifest["state"] == "complete"
