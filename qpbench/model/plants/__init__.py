"""Plants: what the closed loop drives with the QP's accelerations (``simulation.plant``).

- :class:`~qpbench.model.plants.kinematic.KinematicPlant` (``"kinematic"``, the default): the
  accelerations integrated exactly (semi-implicit Euler);
- :class:`~qpbench.model.plants.mujoco_.MujocoPlant` (``"mujoco"``): the arms in MuJoCo, driven by
  computed torque ``tau = M(q) qdd + n(q, qd)`` through torque-limited motors, with optional model
  mismatch and actuator and sensor noise (:mod:`qpbench.spec.simulation`).

:func:`make_plant` builds the plant a problem asks for. The MuJoCo plant's module (and MuJoCo)
is imported only then (:data:`PLANT_MODULES`, ARCHITECTURE.md's deferred imports): a run on the
kinematic plant never loads MuJoCo.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from qpbench.model.plants.base import Plant
from qpbench.model.plants.kinematic import KinematicPlant
from qpbench.spec.simulation import MUJOCO_INTEGRATORS, PLANT_CHANNELS, PLANTS, MujocoSettings

__all__ = [
    "Plant",
    "KinematicPlant",
    "MujocoSettings",
    "PLANTS",
    "PLANT_CHANNELS",
    "MUJOCO_INTEGRATORS",
    "make_plant",
    "plant_settings",
    "channel_applies",
]


#: ``simulation.plant`` -> the module and class of a plant other than the kinematic one, imported
#: by :func:`make_plant` when a rollout asks for it.
PLANT_MODULES = {"mujoco": ("qpbench.model.plants.mujoco_", "MujocoPlant")}


def plant_settings(resolved: dict[str, Any]) -> tuple[str, MujocoSettings]:
    """The plant name and MuJoCo settings of a resolved problem table."""
    simulation = resolved["simulation"]
    return simulation.get("plant", "kinematic"), MujocoSettings(**simulation.get("mujoco", {}))


def channel_applies(plant: str, channel: str) -> bool:
    """The ``actuator`` and ``sensor`` noise channels exist only in the MuJoCo plant."""
    return channel not in PLANT_CHANNELS or plant == "mujoco"


def make_plant(problem, instance, steps: int, noise=None) -> Plant:
    """The plant of ``problem`` for a rollout of ``steps`` recorded steps (``K + 1``)."""
    simulation = problem.simulation
    if simulation.plant == "kinematic":
        return KinematicPlant(instance.period)

    module, name = PLANT_MODULES[simulation.plant]
    plant_class = getattr(import_module(module), name)
    return plant_class(instance.arms, instance.period, simulation.mujoco or MujocoSettings(), steps, noise)
