"""Solver backends and their registry.

Backends register under the entry-point group ``qpbench.backends`` (the built-in ones too, in
qpbench's own ``pyproject.toml``); :func:`available_backends` lists them and :func:`create_backend`
builds one by name.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from qpbench.backends.base import (
    DIVERGED,
    FAILED,
    INFEASIBLE,
    ITERATION_LIMIT,
    SOLVED,
    Backend,
    Capabilities,
    Dimensions,
    RunSettings,
    Solution,
    backend_version,
    guarded_setup,
    guarded_solve,
)
from qpbench.backends.plugins import loaded_plugin
from qpbench.core.catalogue import ENTRY_POINT_GROUP, available_backends
from qpbench.core.errors import BackendCreationError, QPBenchError, UnknownBackendError

__all__ = [
    "Backend",
    "Capabilities",
    "Dimensions",
    "RunSettings",
    "Solution",
    "backend_version",
    "guarded_setup",
    "guarded_solve",
    "available_backends",
    "backend_capabilities",
    "create_backend",
    "SOLVED",
    "FAILED",
    "DIVERGED",
    "INFEASIBLE",
    "ITERATION_LIMIT",
]


def backend_class(name: str) -> type[Backend]:
    """The class registered under ``name`` (or the plugin loaded under it from the command line,
    :mod:`qpbench.backends.plugins`); raises :class:`UnknownBackendError` listing the known."""
    plugin = loaded_plugin(name)
    if plugin is not None:
        return plugin
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == name:
            try:
                return ep.load()
            except Exception as exc:  # a broken plugin is named, not a traceback
                dist = ep.dist.name if ep.dist is not None else "an unknown distribution"
                raise UnknownBackendError(
                    f"backend {name!r} (entry point {ep.name} = {ep.value!r} of the distribution {dist!r}, "
                    f"group {ENTRY_POINT_GROUP!r}) fails to import: {type(exc).__name__}: {exc}; reinstall "
                    f"or fix {dist}, or leave {name!r} out of --solvers"
                ) from None
    known = ", ".join(sorted(available_backends())) or "(none: is qpbench installed?)"
    raise UnknownBackendError(f"unknown solver {name!r}; available backends: {known}")


def backend_capabilities(name: str) -> Capabilities:
    """The capabilities of the backend registered under ``name`` (``family:member`` for a member
    of a family), known before it is created (:class:`Capabilities`)."""
    family, _, member = _family(name)
    cls = backend_class(family if member else name)
    return cls.member_capabilities(member) if member else cls.capabilities


def _family(name: str) -> tuple[str, str, str]:
    """``family:member`` split at its colon, or ``(name, "", "")`` for a plugin loaded under a
    name with a colon (``file.py:solve``)."""
    return (name, "", "") if loaded_plugin(name) is not None else name.partition(":")


def create_backend(name: str, **settings: Any) -> Backend:
    """Create the backend registered under ``name`` with the given settings: the one way a backend
    is configured. Besides its own settings, every backend takes ``label`` (the name it is
    reported under, default ``name``) and ``budget`` (its time budgets,
    :class:`qpbench.core.budget.TimeBudget` or a table of ``step`` and ``run`` in s), and a dynamic
    one ``noise`` (the noise of its dynamics, a table ``{kind, amplitude, seed}``); an unknown
    setting is an error naming the known ones. A constructor that raises anything but a qpbench
    error (a plugin's own bug) is reported as a :class:`BackendCreationError` naming the backend,
    not a traceback."""
    if not isinstance(name, str):
        raise TypeError(
            f"create_backend(): argument 'name' must be a registered backend name (a string; "
            f"qpbench.available_backends() lists them), got {type(name).__name__} {name!r:.60}"
        )
    return backend_factory(name)(**settings)


def backend_factory(name: str) -> Callable[..., Backend]:
    """What :func:`create_backend` calls with the settings: the backend's class, looked up once
    among the entry points (a scan of every installed distribution, milliseconds), wrapped with
    the same errors. A caller that creates many backends of one name (checking each entry of a
    solver file) looks the class up once with it, so that the checks cost the constructors."""
    family, _, member = _family(name)
    cls = backend_class(family if member else name)

    def create(**settings: Any) -> Backend:
        try:
            return cls(member, **settings) if member else cls(**settings)
        except QPBenchError:
            raise
        except Exception as exc:
            raise BackendCreationError(
                f"backend {name!r} ({cls.__module__}:{cls.__qualname__}) could not be created with the settings "
                f"{settings}: its constructor raised {type(exc).__name__}: {exc}"
            ) from exc

    return create
