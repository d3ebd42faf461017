"""The plant settings of a problem file: ``simulation.plant`` and the ``[simulation.mujoco]`` table.

``simulation.plant`` is ``"kinematic"`` (the default) or ``"mujoco"``. The ``[simulation.mujoco]``
table (validated here, by :class:`SimulationSection`; every key optional):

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

from qpbench.spec.checker import Checker
from qpbench.spec.section import Section

PLANTS = ("kinematic", "mujoco")
MUJOCO_INTEGRATORS = ("RK4", "Euler", "implicit", "implicitfast")
#: the noise channels that exist only in the MuJoCo plant (torques, and the sensors of the joints)
PLANT_CHANNELS = ("actuator", "sensor")
PAYLOAD_RADIUS = 0.03  # m
#: The most MuJoCo steps per control period (``simulation.mujoco.substeps``): a timestep of
#: ``tau / 1000`` (1 us at the built-in 1 ms) is far below what the plant's accuracy needs.
MAX_SUBSTEPS = 1000
INTEGRATORS = ("semi-implicit-euler",)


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


@dataclass(frozen=True)
class SimulationSection(Section):
    """``[simulation]``: the closed loop. A rollout diverges when the tracking error exceeds
    ``divergence_error`` (m) or a joint speed ``divergence_velocity`` (rad/s); ``matrix_format``
    is the QPs' (``auto``: sparse above 200 joints); ``plant`` what the accelerations drive, with
    ``mujoco`` its settings for the MuJoCo plant (:mod:`qpbench.spec.simulation`), else None."""

    integrator: str = "semi-implicit-euler"
    divergence_error: float = 1.0
    divergence_velocity: float = 100.0
    matrix_format: str = "auto"
    plant: str = "kinematic"
    mujoco: MujocoSettings | None = None

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> SimulationSection:
        integrator = ck.choice("simulation", "integrator", INTEGRATORS, "semi-implicit-euler")
        divergence_error = ck.number("simulation", "divergence_error", 1.0, positive=True)
        divergence_velocity = ck.number("simulation", "divergence_velocity", 100.0, positive=True)
        matrix_format = ck.choice("simulation", "matrix_format", ("auto", "dense", "sparse"), "auto")
        plant, mujoco = _plant_settings(ck, table)
        return cls(integrator, divergence_error, divergence_velocity, matrix_format, plant, mujoco)


def _plant_settings(ck: Checker, sim: dict[str, Any]) -> tuple[str, MujocoSettings | None]:
    """``simulation.plant`` and, for the MuJoCo plant, the ``[simulation.mujoco]`` table (see
    :mod:`qpbench.spec.simulation`), defaults filled in."""

    plant = ck.choice("simulation", "plant", PLANTS, "kinematic")
    table = sim.get("mujoco", {})
    if not isinstance(table, dict):
        ck.fail("simulation.mujoco", f"must be a table ([simulation.mujoco]), got {type(table).__name__}")
    unknown = set(table) - KEYS
    if unknown:
        ck.fail(
            f"simulation.mujoco.{sorted(unknown)[0]}", f"unknown key; known keys of [simulation.mujoco]: {sorted(KEYS)}"
        )
    if plant != "mujoco":
        if table:
            ck.fail(
                "simulation.mujoco",
                'is set but simulation.plant is "kinematic"; set simulation.plant = "mujoco" to use it',
            )
        return plant, None
    sub = Checker(ck.source, {"simulation.mujoco": table})
    defaults = MujocoSettings()
    saturation = table.get("saturation", defaults.saturation)
    if not isinstance(saturation, bool):
        ck.fail("simulation.mujoco.saturation", f"must be true or false, got {saturation!r}")
    settings = MujocoSettings(
        integrator=sub.choice("simulation.mujoco", "integrator", MUJOCO_INTEGRATORS, defaults.integrator),
        substeps=sub.integer(
            "simulation.mujoco",
            "substeps",
            defaults.substeps,
            minimum=1,
            maximum=MAX_SUBSTEPS,
            why="MuJoCo steps per control period; more would stall every control step",
        ),
        saturation=saturation,
        torque_scale=sub.number("simulation.mujoco", "torque_scale", defaults.torque_scale, positive=True),
        payload=sub.number("simulation.mujoco", "payload", defaults.payload),
        mass_scale=sub.number("simulation.mujoco", "mass_scale", defaults.mass_scale, positive=True),
        friction=sub.number("simulation.mujoco", "friction", defaults.friction),
        damping=sub.number("simulation.mujoco", "damping", defaults.damping),
    )
    return plant, settings
