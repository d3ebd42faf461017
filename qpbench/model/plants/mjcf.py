"""One MJCF model of the whole team, generated from the arms' pinocchio models.

Every arm's pinocchio model (:class:`qpbench.core.kinematics.Arm`: its DH table or URDF, placed at its
base) becomes a chain of MuJoCo bodies under the world body, joint for joint:

- body ``arm{i}_b{j}`` at the joint's placement in its parent (pinocchio's ``jointPlacements``:
  ``pos`` m, ``quat`` w x y z), with the joint's hinge or slide about its axis in that frame;
- its ``<inertial>``: pinocchio's inertia of the joint's body (mass kg, centre of mass m,
  rotational inertia about the centre of mass kg m^2, ``fullinertia``), times ``mass_scale``;
- a site ``arm{i}_ee`` at the end-effector frame ``qpbench_ee``, and the payload there (a solid
  sphere of ``payload`` kg and radius 0.03 m, inertia ``2/5 m r^2``) when there is one;
- a motor ``arm{i}_m{j}`` on each joint (``gear = 1``: the control is the joint torque, N m)
  with ``ctrlrange`` the joint's torque limit (times ``torque_scale``) when ``saturation`` is on;
- ``damping`` (N m s/rad) and ``frictionloss`` (N m) on every joint, no armature.

The model has no geoms and contacts are disabled: the arms do not touch each other or anything
else. Gravity is MuJoCo's default, ``(0, 0, -9.81)`` m/s^2, the same as pinocchio's. MuJoCo's
``qpos``/``qvel`` order is the team's stacked joint order (arm after arm).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from qpbench.core.errors import RobotDescriptionError
from qpbench.core.kinematics import Arm
from qpbench.core.robot import EE_FRAME
from qpbench.spec.simulation import PAYLOAD_RADIUS, MujocoSettings

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def _numbers(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _quaternion(rotation: np.ndarray) -> np.ndarray:
    """``w x y z`` of a rotation matrix (pinocchio stores ``x y z w``)."""
    quat = pin.Quaternion(rotation).normalized()
    return np.array([quat.w, quat.x, quat.y, quat.z])


def _joint_kind(joint, where: str) -> tuple[str, tuple[float, float, float]]:
    """MuJoCo's joint type (``hinge`` or ``slide``) and axis of a pinocchio joint."""
    name = joint.shortname()
    if name in ("JointModelRX", "JointModelRY", "JointModelRZ"):
        return "hinge", _AXES[name[-1]]
    if name in ("JointModelPX", "JointModelPY", "JointModelPZ"):
        return "slide", _AXES[name[-1]]
    if name in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
        axis = tuple(float(v) for v in joint.extract().axis)
        return ("hinge" if "Revolute" in name else "slide"), axis
    raise RobotDescriptionError(f"{where}: the mujoco plant takes revolute and prismatic joints, not {name}")


def _inertial(inertia: pin.Inertia, scale: float, where: str) -> str:
    mass = inertia.mass * scale
    rotational = np.asarray(inertia.inertia) * scale
    if not mass > 0 or not np.all(np.linalg.eigvalsh(rotational) > 0):
        raise RobotDescriptionError(
            f"{where}: the link has no mass or inertia ({inertia.mass} kg); the mujoco plant needs every "
            "moving link's inertial parameters (DH rows' mass, com and inertia; a URDF's <inertial>)"
        )
    full = [rotational[0, 0], rotational[1, 1], rotational[2, 2], rotational[0, 1], rotational[0, 2], rotational[1, 2]]
    return f'<inertial pos="{_numbers(inertia.lever)}" mass="{mass!r}" fullinertia="{_numbers(full)}"/>'


def team_mjcf(arms: Sequence[Arm], period: float, settings: MujocoSettings) -> str:
    """The MJCF text of the team (see the module docstring), timestep ``period / substeps`` s."""
    bodies: list[str] = []
    motors: list[str] = []
    for arm in arms:
        model = arm.model
        limits = arm.robot.torque_limits()
        ee = model.frames[model.getFrameId(EE_FRAME)]
        children: dict[int, list[int]] = {}
        for j in range(1, model.njoints):
            children.setdefault(model.parents[j], []).append(j)

        def body(j: int, depth: int) -> list[str]:
            where = f"arm {arm.index} ({arm.robot.name}), joint {j}"
            placement = model.jointPlacements[j]
            kind, axis = _joint_kind(model.joints[j], where)
            pad = "  " * depth
            name = f"arm{arm.index}_j{j}"
            lines = [
                f'{pad}<body name="arm{arm.index}_b{j}" pos="{_numbers(placement.translation)}" '
                f'quat="{_numbers(_quaternion(placement.rotation))}">',
                f'{pad}  <joint name="{name}" type="{kind}" axis="{_numbers(axis)}" damping="{settings.damping!r}" '
                f'frictionloss="{settings.friction!r}" armature="0"/>',
                f"{pad}  {_inertial(model.inertias[j], settings.mass_scale, where)}",
            ]
            if ee.parentJoint == j:
                lines.append(
                    f'{pad}  <site name="arm{arm.index}_ee" pos="{_numbers(ee.placement.translation)}" '
                    f'quat="{_numbers(_quaternion(ee.placement.rotation))}"/>'
                )
                if settings.payload > 0:
                    inertia = 0.4 * settings.payload * PAYLOAD_RADIUS**2
                    lines += [
                        f'{pad}  <body name="arm{arm.index}_payload" pos="{_numbers(ee.placement.translation)}">',
                        f'{pad}    <inertial pos="0 0 0" mass="{settings.payload!r}" '
                        f'diaginertia="{inertia!r} {inertia!r} {inertia!r}"/>',
                        f"{pad}  </body>",
                    ]
            for child in children.get(j, []):
                lines += body(child, depth + 1)
            lines.append(f"{pad}</body>")
            k = model.joints[j].idx_v
            limit = float(limits[k]) * settings.torque_scale
            ctrl = f' ctrlrange="{-limit!r} {limit!r}"' if settings.saturation and np.isfinite(limit) else ""
            motors.append(f'    <motor name="arm{arm.index}_m{j}" joint="{name}" gear="1"{ctrl}/>')
            return lines

        for root in children.get(0, []):
            bodies += body(root, 2)
    # motors were appended in post-order (children first); MuJoCo's ctrl order follows this list,
    # so put them back in joint order
    motors.sort(key=lambda line: _motor_key(line))
    timestep = period / settings.substeps
    return "\n".join(
        [
            '<mujoco model="qpbench-team">',
            '  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>',
            f'  <option timestep="{timestep!r}" integrator="{settings.integrator}" gravity="0 0 -9.81">',
            '    <flag contact="disable"/>',
            "  </option>",
            "  <worldbody>",
            *bodies,
            "  </worldbody>",
            "  <actuator>",
            *motors,
            "  </actuator>",
            "</mujoco>",
            "",
        ]
    )


def _motor_key(line: str) -> tuple[int, int]:
    name = line.split('name="', 1)[1].split('"', 1)[0]  # arm{i}_m{j}
    arm, joint = name[3:].split("_m")
    return int(arm), int(joint)
