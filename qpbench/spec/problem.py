"""Problem files: what to solve. TOML, validated on load, with ``--set key=value`` overrides.

A problem file describes the team (robots, bases, offsets ``h_i``), the communication graph,
the command centre's path, the gains of scheme (10), the time grid and the initial state. See
the README ("Problem files") for every field. Each section is a small frozen dataclass with its
own validator (``TimeSection.from_table``, ``ArmsSection.from_table``, ...; every error names the
file and the field), assembled by :meth:`ProblemSpec.from_table`; :func:`load_problem` reads a
file and returns a :class:`Problem`, which exposes the sections (``problem.simulation``,
``problem.metrics``, ...) and keeps the graph validation built. :meth:`Problem.instantiate`
builds the arms and the QP builder from it.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.resources
import json
import math
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from functools import cached_property
from pathlib import Path as FilePath
from typing import Any

import numpy as np
import scipy.sparse as sp

from qpbench.core.catalogue import builtin_problem_names
from qpbench.core.channel import MAX_ROUNDS, ChannelSettings
from qpbench.core.errors import ProblemFileError, RobotDescriptionError, TopologyError
from qpbench.core.kinematics import Arm, ArmModel, placement
from qpbench.core.names import name_problem
from qpbench.core.noise import NOISE_CHANNELS, NOISE_KINDS, NoiseSetting
from qpbench.core.paths import PATH_KINDS, Path, path_from_spec
from qpbench.core.resources import RunSize, check_problem_memory, graph_edges
from qpbench.core.robot import (
    RobotDescription,
    builtin_robot_names,
    description_from_table,
    load_builtin_robot,
    team_joint_limits,
)
from qpbench.core.topology import (
    DENSE_TOPOLOGY_ARMS,
    GRAPHS,
    SPARSE_GRAPHS,
    Topology,
    sparse_from_edges,
    sparse_random_geometric,
)
from qpbench.spec.checker import Checker
from qpbench.spec.collision import KEYS as COLLISION_KEYS
from qpbench.spec.collision import CollisionSection
from qpbench.spec.gains import Gains
from qpbench.spec.limits import KEYS as LIMITS_KEYS
from qpbench.spec.limits import validate_limits
from qpbench.spec.realtime import KEYS as REALTIME_KEYS
from qpbench.spec.realtime import RealtimeSection
from qpbench.spec.simulation import KEYS, MUJOCO_INTEGRATORS, PLANT_CHANNELS, PLANTS, MujocoSettings

SECTIONS: dict[str, set[str]] = {
    "time": {"duration", "period"},
    "path": {"kind", "point", "centre", "scale", "speed", "radius", "omega", "phase", "terms"},
    "arms": {"count", "robot", "layout", "spacing", "base_rpy", "offset", "bases", "h"},
    "initial": {"mode", "q", "spread", "q_desired"},
    "topology": {"graph", "edges", "adjacency", "pinned", "radius"},
    "gains": {"gamma", "varrho", "vs", "rho", "mu", "omega", "jdf_rho", "jdf_mu"},
    "simulation": {"integrator", "divergence_error", "divergence_velocity", "matrix_format", "plant", "mujoco"},
    "metrics": {"transient", "warmup_steps", "success_error"},
    "noise": {"channel", "kind", "amplitude", "seed"},
    "communication": {"delay", "loss", "quantisation", "rounds", "seed"},
    "limits": LIMITS_KEYS,  # qpbench.spec.limits
    "realtime": REALTIME_KEYS,  # qpbench.spec.realtime
    "collision": COLLISION_KEYS,  # qpbench.spec.collision
}
TOP_LEVEL = {"name", "description", "seed", "robots", *SECTIONS}
#: How deep tables and lists may nest in a problem file. The deepest a valid file goes is four
#: levels (``robots.NAME.rows`` of lists of numbers, ``path.terms`` of tables of lists); the limit
#: leaves room for any such file and refuses one nested thousands deep, which would otherwise
#: exhaust Python's recursion limit in the TOML parser, the overrides or the hash.
MAX_NESTING = 32
#: The most MuJoCo steps per control period (``simulation.mujoco.substeps``): a timestep of
#: ``tau / 1000`` (1 us at the built-in 1 ms) is far below what the plant's accuracy needs.
MAX_SUBSTEPS = 1000
PATH_FIELDS = {
    "point": ({"point"}, set()),
    "pentagram": (set(), {"centre", "scale", "speed"}),
    "circle": ({"centre", "radius", "omega"}, {"phase"}),
    "sum-of-sines": ({"centre", "terms"}, set()),
}
LAYOUTS = ("line", "ring", "grid")
INITIAL_MODES = ("ik", "random", "given")
INTEGRATORS = ("semi-implicit-euler",)


def _plain(value: Any) -> Any:
    """A section's value as the resolved table holds it: sections and settings as tables, tuples
    as lists (what TOML and JSON give back), the rest as it is."""
    if isinstance(value, _Section):
        return value.to_table()
    if is_dataclass(value) and not isinstance(value, type):
        return value.to_table() if hasattr(value, "to_table") else asdict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _vectors(values: list[list[float]]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(v) for v in values)


#: A field of a section that is derived on validation (built once and kept), not part of the
#: resolved table.
_DERIVED = {"table": False}


class _Section:
    """What every section shares: :meth:`to_table`, its part of the resolved table (every default
    filled in; an optional key left out when it is None), from which :attr:`Problem.hash` is
    computed and which ``run.json`` and export manifests record."""

    def to_table(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is not None and f.metadata.get("table", True):
                out[f.name] = _plain(value)
        return out


@dataclass(frozen=True)
class TimeSection(_Section):
    """``[time]``: the task's duration ``T`` and the control period ``tau`` (s), ``T / tau`` whole."""

    duration: float
    period: float = 0.001

    @property
    def steps(self) -> int:
        """Number of control periods; a run solves ``steps + 1`` QPs, at ``t = 0, tau, ..., T``."""
        return int(round(self.duration / self.period))

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> TimeSection:
        duration = ck.number("time", "duration", positive=True)
        period = ck.number("time", "period", 0.001, positive=True)
        steps = duration / period
        if not steps < 2**53:  # also inf: no whole number of steps to check, nor to run
            ck.fail(
                "time.period",
                f"{period} s makes {steps:.3g} steps of the duration {duration} s; a run has at most 2^53",
            )
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            ck.fail("time.period", f"{period} s does not divide the duration {duration} s into whole steps")
        return cls(duration, period)


@dataclass(frozen=True)
class PathTerm(_Section):
    """One term ``amplitude sin(omega t + phase)`` of a sum-of-sines path (m, rad/s, rad)."""

    amplitude: tuple[float, float, float]
    omega: float
    phase: float = 0.0

    @classmethod
    def from_table(cls, ck: Checker, k: int, term: Any) -> PathTerm:
        """``path.terms[k]`` (1-based)."""
        if (
            not isinstance(term, dict)
            or set(term) - {"amplitude", "omega", "phase"}
            or "amplitude" not in term
            or "omega" not in term
        ):
            ck.fail(f"path.terms[{k}]", "must be a table with amplitude (3 numbers), omega and optional phase")
        sub = Checker(ck.source, {"t": term})
        return cls(
            tuple(ck.vector(f"path.terms[{k}].amplitude", term["amplitude"], 3)),
            sub.number("t", "omega", minimum=None),
            sub.number("t", "phase", 0.0, minimum=None),
        )


@dataclass(frozen=True)
class PathSection(_Section):
    """``[path]``: the command centre's desired path ``r_d(t)`` (:mod:`qpbench.core.paths`); the fields
    a kind does not take are None (:data:`PATH_FIELDS`). Positions in m, ``omega`` in rad/s."""

    kind: str
    point: tuple[float, float, float] | None = None
    centre: tuple[float, float, float] | None = None
    scale: float | None = None
    speed: float | None = None  # pentagram: the curve run `speed` times as fast (period 20 / speed s)
    radius: float | None = None
    omega: float | None = None
    phase: float | None = None
    terms: tuple[PathTerm, ...] | None = None

    def build(self) -> Path:
        """The path object (:func:`qpbench.core.paths.path_from_spec`)."""
        return path_from_spec(self.to_table())

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> PathSection:
        kind = ck.choice("path", "kind", PATH_KINDS)
        required, optional = PATH_FIELDS[kind]
        extra = set(table) - required - optional - {"kind"}
        if extra:
            ck.fail(
                f"path.{sorted(extra)[0]}", f"is not a field of a {kind!r} path; it takes {sorted(required | optional)}"
            )
        for key in sorted(required - set(table)):
            ck.fail(f"path.{key}", f"is required for a {kind!r} path")
        values: dict[str, Any] = {}
        for key in ("point", "centre"):
            if key in table:
                values[key] = tuple(ck.vector(f"path.{key}", table[key], 3))
        for key in ("scale", "speed", "radius"):
            if key in table:
                values[key] = ck.number("path", key, positive=True)
        for key in ("omega", "phase"):
            if key in table:
                values[key] = ck.number("path", key, minimum=None)
        if "terms" in table:
            terms = table["terms"]
            if not isinstance(terms, list) or not terms:
                ck.fail("path.terms", "must be a non-empty list of tables {amplitude, omega, phase}")
            values["terms"] = tuple(PathTerm.from_table(ck, k, term) for k, term in enumerate(terms, start=1))
        return cls(kind, **values)


@dataclass(frozen=True)
class ArmsSection(_Section):
    """``[arms]`` (and the ``[robots.NAME]`` tables it uses): the team. ``robot[i]`` is arm
    ``i + 1``'s robot, ``bases[i]`` its base position (m) with orientation ``base_rpy`` (rad,
    every arm), ``h[i]`` its offset ``h_i`` (m; SCHEME.md, "The objective"). Kept from validation:
    ``joints[i]``, the arm's joint count, and ``descriptions``, each robot used (once)."""

    count: int
    robot: tuple[str, ...]
    layout: str
    spacing: float
    base_rpy: tuple[float, float, float]
    offset: tuple[float, float, float]
    bases: tuple[tuple[float, float, float], ...]
    h: tuple[tuple[float, float, float], ...]
    joints: tuple[int, ...] = field(default=(), metadata=_DERIVED)
    descriptions: dict[str, RobotDescription] = field(
        default_factory=dict, compare=False, repr=False, metadata=_DERIVED
    )

    @classmethod
    def from_table(
        cls,
        ck: Checker,
        table: dict[str, Any],
        robots_table: Any,
        base_dir: FilePath | None,
        steps: int,
    ) -> ArmsSection:
        """Validate ``[arms]`` with the file's own ``[robots]``; ``steps`` (the run's, from
        ``[time]``) bounds the memory a run needs before any per-arm list is built."""
        if not isinstance(robots_table, dict):
            ck.fail("robots", "must be a table of robot descriptions ([robots.NAME])")
        local_robots: dict[str, RobotDescription] = {}
        for rname, robot in robots_table.items():
            if not isinstance(robot, dict):
                ck.fail(f"robots.{rname}", "must be a table (a DH table or a URDF)")
            try:
                local_robots[rname] = description_from_table(robot, rname, ck.source, base_dir)
            except RobotDescriptionError as exc:
                ck.fail(f"robots.{rname}", str(exc).split(": ", 2)[-1])
            # A file's robot may not take a built-in robot's name: a reader of the file (or of a
            # report naming the robot) could not tell which one ran. The one exception is the
            # built-in description itself, as a resolved table (run.json) writes every robot used.
            if (
                rname in builtin_robot_names()
                and local_robots[rname].to_table() != load_builtin_robot(rname).to_table()
            ):
                ck.fail(
                    f"robots.{rname}",
                    f"{rname!r} is the name of a built-in robot; give this description another name "
                    f'([robots.my-{rname}] and arms.robot = "my-{rname}"), or drop the table to use the built-in one',
                )
        count = ck.integer("arms", "count", minimum=1)
        # A lower bound (one joint per arm, no edge) before any per-arm list is built; the whole
        # estimate follows once the robots are known (TopologySection.from_table).
        if ck.check_memory:
            check_problem_memory(RunSize(steps + 1, count, count, 1, 0, True), ck.source, lower_bound=True)
        robot_field = table.get("robot")
        if isinstance(robot_field, str):
            robot_names = [robot_field] * count
        elif isinstance(robot_field, list) and all(isinstance(r, str) for r in robot_field):
            if len(robot_field) != count:
                ck.fail("arms.robot", f"lists {len(robot_field)} robots but arms.count is {count}")
            robot_names = list(robot_field)
        else:
            ck.fail("arms.robot", "is required: a robot name or a list of names, one per arm")
        robots: dict[str, RobotDescription] = {}
        for rname in dict.fromkeys(robot_names):  # each robot once, not once per arm
            if rname in local_robots:
                robots[rname] = local_robots[rname]
            elif rname in builtin_robot_names():
                robots[rname] = load_builtin_robot(rname)
            else:
                ck.fail(
                    "arms.robot",
                    f"unknown robot {rname!r}; built-in robots are {builtin_robot_names()}, "
                    f"or define [robots.{rname}] in this file",
                )
        model_joints = {r: robots[r].build_model().nq for r in robots}  # one model per robot, not per arm
        layout = ck.choice("arms", "layout", LAYOUTS, "line")
        spacing = ck.number("arms", "spacing", 1.0, positive=True)
        base_rpy = ck.vector("arms.base_rpy", table.get("base_rpy", [0.0, 0.0, 0.0]), 3)
        offset = ck.vector("arms.offset", table.get("offset", [0.0, 0.0, 0.0]), 3)
        bases = (
            ck.vectors("arms.bases", table["bases"], count, 3) if "bases" in table else _layout(layout, count, spacing)
        )
        h = (
            ck.vectors("arms.h", table["h"], count, 3)
            if "h" in table
            else [[b + o for b, o in zip(base, offset)] for base in bases]
        )
        return cls(
            count,
            tuple(robot_names),
            layout,
            spacing,
            tuple(base_rpy),
            tuple(offset),
            _vectors(bases),
            _vectors(h),
            tuple(model_joints[r] for r in robot_names),
            robots,
        )

    def robot_tables(self) -> dict[str, dict[str, Any]]:
        """The resolved table's ``robots``: each robot used, as a table, by name."""
        return {rname: self.descriptions[rname].to_table() for rname in sorted(set(self.robot))}


@dataclass(frozen=True)
class InitialSection(_Section):
    """``[initial]``: ``q(0)`` given (``q``, one list per arm, rad), drawn around each robot's home
    (``mode = "random"``, uniform within ``spread`` rad) or solved by inverse kinematics
    (``"ik"``); ``q_desired``, the JDF's preset configuration ``q_d`` (default ``q(0)``)."""

    mode: str = "ik"
    q: tuple[tuple[float, ...], ...] | None = None
    spread: float | None = None
    q_desired: tuple[tuple[float, ...], ...] | None = None

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], arms: ArmsSection) -> InitialSection:
        mode = ck.choice("initial", "mode", INITIAL_MODES, "ik")
        joints = list(arms.joints)
        q = spread = q_desired = None
        if mode == "given" or "q" in table:
            if "q" not in table:
                ck.fail("initial.q", "is required when initial.mode is 'given' (one list of joint angles per arm)")
            q = _vectors(ck.vectors("initial.q", table["q"], arms.count, joints))
        if mode == "random":
            spread = ck.number("initial", "spread", 0.5, positive=True)
        if "q_desired" in table:
            q_desired = _vectors(ck.vectors("initial.q_desired", table["q_desired"], arms.count, joints))
        return cls(mode, q, spread, q_desired)


@dataclass(frozen=True)
class TopologySection(_Section):
    """``[topology]``: the communication graph ``W`` (a named graph, ``edges`` as 1-based pairs,
    an ``adjacency`` matrix, or a random geometric graph of ``radius`` in the unit square) and
    the arms that hear the command centre (``pinned``, 1-based). Kept from validation:
    ``graph_built``, the graph as validated (sparse ``W`` for every kind but ``adjacency``;
    ``L + V`` nonsingular), which :meth:`Problem.topology` makes dense once."""

    graph: str
    edges: tuple[tuple[int, int], ...] | None = None
    adjacency: tuple[tuple[float, ...], ...] | None = None
    radius: float | None = None
    pinned: tuple[int, ...] = (1,)
    graph_built: Topology | None = field(default=None, compare=False, repr=False, metadata=_DERIVED)

    @classmethod
    def from_table(
        cls, ck: Checker, table: dict[str, Any], arms: ArmsSection, seed: int, steps: int, matrix_format: Any
    ) -> TopologySection:
        """Validate ``[topology]``; first (once the graph's kind is known, before any graph or array
        is built) check that a run of ``steps`` steps fits in memory (``matrix_format``: the file's
        ``simulation.matrix_format``)."""
        count, joints = arms.count, list(arms.joints)
        graph = ck.choice("topology", "graph", (*GRAPHS, "random-geometric", "edges", "adjacency"), "chain")
        if ck.check_memory:
            check_problem_memory(
                RunSize(
                    steps + 1,
                    count,
                    sum(joints),
                    max(joints),
                    graph_edges(graph, count, table),
                    matrix_format == "sparse" or (matrix_format != "dense" and sum(joints) > 200),
                ),
                ck.source,
            )
        edges_out = matrix = radius = None
        if graph == "edges":
            edges = table.get("edges")
            if not isinstance(edges, list) or not all(
                isinstance(e, list)
                and len(e) == 2
                and all(isinstance(i, int) and 1 <= i <= count for i in e)
                and e[0] != e[1]
                for e in edges
            ):
                ck.fail("topology.edges", f"must be a list of pairs [i, k] of distinct arm numbers in 1..{count}")
            edges_out = tuple(tuple(e) for e in edges)
            adjacency = sparse_from_edges(count, edges)
        elif graph == "adjacency":
            matrix = ck.vectors("topology.adjacency", table.get("adjacency"), count, count)
            adjacency = np.array(matrix)
            if not np.allclose(adjacency, adjacency.T) or np.any(np.diag(adjacency) != 0) or np.any(adjacency < 0):
                ck.fail("topology.adjacency", "must be symmetric, non-negative, with a zero diagonal")
            matrix = _vectors(matrix)
        elif graph == "random-geometric":
            radius = ck.number("topology", "radius", positive=True)
            adjacency = sparse_random_geometric(count, radius, seed)
        else:
            adjacency = SPARSE_GRAPHS[graph](count)  # validation builds no s x s array
        pinned = table.get("pinned", [1])
        if (
            not isinstance(pinned, list)
            or not pinned
            or not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= count for i in pinned)
        ):
            ck.fail("topology.pinned", f"must be a non-empty list of arm numbers in 1..{count}, got {pinned!r}")
        pinning = np.zeros(count)
        pinning[[i - 1 for i in pinned]] = 1.0
        built = Topology(adjacency, pinning)
        try:
            built.validate()
        except TopologyError as exc:
            ck.fail("topology", str(exc))
        return cls(graph, edges_out, matrix, radius, tuple(sorted(set(pinned))), built)


@dataclass(frozen=True)
class GainsSection(Gains, _Section):
    """``[gains]``: the gains of scheme (10) (:class:`qpbench.model.scheme.Gains`, whose docstring gives
    their meaning and units); ``jdf_rho`` and ``jdf_mu`` only when the file sets them."""

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> GainsSection:
        values = {key: ck.number("gains", key) for key in ("gamma", "varrho", "vs", "rho", "mu", "omega")}
        for key in ("jdf_rho", "jdf_mu"):
            if key in table:
                values[key] = ck.number("gains", key)
        return cls(**values)


@dataclass(frozen=True)
class SimulationSection(_Section):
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


@dataclass(frozen=True)
class MetricsSection(_Section):
    """``[metrics]``: the task metrics are taken for ``t >= transient`` (s), solve times after
    ``warmup_steps``; a rollout succeeds with a largest tracking error of ``success_error`` (m).
    A transient as long as the run (a run shortened with ``--set time.duration=...``) is not an
    error: the metrics clip it to half the run and say so (:func:`qpbench.analysis.metrics.clipped_transient`)."""

    transient: float = 0.0
    warmup_steps: int = 10
    success_error: float = 1e-3

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> MetricsSection:
        return cls(
            ck.number("metrics", "transient", 0.0),
            ck.integer("metrics", "warmup_steps", 10),
            ck.number("metrics", "success_error", 1e-3, positive=True),
        )


@dataclass(frozen=True)
class NoiseSection(_Section):
    """``[noise]``: the problem's own noise (:mod:`qpbench.core.noise`): a model ``kind`` of
    ``amplitude`` on a ``channel``, drawn from ``seed`` (default: the problem's)."""

    channel: str
    kind: str
    amplitude: float
    seed: int

    def setting(self):
        """The :class:`qpbench.core.noise.NoiseSetting` of the section."""

        return NoiseSetting.from_table(self.to_table())

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], seed: int, plant: str) -> NoiseSection:
        """Validate ``[noise]``; ``plant`` (``simulation.plant``) decides whether the plant's
        channels exist."""

        section = cls(
            ck.choice("noise", "channel", NOISE_CHANNELS),
            ck.choice("noise", "kind", NOISE_KINDS),
            ck.number("noise", "amplitude"),
            ck.integer("noise", "seed", seed),
        )
        if section.channel in PLANT_CHANNELS and plant != "mujoco":
            ck.fail(
                "noise.channel",
                f"{section.channel!r} noise exists only in the MuJoCo plant; set "
                "simulation.plant = \"mujoco\" (or use the 'measurement' or 'acceleration' channel)",
            )
        return section


@dataclass(frozen=True)
class CommunicationSection(ChannelSettings, _Section):
    """``[communication]``: the distributed backends' channel, a
    :class:`qpbench.core.channel.ChannelSettings` (``delay`` in control steps, ``loss`` the
    probability that a message is lost, below 1, ``quantisation`` its step, 0 for none,
    ``rounds`` per control step, losses drawn from ``seed``, by default the problem's)."""

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], seed: int, steps: int) -> CommunicationSection:
        """Validate ``[communication]``; ``steps`` (the run's) bounds the delay."""
        section = cls(
            ck.integer(
                "communication",
                "delay",
                0,
                maximum=steps,
                why="the run's steps, time.duration / time.period: a longer delay never delivers a message",
            ),
            ck.number("communication", "loss", 0.0),
            ck.number("communication", "quantisation", 0.0),
            ck.integer(
                "communication",
                "rounds",
                1,
                minimum=1,
                maximum=MAX_ROUNDS,
                why="rounds of messages per control step; more would stall every control step",
            ),
            ck.integer("communication", "seed", seed),
        )
        if section.loss >= 1.0:
            ck.fail("communication.loss", f"must be a probability below 1, got {section.loss!r}")
        return section


@dataclass(frozen=True, kw_only=True)
class LimitsSection(_Section):
    """``[limits]``: the joint limits that bind and the task's form (:mod:`qpbench.spec.limits`,
    whose docstring gives every key and unit; validated there); ``weight`` only for the soft
    task; ``overrides`` as the file gives them (each narrows a robot's limit)."""

    apply: tuple[str, ...]
    task: str
    weight: float | None = None
    position_stiffness: float
    position_damping: float
    velocity_gain: float
    overrides: tuple[dict[str, Any], ...] = ()
    torque: bool | None = None  # True: torque limits as rows G x <= h (qpbench.model.torque_limits)
    torque_scale: float | None = None  # with torque only: factor on every torque limit

    @classmethod
    def from_table(
        cls,
        ck: Checker,
        raw: dict[str, Any],
        robot_limits: list[dict[str, np.ndarray]],
        period: float,
        robots: list[RobotDescription] | None = None,
    ) -> LimitsSection:
        """Validate ``[limits]`` of ``raw`` against each arm's robot limits and the period (and,
        for torque limits, each arm's robot description)."""
        table = validate_limits(ck, raw, robot_limits, period, robots)
        table["apply"] = tuple(table["apply"])
        table["overrides"] = tuple(table["overrides"])
        return cls(**table)


@dataclass(frozen=True)
class ProblemSpec(_Section):
    """A validated problem file, section by section (every default filled in): what
    :class:`Problem` exposes, and, by :meth:`to_table`, the resolved table its hash is taken of.
    The optional sections (``noise``, ``communication``, ``limits``, ``realtime``) are None when the file has
    none."""

    name: str
    description: str
    seed: int
    time: TimeSection
    path: PathSection
    arms: ArmsSection
    initial: InitialSection
    topology: TopologySection
    gains: GainsSection
    simulation: SimulationSection
    metrics: MetricsSection
    noise: NoiseSection | None = None
    communication: CommunicationSection | None = None
    limits: LimitsSection | None = None
    realtime: RealtimeSection | None = None
    collision: CollisionSection | None = None  # qpbench.spec.collision

    def to_table(self) -> dict[str, Any]:
        """The resolved table: every section's table, and ``robots``, each robot used as a table."""
        return {**super().to_table(), "robots": self.arms.robot_tables()}

    @classmethod
    def from_table(
        cls, raw: dict[str, Any], source: str, base_dir: FilePath | None = None, check_memory: bool = True
    ) -> ProblemSpec:
        """Validate a raw problem table (as parsed from TOML), section by section: each error
        names the file and the field (:class:`~qpbench.core.errors.ProblemFileError`); with
        ``check_memory``, a problem whose run would not fit in memory is refused."""
        ck = Checker(source, raw, check_memory, SECTIONS)
        unknown = set(raw) - TOP_LEVEL
        if unknown:
            ck.fail(sorted(unknown)[0], f"unknown key; known top-level keys: {sorted(TOP_LEVEL)}")
        name = raw.get("name")
        if not isinstance(name, str) or not name:
            ck.fail("name", "is required and must be a non-empty string")
        unsafe = name_problem(name)  # the name is a folder of reports/ and a file of the cache
        if unsafe is not None:
            ck.fail("name", unsafe)
        tables = {section: ck.table(section) for section in SECTIONS}
        seed = ck.integer(None, "seed", 0)
        time = TimeSection.from_table(ck, tables["time"])
        path = PathSection.from_table(ck, tables["path"])
        arms = ArmsSection.from_table(ck, tables["arms"], raw.get("robots", {}), base_dir, time.steps)
        initial = InitialSection.from_table(ck, tables["initial"], arms)
        matrix_format = tables["simulation"].get("matrix_format", "auto")
        topology = TopologySection.from_table(ck, tables["topology"], arms, seed, time.steps, matrix_format)
        gains = GainsSection.from_table(ck, tables["gains"])
        simulation = SimulationSection.from_table(ck, tables["simulation"])
        metrics = MetricsSection.from_table(ck, tables["metrics"])
        noise = NoiseSection.from_table(ck, tables["noise"], seed, simulation.plant) if tables["noise"] else None
        communication = (
            CommunicationSection.from_table(ck, tables["communication"], seed, time.steps)
            if tables["communication"]
            else None
        )
        limits = None
        if "limits" in raw:  # joint limits (qpbench.spec.limits)
            robot_limits = team_joint_limits([arms.descriptions[r] for r in arms.robot])
            robots = [arms.descriptions[r] for r in arms.robot]
            limits = LimitsSection.from_table(ck, raw, robot_limits, time.period, robots)
        realtime = RealtimeSection.from_table(ck, tables["realtime"], time.period) if "realtime" in raw else None
        collision = CollisionSection.from_table(ck, raw, arms.joints, time.period) if "collision" in raw else None
        return cls(
            name,
            str(raw.get("description", "")),
            seed,
            time,
            path,
            arms,
            initial,
            topology,
            gains,
            simulation,
            metrics,
            noise,
            communication,
            limits,
            realtime,
            collision,
        )


def _layout(layout: str, count: int, spacing: float) -> list[list[float]]:
    """Base positions (m): a line along y, a ring of circumference ``count * spacing``, or a
    square grid in the x-y plane."""
    if layout == "line":
        return [[0.0, spacing * i, 0.0] for i in range(count)]
    if layout == "ring":
        radius = count * spacing / (2 * math.pi) if count > 1 else 0.0
        return [
            [radius * math.cos(2 * math.pi * i / count), radius * math.sin(2 * math.pi * i / count), 0.0]
            for i in range(count)
        ]
    side = math.ceil(math.sqrt(count))
    return [[spacing * (i // side), spacing * (i % side), 0.0] for i in range(count)]


def check_nesting(raw: Any, source: str) -> None:
    """Refuse a table nested deeper than :data:`MAX_NESTING` levels of tables and lists
    (:class:`ProblemFileError` naming the file and the dotted path where it passes the limit).
    The walk is iterative, so a table of any depth is measured without recursion."""
    stack: list[tuple[Any, int, str]] = [(raw, 0, "")]
    while stack:
        value, depth, where = stack.pop()
        if isinstance(value, dict):
            children = [(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()]
        elif isinstance(value, list):
            children = [(v, f"{where}[{i}]") for i, v in enumerate(value)]
        else:
            continue
        if depth >= MAX_NESTING:
            raise ProblemFileError(
                source,
                where.split(".")[0].split("[")[0] or None,
                f"nests tables or lists deeper than {MAX_NESTING} levels (at {where[:80]}...); a problem "
                "file needs at most four",
            )
        stack.extend((child, depth + 1, path) for child, path in children)


def apply_overrides(raw: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``key=value`` overrides (dotted keys, TOML values: ``arms.count=16``,
    ``gains.omega=0``, ``path.kind="point"``; a bare word is taken as a string). Refuses a table
    or an override nested deeper than :data:`MAX_NESTING` (:func:`check_nesting`)."""
    if isinstance(overrides, (str, bytes)) or not all(isinstance(item, str) for item in overrides):
        raise TypeError(
            f"argument 'overrides' must be a list of 'key=value' strings (as --set takes), got {overrides!r}"
        )
    check_nesting(raw, source)
    raw = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ProblemFileError(source, None, f"override {item!r} must have the form key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if not all(part.strip() for part in key.split(".")):  # '=5', 'time.=1', 'a..b=1'
            raise ProblemFileError(
                source, None, f"override {item!r} must have the form key=value with a dotted key (arms.count=16)"
            )
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        except RecursionError:
            raise ProblemFileError(source, key, f"the override nests deeper than {MAX_NESTING} levels") from None
        check_nesting({key: value}, f"{source} (override {key})")
        parts = key.split(".")
        node = raw
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ProblemFileError(source, key, f"cannot override inside {part!r}, which is not a table")
            node = child
        node[parts[-1]] = value
    return raw


def load_problem(name_or_path: str | FilePath, overrides: list[str] | None = None) -> Problem:
    """Load and validate a problem by built-in name or file path, applying ``overrides`` (a list
    of ``key=value`` strings, as ``--set`` takes). A ``TypeError`` names the argument of the
    wrong type; a file nested deeper than :data:`MAX_NESTING` is a :class:`ProblemFileError`."""
    if not isinstance(name_or_path, (str, FilePath)):
        raise TypeError(
            f"argument 'name_or_path' must be a built-in problem name or a path, got {type(name_or_path).__name__} "
            f"{name_or_path!r}"
        )
    if overrides is not None and (
        isinstance(overrides, (str, bytes))
        or not isinstance(overrides, (list, tuple))
        or not all(isinstance(item, str) for item in overrides)
    ):
        raise TypeError(
            f"argument 'overrides' must be a list of 'key=value' strings (as --set takes), got {overrides!r}"
        )
    path = FilePath(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ProblemFileError(str(path), None, "no such problem file")
        source, text, base_dir = str(path), path.read_text(), path.parent
    elif str(name_or_path) in builtin_problem_names():
        resource = importlib.resources.files("qpbench.problems") / f"{name_or_path}.toml"
        source, text, base_dir = f"built-in problem {name_or_path}", resource.read_text(), None
    else:
        raise ProblemFileError(
            str(name_or_path),
            None,
            f"neither a problem file nor a built-in problem; built-in problems are {builtin_problem_names()}",
        )
    _check_dotted_keys(text, source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(source, None, f"is not valid TOML: {exc}") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ProblemFileError(
            source,
            None,
            f"nests arrays or inline tables deeper than the TOML parser can follow (the limit is {MAX_NESTING})",
        ) from None
    return problem_from_dict(raw, source, list(overrides or []), base_dir)


#: A line that starts with a key (or a table header) of more than MAX_NESTING bare dotted parts.
_DEEP_KEY = re.compile(rf"^[ \t]*\[*[ \t]*(?:[A-Za-z0-9_-]+[ \t]*\.[ \t]*){{{MAX_NESTING},}}", re.MULTILINE)


def _check_dotted_keys(text: str, source: str) -> None:
    """Refuse, before parsing, a key of more than :data:`MAX_NESTING` bare dotted parts: tomllib
    takes time quadratic in their number (seconds for 20000), and :func:`check_nesting` would
    refuse the table anyway. Only in a file without multi-line strings, where every line start
    is a key, a header, a comment or a value (never a bare dotted word), so that no valid file is
    refused by it."""
    if '"""' in text or "'''" in text:
        return
    match = _DEEP_KEY.search(text)
    if match is not None:
        raise ProblemFileError(
            source,
            match.group(0).strip().lstrip("[").split(".")[0].strip() or None,
            f"has a key of more than {MAX_NESTING} dotted parts, nesting tables deeper than {MAX_NESTING} levels; "
            "a problem file needs at most four",
        )


def problem_from_dict(
    raw: dict[str, Any], source: str = "<problem>", overrides: list[str] | None = None, base_dir: FilePath | None = None
) -> Problem:
    """Validate a raw problem table (as parsed from TOML, or a resolved table such as
    ``run.json``'s ``resolved_problem``, which gives the same problem and hash back)."""
    raw = apply_overrides(raw, overrides or [], source)
    return Problem(ProblemSpec.from_table(raw, source, base_dir), source)


class Problem:
    """A validated problem: its typed sections (:class:`ProblemSpec`; ``problem.simulation``,
    ``problem.metrics``, ...), the robots it uses, and the graph, built once on validation.

    :attr:`resolved` is the serialised form (every default filled in): what :attr:`hash` is taken
    of and ``run.json`` and export manifests record; code reads the sections, not its keys.
    """

    @classmethod
    def from_resolved(cls, resolved: dict[str, Any], source: str = "run.json") -> Problem:
        """The problem of a resolved table (``run.json``'s ``resolved_problem``, an export
        manifest's ``problem``): validated again, with the same hash, but not refused for the
        memory its run needs (it ran), so that a report renders on any machine."""
        check_nesting(resolved, source)
        return cls(ProblemSpec.from_table(resolved, source, check_memory=False), source)

    def __init__(self, spec: ProblemSpec, source: str) -> None:
        self.spec = spec
        self.source = source
        self.robots: dict[str, RobotDescription] = spec.arms.descriptions
        self.resolved: dict[str, Any] = spec.to_table()
        self._topology: Topology | None = None  # dense, made on first use (topology())

    @property
    def name(self) -> str:
        """The problem's name."""
        return self.spec.name

    @property
    def description(self) -> str:
        """Its one-line description."""
        return self.spec.description

    @property
    def seed(self) -> int:
        """The seed of every random draw."""
        return self.spec.seed

    @property
    def time(self) -> TimeSection:
        """The ``[time]`` section."""
        return self.spec.time

    @property
    def arms(self) -> ArmsSection:
        """The ``[arms]`` section (with each arm's joint count and robot)."""
        return self.spec.arms

    @property
    def initial(self) -> InitialSection:
        """The ``[initial]`` section."""
        return self.spec.initial

    @property
    def gains(self) -> GainsSection:
        """The ``[gains]`` section, a :class:`qpbench.model.scheme.Gains`."""
        return self.spec.gains

    @property
    def simulation(self) -> SimulationSection:
        """The ``[simulation]`` section (with the plant's settings)."""
        return self.spec.simulation

    @property
    def metrics(self) -> MetricsSection:
        """The ``[metrics]`` section."""
        return self.spec.metrics

    @property
    def communication(self) -> CommunicationSection | None:
        """The ``[communication]`` section, or None (a perfect channel)."""
        return self.spec.communication

    @property
    def limits(self) -> LimitsSection | None:
        """The ``[limits]`` section, or None (no joint limits)."""
        return self.spec.limits

    @property
    def collision(self) -> CollisionSection | None:
        """The ``[collision]`` section, or None (no collision rows; :mod:`qpbench.spec.collision`)."""
        return self.spec.collision

    @property
    def realtime(self) -> RealtimeSection | None:
        """The ``[realtime]`` section, or None (the ideal loop: every answer acts at once)."""
        return self.spec.realtime

    @property
    def duration(self) -> float:
        """``T`` (s)."""
        return self.spec.time.duration

    @property
    def period(self) -> float:
        """``tau`` (s)."""
        return self.spec.time.period

    @property
    def steps(self) -> int:
        """Number of control periods; the run solves ``steps + 1`` QPs, at ``t = 0, tau, ..., T``."""
        return self.spec.time.steps

    @property
    def hash(self) -> str:
        """SHA-256 of the resolved problem (canonical JSON): equal hashes mean equal runs."""
        text = json.dumps(self.resolved, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @cached_property
    def path(self) -> Path:
        """The command centre's path ``r_d(t)`` of the ``[path]`` section (``spec.path``)."""
        return self.spec.path.build()

    @property
    def noise(self):
        """The problem's noise setting (:class:`qpbench.core.noise.NoiseSetting`; section ``spec.noise``),
        or None."""
        return None if self.spec.noise is None else self.spec.noise.setting()

    def topology(self) -> Topology:
        """The graph of the ``[topology]`` section (``spec.topology``): the graph validation built
        (sparse), made dense on first use for a team of at most :data:`DENSE_TOPOLOGY_ARMS` arms
        and kept sparse (CSR) above (an ``s x s`` array is 800 MB at 10000 arms); kept, read-only,
        shared by every instance."""
        if self._topology is None:
            built = self.spec.topology.graph_built
            W = built.adjacency
            if sp.issparse(W) and W.shape[0] > DENSE_TOPOLOGY_ARMS:
                W = sp.csr_matrix(W, dtype=float)
                W.sort_indices()
                arrays = [W.data, W.indices, W.indptr]
            else:
                W = W.toarray() if sp.issparse(W) else np.array(W, dtype=float)
                arrays = [W]
            v = np.array(built.pinning, dtype=float)
            for array in (*arrays, v):
                array.flags.writeable = False
            self._topology = Topology(W, v)
        return self._topology

    def build_arms(self) -> list[Arm]:
        """The arms of ``[arms]``, each at its base; the arms of one robot share one pinocchio model
        for their one-arm computations (:class:`qpbench.core.kinematics.ArmModel`)."""
        a = self.spec.arms
        shared = {name: ArmModel(self.robots[name]) for name in dict.fromkeys(a.robot)}
        return [
            Arm(
                i + 1,
                self.robots[a.robot[i]],
                placement(list(a.bases[i]), list(a.base_rpy)),
                np.array(a.h[i]),
                shared[a.robot[i]],
            )
            for i in range(a.count)
        ]

    def initial_configuration(self, arms: list[Arm]) -> np.ndarray:
        """``q(0)``: given, drawn around each robot's home from the problem's seed, or solved by
        inverse kinematics so that ``f_i(q_i(0)) - h_i = r_d(0)`` (SCHEME.md, "The objective")."""
        init = self.spec.initial
        if init.q is not None:
            return np.concatenate([np.array(q, dtype=float) for q in init.q])
        if init.mode == "random":
            rng = np.random.default_rng(self.seed)
            return np.concatenate([arm.home + rng.uniform(-init.spread, init.spread, arm.nq) for arm in arms])
        r0 = self.path.position(0.0)
        return np.concatenate([arm.inverse_kinematics(r0 + arm.h) for arm in arms])
