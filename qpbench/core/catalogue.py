"""What is installed, read without importing it: the built-in problem and solver-configuration
files (package resources) and the registered backends (entry-point metadata).

``qpbench --help`` and ``qpbench list`` read these, so this module imports only the standard
library: listing a backend does not import its module (nor numpy, numba, pinocchio, ...).
"""

from __future__ import annotations

import importlib.resources
import sys
import tomllib
from importlib.metadata import EntryPoint, entry_points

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
