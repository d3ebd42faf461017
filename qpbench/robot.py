"""Robot descriptions: a DH table (standard or modified) or a URDF, and the pinocchio model of each.

A DH row holds ``a`` (m), ``alpha`` (rad), ``d`` (m), ``theta`` (rad, a constant offset) and the
``joint`` type (``revolute``, ``prismatic`` or ``fixed``).

- Standard (distal) DH: ``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; joint ``i`` turns
  about the z axis of frame ``i-1``.
- Modified (proximal, Craig) DH: ``T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i + q_i) Tz(d_i)``;
  each row then holds ``(alpha_{i-1}, a_{i-1}, d_i, theta_i)``, as in the paper's Table II.

The end effector is the frame after the last row. Kinematic quantities are computed by pinocchio.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .errors import RobotDescriptionError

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
                for r in self.rows
            ]
        return table

    def build_model(self) -> pin.Model:
        """The arm's pinocchio model in its own base frame, with the end-effector frame
        ``qpbench_ee`` added."""
        if self.is_urdf:
            model = pin.buildModelFromXML(self.urdf_xml)
            if not model.existFrame(self.ee_frame):
                known = sorted({f.name for f in model.frames})
                raise RobotDescriptionError(
                    f"{self.source or self.name}: ee_frame {self.ee_frame!r} is not a frame of the "
                    f"URDF; frames are {known}"
                )
            parent = model.frames[model.getFrameId(self.ee_frame)]
            model.addFrame(
                pin.Frame(
                    EE_FRAME, parent.parentJoint, parent.placement, pin.FrameType.OP_FRAME
                )
            )
        else:
            model = _model_from_dh(self.name, self.convention, self.rows)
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
        ``[limits]`` table overrides them key by key."""
        model = self.build_model()
        n = model.nq
        out = {"position_lower": np.full(n, -np.inf), "position_upper": np.full(n, np.inf),
               "velocity": np.full(n, np.inf), "acceleration": np.full(n, np.inf)}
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
        return out


#: The keys of a robot's ``[limits]`` table (one list per key, one value per joint).
LIMIT_KEYS = ("position_lower", "position_upper", "velocity", "acceleration")


def _limits_from_table(raw: Any, where: str, n_joints: int | None) -> dict[str, tuple[float, ...]] | None:
    """Validate a robot's ``[limits]`` table: lists of ``n_joints`` numbers (``inf`` allowed via
    TOML's ``inf``), lower below upper, speeds and accelerations positive."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise RobotDescriptionError(f"{where}: field 'limits' must be a table with keys {list(LIMIT_KEYS)}")
    unknown = set(raw) - set(LIMIT_KEYS)
    if unknown:
        raise RobotDescriptionError(f"{where}: limits has unknown key(s) {sorted(unknown)}; known: {list(LIMIT_KEYS)}")
    out = {}
    for key, values in raw.items():
        if (not isinstance(values, list) or (n_joints is not None and len(values) != n_joints)
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) or v != v for v in values)):
            size = "one per joint" if n_joints is None else f"{n_joints}, one per joint"
            raise RobotDescriptionError(f"{where}: limits.{key} must be a list of numbers ({size})")
        if key in ("velocity", "acceleration") and any(v <= 0 for v in values):
            raise RobotDescriptionError(f"{where}: limits.{key} must be positive (a magnitude)")
        out[key] = tuple(float(v) for v in values)
    if "position_lower" in out and "position_upper" in out and any(
            lo >= hi for lo, hi in zip(out["position_lower"], out["position_upper"])):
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
            continue
        joint = pin.JointModelRZ() if row.joint == "revolute" else pin.JointModelPZ()
        parent = model.addJoint(parent, joint, pending * before, f"joint{k}")
        model.appendBodyToJoint(parent, pin.Inertia.Zero(), pin.SE3.Identity())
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
        home = tuple(float(v) for v in home)
    if "urdf" in table or "urdf_xml" in table:
        if "ee_frame" not in table:
            raise RobotDescriptionError(f"{where}: a URDF robot needs 'ee_frame', the end-effector frame")
        if "urdf_xml" in table:
            xml = str(table["urdf_xml"])
        else:
            path = Path(table["urdf"])
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            if not path.is_file():
                raise RobotDescriptionError(f"{where}: URDF file {str(path)!r} does not exist")
            xml = path.read_text()
        return RobotDescription(
            name=name,
            urdf_xml=xml,
            ee_frame=str(table["ee_frame"]),
            home=home,
            description=str(table.get("description", "")),
            source=source,
            limits=_limits_from_table(table.get("limits"), where, None),
        )
    convention = table.get("convention")
    if convention not in CONVENTIONS:
        raise RobotDescriptionError(
            f"{where}: field 'convention' must be one of {list(CONVENTIONS)}, got {convention!r}"
        )
    raw_rows = table.get("rows")
    if not isinstance(raw_rows, list) or not raw_rows:
        raise RobotDescriptionError(f"{where}: field 'rows' must be a non-empty list of DH rows")
    rows = []
    for k, raw in enumerate(raw_rows, start=1):
        if not isinstance(raw, dict):
            raise RobotDescriptionError(f"{where}: rows[{k}] must be a table with a, alpha, d, theta, joint")
        extra = set(raw) - {"a", "alpha", "d", "theta", "joint"}
        if extra:
            raise RobotDescriptionError(f"{where}: rows[{k}] has unknown key(s) {sorted(extra)}")
        joint = raw.get("joint", "revolute")
        if joint not in JOINT_TYPES:
            raise RobotDescriptionError(
                f"{where}: rows[{k}].joint must be one of {list(JOINT_TYPES)}, got {joint!r}"
            )
        try:
            rows.append(
                DHRow(
                    a=float(raw.get("a", 0.0)),
                    alpha=float(raw.get("alpha", 0.0)),
                    d=float(raw.get("d", 0.0)),
                    theta=float(raw.get("theta", 0.0)),
                    joint=joint,
                )
            )
        except (TypeError, ValueError) as exc:
            raise RobotDescriptionError(f"{where}: rows[{k}] has a non-numeric value ({exc})") from None
    n_joints = sum(r.joint != "fixed" for r in rows)
    description = RobotDescription(
        name=name,
        convention=convention,
        rows=tuple(rows),
        home=home,
        description=str(table.get("description", "")),
        source=source,
        limits=_limits_from_table(table.get("limits"), where, n_joints),
    )
    if home is not None and len(home) != n_joints:
        raise RobotDescriptionError(
            f"{where}: field 'home' has {len(home)} values but the arm has {n_joints} joints"
        )
    return description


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
    resource = importlib.resources.files("qpbench.robots") / f"{name}.toml"
    table = tomllib.loads(resource.read_text())
    table.pop("name", None)
    return description_from_table(table, name, f"built-in robot {name}.toml")
