"""The collision rows' batched narrow phase (qpbench.model.collision.capsule_contacts) against coal,
the reference it replaces in the loop: distances, nearest points and normals of random capsule
pairs (crossing, parallel, overlapping, point-like), a team's distances against coal's pair by
pair, and the cost of a step: one pinocchio pass per arm and configuration, no call per pair."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
from shared import SWARM_COLLISION

from qpbench import load_problem
from qpbench.model import collision
from qpbench.model.arms import build_arms
from qpbench.model.collision import CollisionAvoidance, capsule_contacts, concatenated_ranges, segment_closest_points
from qpbench.model.instance import instantiate

SWARM = SWARM_COLLISION


def coal_contact(p0, p1, q0, q1, radius):
    """coal's distance, nearest points and normal of the capsules around two segments."""
    out = []
    for ends in ((p0, p1), (q0, q1)):
        axis = ends[1] - ends[0]
        length = float(np.linalg.norm(axis))
        z = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
        rotation = coal.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), z).toRotationMatrix()
        out.append((coal.Capsule(radius, length), coal.Transform3s(rotation, (ends[0] + ends[1]) / 2)))
    result = coal.DistanceResult()
    d = coal.distance(out[0][0], out[0][1], out[1][0], out[1][1], coal.DistanceRequest(), result)
    return d, result.getNearestPoint1(), result.getNearestPoint2(), result.normal


def random_segments(rng, count):
    """Segments of every kind: general, parallel, crossing (overlapping capsules), point-like."""
    p0 = rng.uniform(-0.5, 0.5, (count, 3))
    p1 = p0 + rng.normal(size=(count, 3)) * 0.3
    q0 = rng.uniform(-0.5, 0.5, (count, 3))
    q1 = q0 + rng.normal(size=(count, 3)) * 0.3
    k = count // 5
    q1[:k] = q0[:k] + (p1[:k] - p0[:k]) * rng.uniform(0.2, 2.0, (k, 1))  # parallel
    q0[k : 2 * k] = p0[k : 2 * k] + 0.5 * (p1[k : 2 * k] - p0[k : 2 * k])  # crossing: they overlap
    p1[2 * k : 3 * k] = p0[2 * k : 3 * k]  # a point against a segment
    return p0, p1, q0, q1


def test_capsule_contacts_are_coals():
    """Distance to 1e-9 m for every pair (coal's capsule-capsule distance is closed-form); where
    the capsules are apart and the closest points unique (not parallel), the nearest points and
    the normal too (1e-7: coal's points pass through its transforms)."""
    rng = np.random.default_rng(3)
    p0, p1, q0, q1 = random_segments(rng, 400)
    radius = 0.05
    hit = capsule_contacts(p0, p1, q0, q1, radius)
    parallel = np.zeros(400, dtype=bool)
    parallel[:80] = True
    assert np.any(hit.distance < 0) and np.any(hit.distance > 0)
    for r in range(400):
        d, first, second, normal = coal_contact(p0[r], p1[r], q0[r], q1[r], radius)
        assert hit.distance[r] == pytest.approx(d, abs=1e-9), r
        if not parallel[r] and d > 1e-6:
            np.testing.assert_allclose(hit.first[r], first, atol=1e-7)
            np.testing.assert_allclose(hit.second[r], second, atol=1e-7)
            np.testing.assert_allclose(hit.normal[r], normal, atol=1e-7)


def test_segment_closest_points_of_degenerate_segments():
    """Two points: themselves; a point and a segment: the segment's point nearest to it."""
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    q0 = np.array([[1.0, 2.0, 3.0], [-1.0, 1.0, 0.0]])
    q1 = np.array([[1.0, 2.0, 3.0], [1.0, 1.0, 0.0]])
    c1, c2 = segment_closest_points(p, p, q0, q1)
    np.testing.assert_array_equal(c1, p)
    np.testing.assert_allclose(c2, [[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]])


def test_concatenated_ranges():
    starts, lengths = np.array([5, 0, 9, 2]), np.array([2, 0, 3, 1])
    np.testing.assert_array_equal(
        concatenated_ranges(starts, lengths), np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths)])
    )


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("handover", []),
        ("swarm", ["arms.count=12", *SWARM]),
        ("swarm", ["arms.count=6", 'arms.robot=["ur5", "three-axis", "ur5", "ur5", "three-axis", "ur5"]', *SWARM]),
    ],
)
def test_a_teams_distances_are_coals_pair_by_pair(name, overrides):
    """Every row's distance at random configurations, against coal on the capsules placed by
    pinocchio's forward kinematics (each arm's own model at its base), to 1e-9 m; mixed robots
    (6 and 3 joints) included."""
    problem = load_problem(name, overrides)
    arms, col = build_arms(problem), problem.collision
    avoidance = CollisionAvoidance(arms, col.links, col.radius, col.margin, col.stiffness, col.damping, 1e-3)
    assert avoidance.count > 0
    rng = np.random.default_rng(8)
    for _ in range(2):
        q = rng.uniform(-np.pi, np.pi, avoidance.N)
        poses = []
        for i, arm in enumerate(arms):
            model, data = arm.model, arm.data
            pin.forwardKinematics(model, data, q[avoidance.offsets[i] : avoidance.offsets[i + 1]])
            geometry = avoidance.robots[avoidance.kind[i]]
            poses.append([data.oMi[c.body] * c.local for c in geometry.capsules])
        expected = []
        for a, b, body_a, body_b in avoidance.pairs:  # (1-based bodies)
            ga, gb = avoidance.robots[avoidance.kind[a]], avoidance.robots[avoidance.kind[b]]
            u, v = ga.bodies.index(body_a), gb.bodies.index(body_b)
            ca, cb = ga.capsules[u], gb.capsules[v]
            pa, pb = poses[a][u], poses[b][v]
            expected.append(
                coal.distance(
                    ca.shape,
                    coal.Transform3s(pa.rotation, pa.translation),
                    cb.shape,
                    coal.Transform3s(pb.rotation, pb.translation),
                    coal.DistanceRequest(),
                    coal.DistanceResult(),
                )
            )
        np.testing.assert_allclose(avoidance.distances(q), expected, atol=1e-9)


def test_a_step_costs_one_pass_per_arm_and_configuration_not_a_call_per_pair(monkeypatch):
    """A step's rows (three configurations: q, q - tau qd, q + tau qd) make three pinocchio passes
    per involved arm, whatever the number of capsule pairs, and no per-pair call into coal (it
    was 3 R calls a step: 3 million at 10 000 arms, 23 s)."""
    counts = {}
    for arms in (8, 32):
        problem = load_problem("swarm", [f"arms.count={arms}", *SWARM])
        avoidance = instantiate(problem).builder.limits.collision
        calls = {"frames": 0}
        frames = collision.RobotGeometry.frames

        def counted(self, *args, _frames=frames, _calls=calls):
            _calls["frames"] += 1
            return _frames(self, *args)

        monkeypatch.setattr(collision.RobotGeometry, "frames", counted)
        monkeypatch.setattr(coal, "distance", lambda *a: pytest.fail("a per-pair coal call"))
        q = np.random.default_rng(1).uniform(-1, 1, avoidance.N)
        avoidance.rows(q, np.full(avoidance.N, 0.1), sparse=True)
        monkeypatch.undo()
        counts[arms] = (calls["frames"], len(avoidance.involved), avoidance.count)
    for arms, (frames, involved, rows) in counts.items():
        assert frames == 3 * involved and rows > involved, (arms, frames, involved, rows)
    assert counts[32][2] > 3 * counts[8][2]  # the pairs grew, the passes per arm did not
