"""Robot descriptions: a DH table (standard or modified) or a URDF, and the pinocchio model of each.

A DH row holds ``a`` (m), ``alpha`` (rad), ``d`` (m), ``theta`` (rad, a constant offset) and the
``joint`` type (``revolute``, ``prismatic`` or ``fixed``).

- Standard (distal) DH: ``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; joint ``i`` turns
  about the z axis of frame ``i-1``.
- Modified (proximal, Craig) DH: ``T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i + q_i) Tz(d_i)``;
  each row then holds ``(alpha_{i-1}, a_{i-1}, d_i, theta_i)``, as in the paper's Table II.

The end effector is the frame after the last row. Kinematic quantities are computed by pinocchio.

Dynamics: a DH row may carry its link's ``mass`` (kg), centre of mass ``com`` (m) and rotational
inertia ``inertia = [ixx, iyy, izz, ixy, ixz, iyz]`` (kg m^2, about the centre of mass), both in
the row's DH frame ``i`` (the frame at the end of the row's transform); they become the
inertias of the pinocchio model (a fixed row's mass joins the link before it). A URDF robot
takes its own ``<inertial>`` elements. ``[limits] torque`` gives each joint's torque limit (N m);
a URDF robot without it takes its ``<limit effort>`` (pinocchio's ``effortLimit``).
"""

from __future__ import annotations

import functools
import importlib.resources
import math
import tomllib
import xml.parsers.expat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from qpbench.core.errors import RobotDescriptionError

JOINT_TYPES = ("revolute", "prismatic", "fixed")
CONVENTIONS = ("standard", "modified")
EE_FRAME = "qpbench_ee"


@dataclass(frozen=True)
class DHRow:
    """One Denavit-Hartenberg row (lengths in m, angles in rad)."""

    a: float = 0.0
    alpha: float = 0.0
    d: float = 0.0
    theta: float = 0.0
    joint: str = "revolute"
    mass: float = 0.0  # kg
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, in DH frame i
    inertia: tuple[float, ...] = (0.0,) * 6  # kg m^2 about the CoM: ixx, iyy, izz, ixy, ixz, iyz

    def spatial_inertia(self) -> pin.Inertia:
        """The link's inertia in its DH frame (pinocchio: mass, lever, rotational inertia at the CoM)."""
        ixx, iyy, izz, ixy, ixz, iyz = self.inertia
        rotational = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        return pin.Inertia(self.mass, np.array(self.com, dtype=float), rotational)


@dataclass(frozen=True)
class RobotDescription:
    """A serial arm: either a DH table or a URDF (``urdf_xml`` with the name of its ``ee_frame``)."""

    name: str
    convention: str | None = None
    rows: tuple[DHRow, ...] = ()
    urdf_xml: str | None = None
    ee_frame: str | None = None
    home: tuple[float, ...] | None = None
    description: str = ""
    torque: tuple[float, ...] | None = None  # N m per joint ([limits] torque)
    source: str = field(default="", compare=False)
    #: The ``[limits]`` table as given (``LIMIT_KEYS``, one value per joint); see :meth:`joint_limits`.
    limits: dict[str, tuple[float, ...]] | None = field(default=None, compare=False)

    @property
    def is_urdf(self) -> bool:
        return self.urdf_xml is not None

    def to_table(self) -> dict[str, Any]:
        """The description as a TOML-ready table (the URDF inline), for manifests."""
        table: dict[str, Any] = {"name": self.name, "description": self.description}
        if self.home is not None:
            table["home"] = list(self.home)
        if self.limits:
            table["limits"] = {key: list(values) for key, values in self.limits.items()}
        if self.is_urdf:
            table["urdf_xml"] = self.urdf_xml
            table["ee_frame"] = self.ee_frame
        else:
            table["convention"] = self.convention
            table["rows"] = [
                {"a": r.a, "alpha": r.alpha, "d": r.d, "theta": r.theta, "joint": r.joint}
                | ({"mass": r.mass, "com": list(r.com), "inertia": list(r.inertia)} if r.mass else {})
                for r in self.rows
            ]
        if self.torque is not None:
            table.setdefault("limits", {})["torque"] = list(self.torque)
        return table

    def torque_limits(self) -> np.ndarray:
        """Each joint's torque limit (N m): ``[limits] torque``, else a URDF's ``effort``; inf
        where none is given."""
        if self.torque is not None:
            return np.array(self.torque, dtype=float)
        if self.is_urdf:
            effort = np.array(self.build_model().effortLimit, dtype=float)
            return np.where((effort > 0) & (effort < 1e30), effort, np.inf)
        return np.full(sum(r.joint != "fixed" for r in self.rows), np.inf)

    def build_model(self) -> pin.Model:
        """The arm's pinocchio model in its own base frame, with the end-effector frame
        ``qpbench_ee`` added."""
        if self.is_urdf:
            try:
                model = pin.buildModelFromXML(self.urdf_xml)
            except ValueError as exc:  # urdfdom's "does not contain a valid URDF model"
                raise RobotDescriptionError(f"{self.source or self.name}: robot {self.name!r}: {exc}") from None
            if not model.existFrame(self.ee_frame):
                known = sorted({f.name for f in model.frames})
                raise RobotDescriptionError(
                    f"{self.source or self.name}: ee_frame {self.ee_frame!r} is not a frame of the "
                    f"URDF; frames are {known}"
                )
            parent = model.frames[model.getFrameId(self.ee_frame)]
            model.addFrame(pin.Frame(EE_FRAME, parent.parentJoint, parent.placement, pin.FrameType.OP_FRAME))
        else:
            model = _model_from_dh(self.name, self.convention, self.rows)
        if model.nq == 0:
            raise RobotDescriptionError(
                f"{self.source or self.name}: robot {self.name!r} has no movable joint (its model has "
                "nq = 0); an arm needs at least one revolute or prismatic joint"
            )
        if model.nq != model.nv:
            raise RobotDescriptionError(
                f"{self.source or self.name}: only revolute and prismatic joints are supported "
                f"(nq={model.nq} differs from nv={model.nv})"
            )
        return model

    def joint_limits(self) -> dict[str, np.ndarray]:
        """The joint limits, one array of length ``nq`` per key of :data:`LIMIT_KEYS`: position
        bounds (rad, or m for a prismatic joint), speed (rad/s) and acceleration (rad/s^2)
        magnitudes; ``inf`` (or ``-inf`` below) where none is known. A URDF robot takes position
        and velocity limits from the URDF (pinocchio's ``lowerPositionLimit``,
        ``upperPositionLimit`` and ``velocityLimit``; a URDF has no acceleration limit); a
        ``[limits]`` table overrides them key by key. The key ``torque`` adds the torque limits
        (N m, :meth:`torque_limits`)."""
        model = self.build_model()
        n = model.nq
        out = {
            "position_lower": np.full(n, -np.inf),
            "position_upper": np.full(n, np.inf),
            "velocity": np.full(n, np.inf),
            "acceleration": np.full(n, np.inf),
        }
        if self.is_urdf:
            lower, upper = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
            velocity = np.array(model.velocityLimit)
            huge = 1e10  # pinocchio's stand-in for "no limit" is the largest float
            out["position_lower"] = np.where(np.abs(lower) < huge, lower, -np.inf)
            out["position_upper"] = np.where(np.abs(upper) < huge, upper, np.inf)
            out["velocity"] = np.where((velocity > 0) & (velocity < huge), velocity, np.inf)
        for key, values in (self.limits or {}).items():
            if key in out:
                out[key] = np.array(values, dtype=float)
        out["torque"] = self.torque_limits()
        return out


def team_joint_limits(robots: Sequence[RobotDescription]) -> list[dict[str, np.ndarray]]:
    """:meth:`RobotDescription.joint_limits` of each robot of a team (one per arm), computed once
    per description object (a model is built for each: once per robot, not once per arm), each
    arm given its own copies of the arrays."""
    computed: dict[int, dict[str, np.ndarray]] = {}
    out = []
    for robot in robots:
        limits = computed.get(id(robot))
        if limits is None:
            limits = computed[id(robot)] = robot.joint_limits()
        out.append({key: values.copy() for key, values in limits.items()})
    return out


#: The keys of a robot's ``[limits]`` table (one list per key, one value per joint).
LIMIT_KEYS = ("position_lower", "position_upper", "velocity", "acceleration")


def _limits_from_table(raw: Any, where: str, n_joints: int | None) -> dict[str, tuple[float, ...]] | None:
    """Validate a robot's ``[limits]`` table: lists of ``n_joints`` numbers (``inf`` allowed via
    TOML's ``inf``), lower below upper, speeds and accelerations positive. (Its ``torque`` key is
    the torque limits, read by :func:`_torque_limits`.)"""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise RobotDescriptionError(f"{where}: field 'limits' must be a table with keys {list(LIMIT_KEYS)}")
    raw = {key: value for key, value in raw.items() if key != "torque"}
    unknown = set(raw) - set(LIMIT_KEYS)
    if unknown:
        raise RobotDescriptionError(
            f"{where}: limits has unknown key(s) {sorted(unknown)}; known: {[*LIMIT_KEYS, 'torque']}"
        )
    out = {}
    for key, values in raw.items():
        if (
            not isinstance(values, list)
            or (n_joints is not None and len(values) != n_joints)
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or v != v for v in values)
        ):
            size = "one per joint" if n_joints is None else f"{n_joints}, one per joint"
            raise RobotDescriptionError(f"{where}: limits.{key} must be a list of numbers ({size})")
        if key in ("velocity", "acceleration") and any(v <= 0 for v in values):
            raise RobotDescriptionError(f"{where}: limits.{key} must be positive (a magnitude)")
        out[key] = tuple(float(v) for v in values)
    if (
        "position_lower" in out
        and "position_upper" in out
        and any(lo >= hi for lo, hi in zip(out["position_lower"], out["position_upper"]))
    ):
        raise RobotDescriptionError(f"{where}: limits.position_lower must be below limits.position_upper")
    return out


def _rx(angle: float) -> pin.SE3:
    return pin.SE3(pin.utils.rotate("x", angle), np.zeros(3))


def _rz(angle: float) -> pin.SE3:
    return pin.SE3(pin.utils.rotate("z", angle), np.zeros(3))


def _tx(length: float) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([length, 0.0, 0.0]))


def _tz(length: float) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([0.0, 0.0, length]))


def _row_transforms(convention: str, row: DHRow) -> tuple[pin.SE3, pin.SE3]:
    """Split a row's transform into the part before the joint motion and the part after it."""
    if convention == "standard":
        if row.joint == "prismatic":
            return _rz(row.theta) * _tz(row.d), _tx(row.a) * _rx(row.alpha)
        return _rz(row.theta), _tz(row.d) * _tx(row.a) * _rx(row.alpha)
    before = _rx(row.alpha) * _tx(row.a)
    if row.joint == "prismatic":
        return before * _rz(row.theta) * _tz(row.d), pin.SE3.Identity()
    return before * _tz(row.d) * _rz(row.theta), pin.SE3.Identity()


def _model_from_dh(name: str, convention: str, rows: tuple[DHRow, ...]) -> pin.Model:
    model = pin.Model()
    model.name = name
    parent = 0
    pending = pin.SE3.Identity()
    for k, row in enumerate(rows, start=1):
        before, after = _row_transforms(convention, row)
        if row.joint == "fixed":
            pending = pending * before * after
            if row.mass and parent != 0:  # a fixed link rides on the joint before it
                model.appendBodyToJoint(parent, row.spatial_inertia(), pending)
            continue
        joint = pin.JointModelRZ() if row.joint == "revolute" else pin.JointModelPZ()
        parent = model.addJoint(parent, joint, pending * before, f"joint{k}")
        # DH frame i is the joint's frame followed by the rest of the row's transform
        model.appendBodyToJoint(parent, row.spatial_inertia(), after)
        pending = after
    if parent == 0:
        raise RobotDescriptionError(f"{name}: the DH table has no moving joint")
    model.addFrame(pin.Frame(EE_FRAME, parent, pending, pin.FrameType.OP_FRAME))
    return model


def description_from_table(
    table: dict[str, Any], name: str, source: str, base_dir: Path | None = None
) -> RobotDescription:
    """Build a description from a TOML table (a robot file, or ``[robots.NAME]`` of a problem).

    Relative ``urdf`` paths are taken relative to ``base_dir``.
    """
    where = f"{source}: robot '{name}'"
    known = {"name", "description", "convention", "rows", "home", "urdf", "urdf_xml", "ee_frame", "limits"}
    unknown = set(table) - known
    if unknown:
        raise RobotDescriptionError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    home = table.get("home")
    if home is not None:
        if not isinstance(home, list) or not all(_finite_number(v) for v in home):
            raise RobotDescriptionError(
                f"{where}: field 'home' must be a list of finite joint values (rad or m), one per joint, got {home!r}"
            )
        home = tuple(float(v) for v in home)
    torque = _torque_limits(table, where)
    if "urdf" in table or "urdf_xml" in table:
        return _urdf_description(table, name, source, base_dir, home, torque)
    convention = table.get("convention")
    if convention not in CONVENTIONS:
        raise RobotDescriptionError(
            f"{where}: field 'convention' must be one of {list(CONVENTIONS)}, got {convention!r}"
        )
    raw_rows = table.get("rows")
    if not isinstance(raw_rows, list) or not raw_rows:
        raise RobotDescriptionError(f"{where}: field 'rows' must be a non-empty list of DH rows")
    rows = [_dh_row(raw, f"{where}: rows[{k}]") for k, raw in enumerate(raw_rows, start=1)]
    n_joints = sum(r.joint != "fixed" for r in rows)
    description = RobotDescription(
        name=name,
        convention=convention,
        rows=tuple(rows),
        home=home,
        description=str(table.get("description", "")),
        source=source,
        torque=torque,
        limits=_limits_from_table(table.get("limits"), where, n_joints),
    )
    if home is not None and len(home) != n_joints:
        raise RobotDescriptionError(f"{where}: field 'home' has {len(home)} values but the arm has {n_joints} joints")
    if torque is not None and len(torque) != n_joints:
        raise RobotDescriptionError(
            f"{where}: field 'limits.torque' has {len(torque)} values but the arm has {n_joints} joints"
        )
    return description


def _urdf_description(
    table: dict[str, Any],
    name: str,
    source: str,
    base_dir: Path | None,
    home: tuple[float, ...] | None,
    torque: tuple[float, ...] | None,
) -> RobotDescription:
    """The description of a URDF robot (``urdf``, a file relative to ``base_dir``, or
    ``urdf_xml``, the text), checked as text and read by pinocchio (with at least one joint)."""
    where = f"{source}: robot '{name}'"
    if "ee_frame" not in table:
        raise RobotDescriptionError(f"{where}: a URDF robot needs 'ee_frame', the end-effector frame")
    if "urdf_xml" in table:
        xml = str(table["urdf_xml"])
        what = "field 'urdf_xml'"
    else:
        path = Path(table["urdf"])
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if not path.is_file():
            raise RobotDescriptionError(f"{where}: URDF file {str(path)!r} does not exist")
        what = f"field 'urdf' = {str(path)!r}"
        try:
            xml = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RobotDescriptionError(f"{where}: {what}: cannot be read as a URDF text file ({exc})") from None
    check_urdf_text(xml, f"{where}: {what}")
    description = RobotDescription(
        name=name,
        urdf_xml=xml,
        ee_frame=str(table["ee_frame"]),
        home=home,
        description=str(table.get("description", "")),
        source=source,
        torque=torque,
        limits=_limits_from_table(table.get("limits"), where, None),
    )
    description.build_model()  # pinocchio reads it, and it has a joint: refused here, named, if not
    return description


def _dh_row(raw: Any, where: str) -> DHRow:
    """One DH row (``a`` m, ``alpha`` rad, ``d`` m, ``theta`` rad, the joint type, and the
    optional inertial ``mass``, ``com``, ``inertia``) from its table; ``where`` names it."""
    if not isinstance(raw, dict):
        raise RobotDescriptionError(f"{where} must be a table with a, alpha, d, theta, joint")
    extra = set(raw) - {"a", "alpha", "d", "theta", "joint", "mass", "com", "inertia"}
    if extra:
        raise RobotDescriptionError(f"{where} has unknown key(s) {sorted(extra)}")
    joint = raw.get("joint", "revolute")
    if joint not in JOINT_TYPES:
        raise RobotDescriptionError(f"{where}.joint must be one of {list(JOINT_TYPES)}, got {joint!r}")
    bad = [key for key in ("a", "alpha", "d", "theta") if key in raw and not _finite_number(raw[key])]
    if bad:
        raise RobotDescriptionError(f"{where}.{bad[0]} must be a finite number (m or rad), got {raw[bad[0]]!r}")
    try:
        return DHRow(
            a=float(raw.get("a", 0.0)),
            alpha=float(raw.get("alpha", 0.0)),
            d=float(raw.get("d", 0.0)),
            theta=float(raw.get("theta", 0.0)),
            joint=joint,
            **_row_inertial(raw, where),
        )
    except (TypeError, ValueError) as exc:
        raise RobotDescriptionError(f"{where} has a non-numeric value ({exc})") from None


def _finite_number(value: Any) -> bool:
    """A TOML number that is neither a boolean nor NaN nor infinite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def _row_inertial(raw: dict[str, Any], where: str) -> dict[str, Any]:
    """The ``mass``, ``com`` and ``inertia`` of a DH row, checked (a mass needs a positive-definite
    rotational inertia, which the MuJoCo plant requires of every moving body)."""
    if "mass" not in raw:
        if "com" in raw or "inertia" in raw:
            raise RobotDescriptionError(f"{where}: 'com' and 'inertia' need the link's 'mass' (kg)")
        return {}
    mass = float(raw["mass"])
    com = tuple(float(v) for v in raw.get("com", (0.0, 0.0, 0.0)))
    inertia = tuple(float(v) for v in raw.get("inertia", ()))
    if not math.isfinite(mass) or mass < 0 or len(com) != 3 or len(inertia) != 6:
        raise RobotDescriptionError(
            f"{where}: 'mass' must be a non-negative number (kg), 'com' 3 numbers (m) and 'inertia' "
            "6 numbers [ixx, iyy, izz, ixy, ixz, iyz] (kg m^2)"
        )
    ixx, iyy, izz, ixy, ixz, iyz = inertia
    matrix = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    if mass > 0 and not np.all(np.linalg.eigvalsh(matrix) > 0):
        raise RobotDescriptionError(f"{where}: 'inertia' {list(inertia)} is not positive definite")
    return {"mass": mass, "com": com, "inertia": inertia}


def _torque_limits(table: dict[str, Any], where: str) -> tuple[float, ...] | None:
    """``[limits] torque`` (N m per joint, positive), or None."""
    limits = table.get("limits", {})
    if not isinstance(limits, dict):
        raise RobotDescriptionError(f"{where}: 'limits' must be a table")
    if "torque" not in limits:
        return None
    torque = limits["torque"]
    if not isinstance(torque, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in torque
    ):
        raise RobotDescriptionError(f"{where}: 'limits.torque' must be a list of positive numbers (N m), one per joint")
    return tuple(float(v) for v in torque)


def check_urdf_text(xml_text: str, where: str) -> None:
    """Refuse, naming ``where``, a URDF text that is not well-formed XML with a ``<robot>`` root,
    or that declares entities (``<!ENTITY ...>`` in a DOCTYPE: the billion-laughs expansion and
    external entities that read other files; a URDF needs none). It is read with expat, whose
    handler stops at the first declaration, so that no entity is ever expanded; pinocchio's own
    parser (urdfdom, on TinyXML2) does not expand them either, and is shown only a checked text."""

    def refuse(name, *_args) -> None:
        raise RobotDescriptionError(
            f"{where}: declares the XML entity {name!r} (a DOCTYPE with <!ENTITY>); a URDF needs no "
            "entities and qpbench expands none: remove the DOCTYPE"
        )

    root: list[str] = []
    parser = xml.parsers.expat.ParserCreate()
    parser.EntityDeclHandler = refuse
    parser.StartElementHandler = lambda name, attributes: root.append(name) if not root else None
    try:
        parser.Parse(xml_text, True)
    except xml.parsers.expat.ExpatError as exc:
        raise RobotDescriptionError(f"{where}: is not a URDF: not well-formed XML ({exc})") from None
    if root != ["robot"]:
        found = f"<{root[0]}>" if root else "no element"
        raise RobotDescriptionError(f"{where}: is not a URDF: its root element is {found}, not <robot>")


def builtin_robot_names() -> list[str]:
    """Names of the robot descriptions shipped with qpbench."""
    files = importlib.resources.files("qpbench.robots")
    return sorted(p.name[: -len(".toml")] for p in files.iterdir() if p.name.endswith(".toml"))


def load_builtin_robot(name: str) -> RobotDescription:
    """Load a shipped robot description by name (see :func:`builtin_robot_names`)."""
    if name not in builtin_robot_names():
        raise RobotDescriptionError(
            f"unknown robot {name!r}; built-in robots are {builtin_robot_names()}, or define one "
            f"under [robots.{name}] in the problem file"
        )
    return _builtin_robot(name)


@functools.cache
def _builtin_robot(name: str) -> RobotDescription:
    """A shipped robot's description, read and validated once per process (the package's own
    data, which a run does not change; the description is frozen; a sweep's planning validates
    one problem per cell)."""
    resource = importlib.resources.files("qpbench.robots") / f"{name}.toml"
    table = tomllib.loads(resource.read_text(encoding="utf-8"))
    table.pop("name", None)
    return description_from_table(table, name, f"built-in robot {name}.toml")
