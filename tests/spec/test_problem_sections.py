"""The typed problem (qpbench.spec.problem): each section a frozen dataclass with its own validator,
the resolved table their serialised form (the same hash as before the sections existed), the
graph built once, and the structure types of scheme (10) in qpbench.core.structure."""

import json

import numpy as np
import pytest
import scipy.sparse as sp

import qpbench.spec.topology as topology_module
from qpbench.core.resources import MemoryBudgetError
from qpbench.core.topology import GRAPHS, from_edges, random_geometric
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.model.scheme import Gains
from qpbench.spec.arms import ArmsSection
from qpbench.spec.gains import GainsSection
from qpbench.spec.limits import LimitsSection
from qpbench.spec.metrics import MetricsSection
from qpbench.spec.problem import Problem, ProblemSpec, builtin_problem_names, load_problem, problem_from_dict
from qpbench.spec.simulation import SimulationSection
from qpbench.spec.time import TimeSection
from qpbench.spec.topology import TopologySection

#: Problem hashes computed on main before the sections existed (commit 22af494), for the
#: built-in problems and variants that reach every optional field (random-geometric, edges and
#: adjacency graphs, noise, communication, JDF gains, soft limits with overrides, random initial
#: state, MuJoCo settings, mixed robots, a sum-of-sines path). A hash is the key of the open
#: loop's cache and of every stored result: it changes only when a problem does.
HASHES_ON_MAIN = {
    ("pentagram", ()): "efc2abd5b6aba8c1effef9fbcbc5786eac027a7cb73a0f6f206855d8af118878",
    ("pentagram-limited", ()): "e5d547f7ccd8ad2ad056eed71d31a70d869e7720cc7ec30e645bd41159465622",
    ("pentagram-mujoco", ()): "50481eeb792206ac126df6098d5d6d849223da19f66b5968d115d1e1a9830f8b",
    ("pentagram-noisy", ()): "610ca2b057a53e81c98a72fb1b2de4b37f175b7a1f8f08aba84d3ba7efcc9adb",
    ("point-to-point", ()): "fa84a6eb86272a092b0cb4d6a98dac5231763249eee5d12fe9c943c6bc209522",
    ("point-to-point-limited", ()): "2c4bb5d24df7056a9c1438aa772cdcabaca741341907b66025eb11bb63bdcc16",
    ("swarm", ()): "07d5472aeb4388b3905d633abbcf84bee4c35bbb4241465469a06a1277524ab3",
    ("three-axis-circle", ()): "377fe7b0c839fb92adeb67fb9d82046b709ea1a90b5872fce351776fe1c9183b",
    (
        "swarm",
        (
            'topology.graph="random-geometric"',
            "topology.radius=0.3",
            "topology.pinned=[1,32]",
        ),
    ): "8d632f7158ff5bcce490ab4eb0cdfff384895ed0be37fefac9ca08f842aa2871",
    (
        "point-to-point",
        (
            'topology.graph="edges"',
            "topology.edges=[[1,2],[2,3],[3,4],[4,5],[5,6],[6,7],[7,8]]",
        ),
    ): "016068de0068e40ae6846eaff48ab383ad40e7172d6c5934abb5d206378b166b",
    (
        "three-axis-circle",
        (
            'topology.graph="adjacency"',
            "topology.adjacency=[[0,1,0,0],[1,0,1,0],[0,1,0,1],[0,0,1,0]]",
        ),
    ): "c6c245dc6022381a5b6acb9b0f426685c27f45e3ed388ce577c5a46579543677",
    (
        "pentagram",
        (
            'noise.channel="measurement"',
            'noise.kind="constant"',
            "noise.amplitude=0.1",
            "noise.seed=4",
        ),
    ): "dd46e0fe6b6d2676af5c6c84882ed5d3d042336391ba6b0fe9b2dfa7bd2cec15",
    (
        "pentagram",
        (
            "communication.delay=2",
            "communication.loss=0.1",
        ),
    ): "76e2e9dfec77aee551d326e93eef46bf6675c527ce36b49d14874d40b00933e0",
    (
        "pentagram",
        (
            "gains.jdf_rho=2",
            "gains.jdf_mu=3.5",
        ),
    ): "446e77aea79b8d52ca66803683ff298cb890388bacb9ed79e35f0ce120ea00ef",
    (
        "point-to-point",
        (
            'limits.task="soft"',
            "limits.weight=100.0",
            'limits.apply=["velocity"]',
            "limits.overrides=[{joint=2, velocity=0.5}]",
        ),
    ): "65132b7a4ad242c52dca1e372b22bc39b0e6e3ee61e5083097f49e0861815ce8",
    (
        "pentagram",
        (
            'topology.graph="ring"',
            'initial.mode="random"',
            "initial.spread=0.2",
            'arms.layout="ring"',
        ),
    ): "ce641d438494e56500ab958c16843b76f6d7627d4fa974f9eee151139c807470",
    (
        "pentagram",
        (
            'simulation.plant="mujoco"',
            "simulation.mujoco.payload=0.5",
        ),
    ): "dd825cdd9aa336f4e56af21233b46c507131383fb841c01164bd8a686f4763c2",
    (
        "three-axis-circle",
        (
            "path.phase=0.5",
            'arms.robot=["ur5","three-axis","ur5","three-axis"]',
        ),
    ): "8cec5f96d5543e897f80245efaf08fa555336747d4275bfbc2d5511f0c066667",
    (
        "point-to-point",
        (
            'topology.graph="star"',
            'arms.layout="grid"',
            "arms.offset=[0.1,0,0]",
        ),
    ): "1c74c0a3d2d7185d695be18b1d8ff4523583126a45b5eca72b498bd6d376f713",
    (
        "pentagram",
        (
            'path.kind="sum-of-sines"',
            "path.centre=[0.5,0,0.5]",
            "path.terms=[{amplitude=[0.1,0,0], omega=1.0}, {amplitude=[0,0.1,0], omega=2, phase=0.3}]",
        ),
    ): "1e1ac9ce55965402dad0e56d22d8f3d51e663e2a106dbf03492f9d8fc468e35b",
}

VARIANTS = [(name, list(overrides)) for name, overrides in HASHES_ON_MAIN]


@pytest.mark.parametrize(("name", "overrides"), VARIANTS, ids=[f"{n}{len(o) or ''}" for n, o in VARIANTS])
def test_hash_is_unchanged_by_the_typed_sections(name, overrides):
    problem = load_problem(name, overrides)
    assert problem.hash == HASHES_ON_MAIN[(name, tuple(overrides))]
    # the resolved table is plain data (what run.json holds): JSON gives it back unchanged
    assert json.loads(json.dumps(problem.resolved)) == problem.resolved
    # and validating it again gives the same problem (run.json -> report, plants.study.variant)
    assert problem_from_dict(problem.resolved, "again").hash == problem.hash
    assert Problem.from_resolved(json.loads(json.dumps(problem.resolved))).hash == problem.hash


def test_every_builtin_problem_of_main_is_covered():
    """Each built-in problem main had is checked above (a problem added since has no hash on main)."""
    assert {name for name, overrides in HASHES_ON_MAIN if not overrides} <= set(builtin_problem_names())
    assert len([name for name, overrides in HASHES_ON_MAIN if not overrides]) == 8


@pytest.mark.parametrize("name", builtin_problem_names())
def test_sections_are_typed_and_match_the_resolved_table(name):
    problem = load_problem(name)
    spec, resolved = problem.spec, problem.resolved
    assert isinstance(spec, ProblemSpec) and spec.to_table() == resolved
    assert isinstance(problem.time, TimeSection) and problem.steps == problem.time.steps
    assert problem.time.duration == resolved["time"]["duration"] and problem.period == resolved["time"]["period"]
    assert isinstance(problem.simulation, SimulationSection)
    assert problem.simulation.divergence_error == resolved["simulation"]["divergence_error"]
    assert problem.simulation.plant == resolved["simulation"]["plant"]
    assert (problem.simulation.mujoco is None) == ("mujoco" not in resolved["simulation"])
    assert isinstance(problem.metrics, MetricsSection)
    assert problem.metrics.warmup_steps == resolved["metrics"]["warmup_steps"]
    assert isinstance(problem.arms, ArmsSection) and list(problem.arms.robot) == resolved["arms"]["robot"]
    assert len(problem.arms.joints) == problem.arms.count
    assert problem.arms.joints == tuple(problem.robots[r].build_model().nq for r in problem.arms.robot)
    assert isinstance(problem.gains, GainsSection) and isinstance(problem.gains, Gains)
    assert isinstance(spec.topology, TopologySection) and list(spec.topology.pinned) == resolved["topology"]["pinned"]
    assert (problem.limits is None) == ("limits" not in resolved)
    if problem.limits is not None:
        assert isinstance(problem.limits, LimitsSection) and problem.limits.to_table() == resolved["limits"]
    assert (spec.noise is None) == (problem.noise is None) == ("noise" not in resolved)
    with pytest.raises(AttributeError):  # frozen
        problem.simulation.divergence_error = 2.0


def _old_topology(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """The graph as Problem.topology() built it from the resolved table before the sections."""
    t, count = problem.resolved["topology"], problem.resolved["arms"]["count"]
    if t["graph"] == "edges":
        W = from_edges(count, t["edges"])
    elif t["graph"] == "adjacency":
        W = np.array(t["adjacency"], dtype=float)
    elif t["graph"] == "random-geometric":
        W = random_geometric(count, t["radius"], problem.seed)
    else:
        W = GRAPHS[t["graph"]](count)
    v = np.zeros(count)
    v[[i - 1 for i in t["pinned"]]] = 1.0
    return W, v


@pytest.mark.parametrize(("name", "overrides"), VARIANTS, ids=[f"{n}{len(o) or ''}" for n, o in VARIANTS])
def test_kept_topology_is_the_graph_the_table_describes(name, overrides):
    problem = load_problem(name, overrides)
    W, v = _old_topology(problem)
    topology = problem_topology(problem)
    assert type(topology.adjacency) is np.ndarray and topology.adjacency.dtype == np.float64
    assert np.array_equal(topology.adjacency, W) and np.array_equal(topology.pinning, v)
    assert not topology.adjacency.flags.writeable and not topology.pinning.flags.writeable


def test_topology_is_built_once(monkeypatch):
    calls = []
    real = topology_module.sparse_random_geometric

    def counting(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(topology_module, "sparse_random_geometric", counting)
    problem = load_problem("swarm", ['topology.graph="random-geometric"', "topology.radius=0.3"])
    assert len(calls) == 1  # validation's
    first = problem_topology(problem)
    assert problem_topology(problem) is first
    inst = instantiate(problem)
    assert inst.builder.topology is first and instantiate(problem).builder.topology is first
    assert len(calls) == 1
    # validation keeps the graph sparse (no s x s array until a builder needs one)
    assert sp.issparse(problem.spec.topology.graph_built.adjacency)


def test_from_resolved_skips_the_memory_check(monkeypatch):
    """A run's saved problem renders on a machine with less memory than the run needed."""
    problem = load_problem("pentagram")
    monkeypatch.setenv("QPBENCH_MEMORY_GIB", "1e-6")
    with pytest.raises(MemoryBudgetError, match="more than the"):
        problem_from_dict(problem.resolved, "run.json")
    assert Problem.from_resolved(problem.resolved).hash == problem.hash


def test_structure_types_have_their_own_module_and_old_paths():
    import qpbench
    import qpbench.core.qp
    import qpbench.core.structure as structure

    for name in ("SchemeStructure", "equality_pattern", "arm_groups"):
        assert getattr(qpbench.core.qp, name) is getattr(structure, name)
    assert qpbench.SchemeStructure is structure.SchemeStructure
    offsets = structure.joint_offsets([6, 3, 6])
    assert offsets.dtype == np.int64 and offsets.tolist() == [0, 6, 9, 15]
    assert structure.joint_offsets([]).tolist() == [0]
    groups = structure.arm_groups([6, 3, 6])
    assert groups[6][0].tolist() == [0, 2] and groups[6][1][1].tolist() == list(range(9, 15))
    assert groups[3][1].tolist() == [[6, 7, 8]]
    # the builder, the team kinematics and the snapshot's structure agree on the offsets
    problem = load_problem("three-axis-circle", ['arms.robot=["ur5","three-axis","ur5","three-axis"]'])
    builder = instantiate(problem).builder
    snapshot, _ = builder.build(0.0, np.zeros(builder.N), np.zeros(builder.N))
    expected = structure.joint_offsets(problem.arms.joints)
    assert np.array_equal(builder.offsets, expected) and np.array_equal(builder.team.offsets, expected)
    assert np.array_equal(snapshot.structure.offsets, expected)


def test_rebuild_step_needs_no_room_for_a_whole_run(tmp_path, monkeypatch):
    """Rebuilding one exported step validates the manifest's problem without the run's memory
    estimate (Problem.from_resolved), and gives the exported QP back."""
    from qpbench.apps.export import export_sequence, load_step, rebuild_step

    export_sequence(load_problem("pentagram", ["time.duration=0.01"]), tmp_path, steps=3)
    monkeypatch.setenv("QPBENCH_MEMORY_GIB", "1e-6")
    with pytest.raises(MemoryBudgetError):
        load_problem("pentagram", ["time.duration=0.01"])
    rebuilt = rebuild_step(tmp_path, 3)
    np.testing.assert_array_equal(rebuilt.q, load_step(tmp_path, 3).q)
    np.testing.assert_array_equal(rebuilt.dense().A, load_step(tmp_path, 3).A)
