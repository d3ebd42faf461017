"""The plant settings of a problem file: ``simulation.plant`` and the ``[simulation.mujoco]`` table.

``simulation.plant`` is ``"kinematic"`` (the default) or ``"mujoco"``. The ``[simulation.mujoco]``
table (validated in :mod:`qpbench.spec.problem`; every key optional):

================  ==========  ======================================================================
key               default     meaning
================  ==========  ======================================================================
``integrator``    ``"RK4"``   MuJoCo's integrator: ``RK4``, ``Euler`` (semi-implicit), ``implicit``,
                              ``implicitfast``
``substeps``      4           MuJoCo steps per control period: ``timestep = tau / substeps`` (s)
``saturation``    true        clamp each joint torque to its robot's ``[limits] torque`` (N m)
``torque_scale``  1.0         factor on every torque limit (weaker or stronger motors)
``payload``       0.0         mass (kg) at every tool (a solid sphere of radius 0.03 m at the
                              end-effector frame), in the plant only
``mass_scale``    1.0         factor on every link's mass and rotational inertia, in the plant only
``friction``      0.0         Coulomb friction torque of every joint (N m; MuJoCo ``frictionloss``),
                              in the plant only
``damping``       0.0         viscous damping of every joint (N m s/rad), in the plant only
================  ==========  ======================================================================

The controller's model (computed torque) always has the robots' own inertias and no friction or
damping: the last four keys are the model mismatch between controller and plant.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

PLANTS = ("kinematic", "mujoco")
MUJOCO_INTEGRATORS = ("RK4", "Euler", "implicit", "implicitfast")
#: the noise channels that exist only in the MuJoCo plant (torques, and the sensors of the joints)
PLANT_CHANNELS = ("actuator", "sensor")
PAYLOAD_RADIUS = 0.03  # m


@dataclass(frozen=True)
class MujocoSettings:
    """The ``[simulation.mujoco]`` table, resolved (units in the module docstring)."""

    integrator: str = "RK4"
    substeps: int = 4
    saturation: bool = True
    torque_scale: float = 1.0
    payload: float = 0.0
    mass_scale: float = 1.0
    friction: float = 0.0
    damping: float = 0.0

    @property
    def perfect(self) -> bool:
        """No model mismatch between the controller and the plant."""
        return self.payload == 0 and self.mass_scale == 1 and self.friction == 0 and self.damping == 0

    def to_table(self) -> dict[str, Any]:
        return asdict(self)


KEYS = set(MujocoSettings.__dataclass_fields__)
