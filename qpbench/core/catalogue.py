"""What is installed, read without importing it: the built-in problem and solver-configuration
files (package resources) and the registered backends (entry-point metadata).

``qpbench --help`` and ``qpbench list`` read these, so this module imports only the standard
library: listing a backend does not import its module (nor numpy, numba, pinocchio, ...).
"""

from __future__ import annotations

import difflib
import importlib.resources
import re
import sys
import tomllib
from importlib.metadata import EntryPoint, PackageNotFoundError, entry_points, files
from pathlib import Path

#: The entry-point group under which backends register (qpbench's own in its ``pyproject.toml``).
ENTRY_POINT_GROUP = "qpbench.backends"

#: The ways ``qpbench run`` compares solvers (``--mode``): each driving its own closed loop, all
#: fed the same open-loop sequence, or both.
MODES = ("closed-loop", "open-loop", "both")


def _toml_names(package: str) -> list[str]:
    files = importlib.resources.files(package)
    return sorted(p.name[: -len(".toml")] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_problem_names() -> list[str]:
    """Names of the problem files shipped with qpbench (``qpbench.problems``)."""
    return _toml_names("qpbench.problems")


def shipped_configs() -> list[str]:
    """Names of the solver configuration files shipped with qpbench (``qpbench.solvers``)."""
    return _toml_names("qpbench.solvers")


def _description(package: str, name: str) -> str:
    """The ``description`` field of the shipped file ``name``.toml of ``package`` (read, not
    validated: :func:`qpbench.spec.problem.load_problem` validates a problem)."""
    text = (importlib.resources.files(package) / f"{name}.toml").read_text()
    try:
        value = tomllib.loads(text).get("description", "")
    except tomllib.TOMLDecodeError as exc:
        return f"(not valid TOML: {exc})"
    return value if isinstance(value, str) else repr(value)


def problem_description(name: str) -> str:
    """The description of the built-in problem ``name``."""
    return _description("qpbench.problems", name)


def config_description(name: str) -> str:
    """The description of the shipped solver configuration ``name``."""
    return _description("qpbench.solvers", name)


def backend_entry_points() -> list[EntryPoint]:
    """The registered backends' entry points, sorted by name."""
    return sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)


def available_backends() -> dict[str, str]:
    """Map of backend name to the ``module:object`` that provides it, from the entry points."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def missing_module(entry: EntryPoint) -> str | None:
    """Why the module of ``entry`` cannot be imported when it cannot be found, else None,
    found without importing it or its packages: each dotted part of the module name is looked
    up by the import system's finders (``sys.meta_path``) on the search path of its parent, as
    ``import`` does before it runs a module, and a part already imported is taken as found. A
    module that is found may still fail when it is imported (``qpbench list --load`` and
    :func:`qpbench.backends.backend_class` report that)."""
    parts = entry.module.split(".")
    path = None
    for k in range(len(parts)):
        name = ".".join(parts[: k + 1])
        module = sys.modules.get(name)
        if module is not None:
            path = getattr(module, "__path__", None)
            continue
        spec = _find_spec(name, path)
        if spec is None:
            return f"no module named {name!r}"
        path = spec.submodule_search_locations
        if path is None and k < len(parts) - 1:
            return f"{name!r} is not a package, so {entry.module!r} cannot be imported"
    return None


def _find_spec(name: str, path):
    """The module spec the first finder of ``sys.meta_path`` gives ``name`` on ``path``, or None."""
    for finder in sys.meta_path:
        find = getattr(finder, "find_spec", None)
        spec = find(name, path) if find is not None else None
        if spec is not None:
            return spec
    return None


#: The keys a problem file's sections take, as :mod:`qpbench.spec.problem` validates them
#: (``SECTIONS``, the ``[limits]``, ``[realtime]``, ``[collision]`` and ``[simulation.mujoco]`` keys
#: of their spec modules), copied here so that ``--set`` is checked before numpy is imported (a
#: test holds the copy equal to the spec's). ``robots`` takes robot tables of any name.
PROBLEM_SECTIONS: dict[str, frozenset[str]] = {
    "time": frozenset({"duration", "period"}),
    "path": frozenset({"kind", "point", "centre", "scale", "speed", "radius", "omega", "phase", "terms"}),
    "arms": frozenset({"count", "robot", "layout", "spacing", "base_rpy", "offset", "bases", "h"}),
    "initial": frozenset({"mode", "q", "spread", "q_desired"}),
    "topology": frozenset({"graph", "edges", "adjacency", "pinned", "radius"}),
    "gains": frozenset({"gamma", "varrho", "vs", "rho", "mu", "omega", "jdf_rho", "jdf_mu"}),
    "simulation": frozenset(
        {"integrator", "divergence_error", "divergence_velocity", "matrix_format", "plant", "mujoco"}
    ),
    "metrics": frozenset({"transient", "warmup_steps", "success_error"}),
    "noise": frozenset({"channel", "kind", "amplitude", "seed"}),
    "communication": frozenset({"delay", "loss", "quantisation", "rounds", "seed"}),
    "limits": frozenset(
        {
            "apply",
            "task",
            "weight",
            "position_stiffness",
            "position_damping",
            "velocity_gain",
            "overrides",
            "torque",
            "torque_scale",
        }
    ),
    "realtime": frozenset(
        {
            "latency",
            "delay_steps",
            "speed",
            "count_build",
            "deadline",
            "on_miss",
            "iterations",
            "trigger",
            "threshold",
            "clock",
            "trace",
            "profile",
            "compensate",
        }
    ),
    "collision": frozenset({"margin", "radius", "links", "stiffness", "damping", "pairs", "tolerance"}),
}
#: The keys of ``[simulation.mujoco]`` (:class:`qpbench.spec.simulation.MujocoSettings`).
MUJOCO_KEYS = frozenset(
    {"integrator", "substeps", "saturation", "torque_scale", "payload", "mass_scale", "friction", "damping"}
)
#: The top-level keys of a problem file.
PROBLEM_TOP_LEVEL = frozenset({"name", "description", "seed", "robots", *PROBLEM_SECTIONS})


def did_you_mean(name: str, choices: list[str] | set[str] | frozenset[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices`` to ``name`` (difflib's
    ``get_close_matches``: a similarity ratio of at least 0.6), or ``""`` when none is close."""
    close = difflib.get_close_matches(name, sorted(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def problem_name_error(name: str) -> str | None:
    """Why ``name`` names no problem (not a file, not a built-in name), with a close match; None
    when it is a built-in name or could be a file (a ``.toml`` path, or a path that exists: the
    problem loader says what is wrong with a file)."""
    if name in builtin_problem_names() or name.endswith(".toml") or Path(name).exists():
        return None
    return (
        f"unknown problem {name!r}{did_you_mean(name, builtin_problem_names())} (built-in problems: "
        f"{', '.join(builtin_problem_names())}; or give a problem file, .toml)"
    )


def override_key_error(item: str) -> str | None:
    """Why the ``--set`` item ``item`` (``key=value``) names no field of a problem file, with a close
    match among the dotted keys; None when its key is known (or lies inside a table whose keys
    are free: ``robots.NAME...``, ``path.terms``, ``limits.overrides``) or the item has no ``=``
    (the problem loader says so)."""
    key, sep, _ = item.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        return None
    dotted = sorted({*PROBLEM_TOP_LEVEL, *(f"{s}.{k}" for s, keys in PROBLEM_SECTIONS.items() for k in keys)})
    dotted += [f"simulation.mujoco.{k}" for k in sorted(MUJOCO_KEYS)]
    head = parts[0]
    if head not in PROBLEM_TOP_LEVEL:
        where = "a top-level key"
    elif head in ("robots", "name", "description", "seed") or len(parts) == 1:
        return None if head == "robots" or len(parts) == 1 else f"--set {key.strip()}: {head!r} is not a table"
    elif parts[1] not in PROBLEM_SECTIONS[head]:
        where = f"a key of [{head}]"
    elif parts[:2] == ["simulation", "mujoco"] and len(parts) > 2 and parts[2] not in MUJOCO_KEYS:
        where = "a key of [simulation.mujoco]"
    else:
        return None
    key = key.strip()
    wrong = parts[0] if where.startswith("a top") else key.rpartition(".")[2]
    return f"--set {key}: {wrong!r} is not {where}{did_you_mean(key, dotted)}"


#: ``package.module:Name``: dotted Python identifiers, then the object's name.
_MODULE_SPEC = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)+:[A-Za-z_]\w*$")


def is_code(name: str) -> bool:
    """Whether ``name`` names code rather than a registered backend: ``something.py:Name`` (a
    file) or ``package.module:Name`` (a dotted module; a registered family's ``family:member``
    has no dot before its colon). Such a name is loaded by :mod:`qpbench.backends.plugins`, from
    the command line only."""
    head, sep, tail = name.rpartition(":")
    if not sep or not tail:
        return False
    return head.endswith(".py") or "/" in head or "\\" in head or bool(_MODULE_SPEC.match(name))


#: The module each qpsolvers solver interface imports, where it is not the solver's own name
#: (read from qpsolvers 4.x's ``solvers/<name>_.py``).
QPSOLVERS_MODULES = {
    "copt": "coptpy",
    "gurobi": "gurobipy",
    "highs": "highspy",
    "hpipm": "hpipm_python",
    "jaxopt_osqp": "jaxopt",
    "proxqp": "proxsuite",
    "qpoases": "qpoases",
    "qpswift": "qpSWIFT",
    "sip": "sip",
}


def qpsolvers_members() -> list[str]:
    """The qpsolvers solvers installed here, without importing qpsolvers or any solver: the
    interfaces qpsolvers' distribution ships (its files ``qpsolvers/solvers/<name>_.py``, from
    the package metadata) whose solver module can be found (:func:`_find_spec`, no import).
    Empty when qpsolvers is not installed."""
    try:
        shipped = files("qpsolvers") or []
    except PackageNotFoundError:
        return []
    members = []
    for f in shipped:
        parts = Path(str(f)).parts
        if len(parts) == 3 and parts[:2] == ("qpsolvers", "solvers") and parts[2].endswith("_.py"):
            member = parts[2][: -len("_.py")]
            module = QPSOLVERS_MODULES.get(member, member)
            if module in sys.modules or _find_spec(module, None) is not None:
                members.append(member)
    return sorted(members)


def solver_name_error(spec: str) -> str | None:
    """Why ``--solvers`` ``spec`` names something unknown, with a close match; None when it is a
    configuration (a shipped name, a ``.toml`` or an existing file) or each comma-separated name
    is a registered backend, a member ``qpsolvers:<member>`` qpsolvers has installed, a family's
    ``family:member`` (the family checks its member) or code (``file.py:Name``, checked when
    loaded). Read from metadata alone: nothing is imported."""
    if spec in shipped_configs() or spec.endswith(".toml") or Path(spec).is_file():
        return None
    backends = available_backends()
    members = qpsolvers_members()
    form = (
        f"or any solver qpsolvers has installed, as qpsolvers:<member> (installed: {', '.join(members)})"
        if "qpsolvers" in backends
        else ""
    )
    for name in (n.strip() for n in spec.split(",")):
        if not name or name in backends or is_code(name):
            continue
        family, sep, member = name.partition(":")
        if sep and family == "qpsolvers" and "qpsolvers" in backends:
            if member in members:
                continue
            hint = did_you_mean(name, [f"qpsolvers:{m}" for m in members])
            return f"unknown solver {name!r}{hint}; {form}"
        if sep and family in backends:
            continue
        choices = [*backends, *shipped_configs()] if "," not in spec else list(backends)
        hint = did_you_mean(name, choices)
        return (
            f"unknown solver {name!r}{hint}; available backends: {', '.join(sorted(backends))}"
            + (f"; {form}" if form else "")
            + ("" if "," in spec else f"; solver configurations: {', '.join(shipped_configs())}")
        )
    return None
