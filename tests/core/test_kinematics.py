"""Kinematics from pinocchio checked against independent computations."""

import math

import numpy as np
import pytest

from qpbench.core.errors import RobotDescriptionError, UnreachableTargetError
from qpbench.core.kinematics import Arm, placement
from qpbench.core.robot import description_from_table, load_builtin_robot


def rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    if axis == "x":
        T[1:3, 1:3] = [[c, -s], [s, c]]
    else:
        T[0:2, 0:2] = [[c, -s], [s, c]]
    return T


def trans(axis, d):
    T = np.eye(4)
    T["xyz".index(axis), 3] = d
    return T


def dh_forward(robot, q):
    """Textbook DH forward kinematics with 4x4 matrices (no pinocchio)."""
    T = np.eye(4)
    k = 0
    for row in robot.rows:
        theta = row.theta + (q[k] if row.joint == "revolute" else 0.0)
        d = row.d + (q[k] if row.joint == "prismatic" else 0.0)
        if row.joint != "fixed":
            k += 1
        if robot.convention == "standard":
            T = T @ rot("z", theta) @ trans("z", d) @ trans("x", row.a) @ rot("x", row.alpha)
        else:
            T = T @ rot("x", row.alpha) @ trans("x", row.a) @ rot("z", theta) @ trans("z", d)
    return T[:3, 3]


@pytest.mark.parametrize("name", ["ur5", "three-axis"])
def test_forward_kinematics_matches_textbook_dh(name):
    robot = load_builtin_robot(name)
    arm = Arm(1, robot, placement([0, 0, 0], [0, 0, 0]), np.zeros(3))
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, arm.nq)
        np.testing.assert_allclose(arm.position(q), dh_forward(robot, q), atol=1e-12)


def test_ur5_zero_configuration_is_the_published_one():
    # With all joints at zero the UR5 flange sits at x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    arm = Arm(1, load_builtin_robot("ur5"), placement([0, 0, 0], [0, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(arm.position(np.zeros(6)), [-0.81725, -0.19145, -0.005491], atol=1e-9)


def test_base_placement_moves_the_end_effector():
    robot = load_builtin_robot("three-axis")
    q = np.array([0.3, -0.4, 0.9])
    at_origin = Arm(1, robot, placement([0, 0, 0], [0, 0, 0]), np.zeros(3)).position(q)
    placed = Arm(1, robot, placement([1.0, 2.0, 0.5], [0, 0, math.pi / 2]), np.zeros(3)).position(q)
    expected = np.array([1.0, 2.0, 0.5]) + np.array([-at_origin[1], at_origin[0], at_origin[2]])
    np.testing.assert_allclose(placed, expected, atol=1e-12)


@pytest.mark.parametrize("name", ["ur5", "three-axis"])
def test_jacobian_and_drift_match_finite_differences(name):
    # J by central differences of f (error ~h^2 |f'''| ~ 1e-12 m/rad); Jd qd as the time derivative
    # of J(q(t)) qd along q(t) = q + t qd (error ~h^2 too). A wrong frame or sign gives O(1) errors.
    arm = Arm(1, load_builtin_robot(name), placement([0.2, -0.1, 0.0], [0, 0, 0.4]), np.zeros(3))
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(5):
        q = rng.uniform(-2, 2, arm.nq)
        qd = rng.uniform(-1, 1, arm.nq)
        kin = arm.evaluate(q, qd)
        fd_J = np.column_stack([(arm.position(q + h * e) - arm.position(q - h * e)) / (2 * h) for e in np.eye(arm.nq)])
        np.testing.assert_allclose(kin.jacobian, fd_J, atol=1e-8)
        Jplus = arm.evaluate(q + h * qd, qd).jacobian
        Jminus = arm.evaluate(q - h * qd, qd).jacobian
        np.testing.assert_allclose(kin.drift, (Jplus - Jminus) @ qd / (2 * h), atol=1e-7)


URDF = """<?xml version="1.0"?>
<robot name="planar2">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="link2"/><child link="tip"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>
</robot>
"""


def test_urdf_robot(tmp_path):
    (tmp_path / "planar2.urdf").write_text(URDF)
    robot = description_from_table({"urdf": "planar2.urdf", "ee_frame": "tip"}, "planar2", "test", tmp_path)
    arm = Arm(1, robot, placement([0, 0, 0], [0, 0, 0]), np.zeros(3))
    q = np.array([0.4, -1.1])
    expected = [0.3 * math.cos(0.4) + 0.2 * math.cos(0.4 - 1.1), 0.3 * math.sin(0.4) + 0.2 * math.sin(0.4 - 1.1), 0.1]
    np.testing.assert_allclose(arm.position(q), expected, atol=1e-12)
    with pytest.raises(RobotDescriptionError, match="ee_frame 'nope' is not a frame"):  # refused on load
        description_from_table({"urdf": "planar2.urdf", "ee_frame": "nope"}, "planar2", "test", tmp_path)


def test_inverse_kinematics_reaches_a_target():
    arm = Arm(3, load_builtin_robot("ur5"), placement([0, 0, 0], [0, 0, math.pi]), np.zeros(3))
    target = np.array([0.45, 0.1, 0.3])
    q = arm.inverse_kinematics(target)
    assert np.linalg.norm(arm.position(q) - target) < 1e-10


def test_unreachable_target_names_the_arm_and_the_miss():
    arm = Arm(3, load_builtin_robot("three-axis"), placement([0, 0, 0], [0, 0, 0]), np.zeros(3))
    target = np.array([1.0, 0.0, 0.097])  # reach is 0.30 m from the shoulder at z = 0.097
    with pytest.raises(UnreachableTargetError) as info:
        arm.inverse_kinematics(target)
    assert info.value.arm == 3
    # The true distance is 0.70 m; damped least squares stalls at the boundary of the workspace,
    # so the reported miss is at least that and close to it.
    assert 0.70 - 1e-9 <= info.value.miss < 0.71
    assert "arm 3" in str(info.value) and "misses it by 0.7" in str(info.value)
