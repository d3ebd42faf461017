"""The MuJoCo plant: the arms driven through their dynamics by computed-torque control.

Each control step ``k`` (period ``tau``), from the measured state ``(q, qd)`` and the QP's
``qdd``:

1. computed torque from the controller's own model of the arms (their robot descriptions'
   inertias, :class:`qpbench.core.dynamics.TeamDynamics`, RNEA): ``tau_c = M(q) qdd + n(q, qd)`` (N m);
   with ``sensor`` noise the controller sees ``(q, qd) + n_s`` here, as the QP did;
2. actuator noise (``actuator`` channel, N m) is added: ``tau_c <- tau_c + n_a``;
3. saturation (``saturation = true``): ``tau = clip(tau_c, -tau_max, tau_max)`` with each joint's
   torque limit; a joint with ``|tau_c| > tau_max`` is recorded as saturated at that step;
4. MuJoCo integrates the plant's model (with its mismatch: payload, scaled masses, friction,
   damping) with ``tau`` held for the period, ``substeps`` steps of ``tau / substeps`` s with the
   configured integrator;
5. the plant's ``qpos``, ``qvel`` are the measured ``q``, ``qd`` of the next step.

With a perfect model and MuJoCo's semi-implicit ``Euler`` integrator at one substep, step 4 is
the kinematic plant's update to round-off (MuJoCo's acceleration ``M^-1 (tau - n)`` is the
commanded ``qdd``); with ``RK4`` and more substeps it is the continuous-time response to a
torque held over the period.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from time import perf_counter_ns
from typing import Any

import mujoco
import numpy as np

from qpbench.core.dynamics import TeamDynamics
from qpbench.core.errors import RobotDescriptionError
from qpbench.core.kinematics import Arm
from qpbench.core.noise import NoiseSetting
from qpbench.model.plants.base import Plant
from qpbench.model.plants.mjcf import team_mjcf
from qpbench.spec.simulation import MujocoSettings


class MujocoPlant(Plant):
    """The team in one MuJoCo model, driven by computed torque (see the module docstring).

    Args:
        arms: the team (the controller's model of it).
        period: the control period ``tau`` (s).
        settings: integrator, substeps, saturation and the plant's model mismatch.
        steps: the number of steps to record (``K + 1``).
        noise: the rollout's noise setting; the plant uses the ``actuator`` and ``sensor`` channels.
    """

    name = "mujoco"

    def __init__(
        self,
        arms: Sequence[Arm],
        period: float,
        settings: MujocoSettings,
        steps: int,
        noise: NoiseSetting | None = None,
    ) -> None:
        super().__init__(period)
        self.settings = settings
        self.controller = TeamDynamics(arms)
        self.xml = team_mjcf(arms, period, settings)
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as exc:
            raise RobotDescriptionError(f"the MuJoCo model of the team does not compile: {exc}") from None
        self.data = mujoco.MjData(self.model)
        N = self.controller.N
        if self.model.nv != N or self.model.nu != N:
            raise RobotDescriptionError(
                f"the MuJoCo model has {self.model.nv} dofs and {self.model.nu} motors for {N} joints"
            )
        self.limit = np.concatenate([arm.robot.torque_limits() for arm in arms]) * settings.torque_scale
        if not settings.saturation:
            self.limit = np.full(N, np.inf)
        self.actuator_noise = noise if noise is not None and noise.channel == "actuator" else None
        self.sensor_noise = noise if noise is not None and noise.channel == "sensor" else None
        self.torque = np.full((steps, N), np.nan)  # applied (after saturation), N m
        self.commanded = np.full((steps, N), np.nan)  # computed torque (with actuator noise), N m
        self.saturated = np.zeros((steps, N), dtype=bool)
        self.physics_time_ns = 0  # time spent in MuJoCo (the integration alone)
        self.control_time_ns = 0  # time spent in the computed torque and saturation

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q
        self.data.qvel[:] = qd
        mujoco.mj_forward(self.model, self.data)

    def step(self, k: int, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> float:
        start = perf_counter_ns()
        N = q.size
        if self.sensor_noise is None:
            tau = self.controller.inverse_dynamics(q, qd, qdd)
        else:
            n = self.sensor_noise.model.sample(t, k, 2 * N)  # the same draw the QP was built with
            tau = self.controller.inverse_dynamics(q + n[:N], qd + n[N:], qdd)
        if self.actuator_noise is not None:
            tau = tau + self.actuator_noise.model.sample(t, k, N)
        self.commanded[k] = tau
        saturated = np.abs(tau) > self.limit
        if saturated.any():
            self.saturated[k] = saturated
            tau = np.clip(tau, -self.limit, self.limit)
        self.torque[k] = tau
        data = self.data
        data.ctrl[:] = tau
        middle = perf_counter_ns()
        mujoco.mj_step(self.model, data, nstep=self.settings.substeps)
        self.physics_time_ns += perf_counter_ns() - middle
        self.control_time_ns += middle - start
        q[:] = data.qpos
        qd[:] = data.qvel
        speed = np.abs(qd)
        return float(speed.max(initial=0.0)) if not np.isnan(speed).any() else float("nan")

    def records(self, steps: int) -> dict[str, Any]:
        return {
            "torque": self.torque[:steps],
            "torque_commanded": self.commanded[:steps],
            "saturated": self.saturated[:steps],
            "torque_limit": self.limit.copy(),
        }

    def spec(self) -> dict[str, Any]:
        return {"plant": self.name, **asdict(self.settings), "timestep": self.model.opt.timestep}
