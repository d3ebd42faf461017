"""The whole-team pinocchio evaluation (one model per few arms, batched Jacobians and drifts)
against the per-arm evaluation, and the fixed-pattern assembly of ``A_eq`` against the dense one."""

import numpy as np
import pinocchio as pin
import pytest
import scipy.sparse as sp
from shared import MIXED

from qpbench.core.kinematics import TeamKinematics
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.spec.problem import builtin_problem_names, load_problem

CASES = [(name, []) for name in builtin_problem_names()] + [("swarm", MIXED)]
IDS = [name for name in builtin_problem_names()] + ["swarm-mixed"]


@pytest.mark.parametrize("name, overrides", CASES, ids=IDS)
def test_team_matches_each_arm(name, overrides):
    """Positions, Jacobians, ``J qd`` and drifts ``Jd qd`` of every arm agree with the arm's own
    pinocchio model (frame Jacobian and classical acceleration in LOCAL_WORLD_ALIGNED) to 1e-12
    of their scale: the batched formulas are exact, so only round-off may differ."""
    inst = instantiate(load_problem(name, overrides))
    team = inst.builder.team
    rng = np.random.default_rng(3)
    q = inst.q0 + rng.uniform(-0.4, 0.4, inst.q0.size)
    qd = rng.uniform(-2.0, 2.0, inst.q0.size)
    assert_team_matches_arms(team, inst.arms, q, qd, relative_drift=True)


def assert_team_matches_arms(team, arms, q, qd, relative_drift=False):
    """Every arm's position, Jacobian, ``J qd`` and drift from ``team`` equal its own model's to
    1e-12 (the drift to 1e-12 of its scale when ``relative_drift``)."""
    state = team.evaluate(q, qd)
    offsets = np.concatenate([[0], np.cumsum([arm.nq for arm in arms])])
    slots = {int(i): (n, k) for n, (members, _) in team.groups.items() for k, i in enumerate(members)}
    for i, arm in enumerate(arms):
        qi, qdi = q[offsets[i] : offsets[i + 1]], qd[offsets[i] : offsets[i + 1]]
        ref = arm.evaluate(qi, qdi)
        n, k = slots[i]
        scale = max(1.0, np.abs(ref.drift).max()) if relative_drift else 1.0
        np.testing.assert_allclose(state.positions[i], ref.position, atol=1e-12)
        np.testing.assert_allclose(state.jacobians[n][k], ref.jacobian, atol=1e-12)
        np.testing.assert_allclose(state.velocities[i], ref.jacobian @ qdi, atol=1e-12)
        np.testing.assert_allclose(state.drifts[i], ref.drift, atol=1e-12 * scale)


def test_team_of_urdf_and_dh_arms(tmp_path):
    """URDF models bring their own link and joint frames: the team model prefixes every name, and
    each arm's quantities match its own model."""
    import math

    from test_kinematics import URDF

    from qpbench.core.kinematics import Arm, placement
    from qpbench.core.robot import description_from_table, load_builtin_robot

    (tmp_path / "planar2.urdf").write_text(URDF)
    planar = description_from_table({"urdf": "planar2.urdf", "ee_frame": "tip"}, "planar2", "test", tmp_path)
    ur5 = load_builtin_robot("ur5")
    arms = [
        Arm(1, planar, placement([0, 0, 0], [0, 0, 0.3]), np.zeros(3)),
        Arm(2, ur5, placement([1.0, 0, 0], [0, 0, math.pi]), np.zeros(3)),
        Arm(3, planar, placement([0, 1.0, 0.2], [0.1, 0, 0]), np.zeros(3)),
    ]
    rng = np.random.default_rng(5)
    assert_team_matches_arms(TeamKinematics(arms), arms, rng.uniform(-1, 1, 10), rng.uniform(-1, 1, 10))


def test_large_teams_are_split_into_bounded_models():
    """pinocchio's Data holds dense nv x nv matrices, so 64 UR5s (384 joints) become models of
    at most CHUNK_JOINTS joints, whose joints tile the team's in order."""
    inst = instantiate(load_problem("swarm"))
    team = inst.builder.team
    assert len(team.chunks) > 1
    assert all(chunk.model.nv <= TeamKinematics.CHUNK_JOINTS for chunk in team.chunks)
    starts = [chunk.joints.start for chunk in team.chunks]
    stops = [chunk.joints.stop for chunk in team.chunks]
    assert starts[0] == 0 and stops[-1] == inst.builder.N and starts[1:] == stops[:-1]
    assert [chunk.first for chunk in team.chunks][1:] == [chunk.last for chunk in team.chunks][:-1]


def test_the_views_of_pinocchio_data_follow_each_evaluation():
    """The team reads J, dJ and the end-effector translations through arrays over pinocchio's
    Data, taken once: after an evaluation at another state they hold that state's values."""
    inst = instantiate(load_problem("pentagram"))
    team = inst.builder.team
    chunk = team.chunks[0]
    rng = np.random.default_rng(3)
    for _ in range(2):
        q, qd = rng.uniform(-1, 1, team.N), rng.uniform(-1, 1, team.N)
        state = team.evaluate(q, qd)
        pin.computeJointJacobiansTimeVariation(chunk.model, chunk.data, q, qd)
        pin.updateFramePlacements(chunk.model, chunk.data)
        np.testing.assert_array_equal(chunk.J, chunk.data.J)
        np.testing.assert_array_equal(chunk.dJ, chunk.data.dJ)
        fresh = np.array([chunk.data.oMf[f].translation for f in chunk.frames])
        np.testing.assert_array_equal(state.positions, fresh)
        # the one view over every frame's translation is used here, and is the frames' own
        assert chunk.all_translations is not None
        np.testing.assert_array_equal(
            chunk.all_translations, [chunk.data.oMf[f].translation for f in range(len(chunk.data.oMf))]
        )


@pytest.mark.parametrize("overrides", [[], MIXED], ids=["grid-64", "mixed"])
def test_sparse_assembly_equals_the_dense_one(overrides):
    """The CSC ``A_eq`` on its fixed pattern has the dense ``((L+V) kron I) Jb`` values exactly
    (each entry is one product), sorted indices, and no dense matrix behind it."""
    problem_sparse = load_problem("swarm", overrides + ['simulation.matrix_format="sparse"'])
    problem_dense = load_problem("swarm", overrides + ['simulation.matrix_format="dense"'])
    sparse_inst, dense_inst = instantiate(problem_sparse), instantiate(problem_dense)
    rng = np.random.default_rng(0)
    qd = rng.uniform(-0.5, 0.5, sparse_inst.q0.size)
    qp_s, _ = sparse_inst.builder.build(0.2, sparse_inst.q0, qd)
    qp_d, _ = dense_inst.builder.build(0.2, dense_inst.q0, qd)
    assert sp.issparse(qp_s.A) and sp.issparse(qp_s.P) and not sp.issparse(qp_d.A)
    assert qp_s.A.format == "csc" and qp_s.A.has_sorted_indices
    np.testing.assert_array_equal(qp_s.A.toarray(), qp_d.A)
    np.testing.assert_array_equal(qp_s.b, qp_d.b)
    np.testing.assert_array_equal(qp_s.q, qp_d.q)
    # the stored pattern is the structural one: blocks (i, k) with (L + V)_ik != 0
    LV = problem_topology(problem_sparse).consensus
    assert qp_s.A.nnz == sum(3 * sparse_inst.builder.sizes[k] for i, k in zip(*np.nonzero(LV)))
