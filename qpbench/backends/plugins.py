"""Solvers named by the code that provides them: ``path/to/file.py:Name`` or ``package.module:Name``.

A solver author need not write a package with an entry point: ``qpbench run --solvers
my_solver.py:solve`` (or ``qpbench conformance my_solver.py:solve``) loads the file, and ``Name``
is either

- a :class:`qpbench.backends.base.Backend` subclass, used as it is, or
- a qpsolvers-style function ``solve(problem, initvals=None, **settings) -> qpsolvers.Solution``,
  wrapped in a :class:`FunctionBackend` that hands it each QP as a :class:`qpsolvers.Problem`
  and reads its :class:`qpsolvers.Solution` back.

Either way the solver runs under the same guard, timing and checks as every backend
(:func:`qpbench.backends.base.guarded_solve`) and is reported under the name
``<file name>:<Name>`` (``my_solver.py:solve``; the folder is dropped: a name is never a path) or
``<package.module>:<Name>``.

Code is loaded only from the command line (:func:`load_plugin`, called by ``qpbench run
--solvers`` and ``qpbench conformance``): a solver configuration, a sweep or a problem file that
names code is refused (:func:`refuse_code`), since data files must not run code. The contract a
plugin follows is docs/plugins.md.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import qpsolvers

from qpbench.backends.base import FAILED, INFEASIBLE, SOLVED, Backend, Capabilities, Solution
from qpbench.core.catalogue import available_backends, is_code
from qpbench.core.errors import QPBenchError, UnknownBackendError
from qpbench.core.qp import QPSnapshot, csc, dense

#: The plugins loaded in this process, by the name they are reported under.
_LOADED: dict[str, type[Backend]] = {}


class PluginError(QPBenchError):
    """A plugin named by its code cannot be loaded, or is named where code is not accepted."""


def refuse_code(name: str, where: str) -> None:
    """Raise a :class:`PluginError` when ``name`` (read from ``where``, a file) names code."""
    if is_code(name):
        raise PluginError(
            f"{where}: {name!r} names code (a Python file or module); code is loaded only from the command "
            f"line (qpbench run --solvers {name}), never from a solver, sweep or problem file, which are data: "
            "register the solver as an entry point of the group 'qpbench.backends' to name it in a file"
        )


def loaded_plugin(name: str) -> type[Backend] | None:
    """The backend class of the plugin loaded under ``name`` in this process, or None."""
    return _LOADED.get(name)


def load_plugin(spec: str) -> str:
    """Load the code ``spec`` names (``path/to/file.py:Name`` or ``package.module:Name``) and
    return the name it is reported under (``file.py:Name`` or ``package.module:Name``). Called
    for the command line's ``--solvers`` only. Loading the same spec twice returns the same name;
    two files of the same name in different folders are refused (their results would share a
    name)."""
    head, _, attr = spec.rpartition(":")
    if head.endswith(".py") or "/" in head or "\\" in head:
        path = Path(head)
        if not path.is_file():
            raise PluginError(f"--solvers {spec}: {head}: no such Python file")
        name, module = f"{path.name}:{attr}", _file_module(path, spec)
        source = f"file {path.name} sha256:{hashlib.sha256(path.read_bytes()).hexdigest()[:12]}"
    else:
        name = spec
        try:
            module = importlib.import_module(head)
        except Exception as exc:  # the plugin's own code, or a missing module
            raise PluginError(
                f"--solvers {spec}: module {head!r} fails to import: {type(exc).__name__}: {exc}"
            ) from None
        source = f"module {head} {getattr(module, '__version__', '')}".rstrip()
    if name.partition(":")[0] in available_backends():
        raise PluginError(f"--solvers {spec}: {name!r} would read as a member of the registered backend family")
    target = getattr(module, attr, None)
    if target is None:
        raise PluginError(f"--solvers {spec}: {head} defines no {attr!r}")
    cls = _backend_of(target, name, source, spec)
    known = _LOADED.get(name)
    if known is not None and getattr(known, "source", None) != getattr(cls, "source", None):
        raise PluginError(f"--solvers {spec}: another plugin is already loaded as {name!r}; rename one of the files")
    _LOADED.setdefault(name, cls)
    return name


def _file_module(path: Path, spec: str):
    """The module of the Python file ``path``, executed once under a name of its own
    (``qpbench_plugin_<sha256 of its absolute path>``) so that two files of one name do not clash."""
    key = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
    module_name = f"qpbench_plugin_{key}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    loader_spec = importlib.util.spec_from_file_location(module_name, path)
    if loader_spec is None or loader_spec.loader is None:
        raise PluginError(f"--solvers {spec}: {path} cannot be loaded as a Python module")
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[module_name] = module
    try:
        loader_spec.loader.exec_module(module)
    except Exception as exc:  # the plugin's own code
        del sys.modules[module_name]
        raise PluginError(f"--solvers {spec}: {path.name} fails to load: {type(exc).__name__}: {exc}") from None
    return module


def _backend_of(target: Any, name: str, source: str, spec: str) -> type[Backend]:
    """The backend class for ``target``: a Backend subclass itself, or a function wrapped."""
    if isinstance(target, type) and issubclass(target, Backend):
        return target
    if isinstance(target, type) or not callable(target):
        raise PluginError(
            f"--solvers {spec}: {name.rpartition(':')[2]!r} is a {type(target).__name__}, neither a "
            "qpbench.backends.Backend subclass nor a function solve(problem, initvals=None, **settings)"
        )
    try:
        parameters = inspect.signature(target).parameters
    except (TypeError, ValueError):
        parameters = {}
    warm = "initvals" in parameters and getattr(target, "warm_start", True) is not False
    options = None if any(p.kind is p.VAR_KEYWORD for p in parameters.values()) else set(parameters) - {"initvals"}
    if options is not None:
        options -= {next(iter(parameters), "")}  # the problem
    attributes = {
        "name": name,
        "function": staticmethod(target),
        "source": source,
        "options": None if options is None else frozenset(options),
        "sparse": bool(getattr(target, "sparse", False)),
        "capabilities": Capabilities(inequalities=True, warm_start=warm),
        "DEFAULTS": {"warm_start": True} if warm else {},
        "__module__": __name__,
    }
    return type(f"FunctionBackend[{name}]", (FunctionBackend,), attributes)


class FunctionBackend(Backend):
    """A qpsolvers-style function as a backend (made by :func:`load_plugin`).

    Each step, :meth:`prepare` converts the snapshot to a :class:`qpsolvers.Problem` (dense NumPy
    arrays, or CSC matrices when the function has the attribute ``sparse = True``), timed as the
    conversion; :meth:`solve` calls ``function(problem, initvals=x_prev, **settings)`` and nothing
    else, timed as the solve. ``initvals`` is the previous step's primal when ``warm_start`` is
    true (the default, when the function takes ``initvals`` and has no attribute
    ``warm_start = False``; the open loop then also runs it cold, else once).
    The returned :class:`qpsolvers.Solution` becomes a qpbench :class:`Solution`: ``found`` true
    is ``solved``; false is ``infeasible`` when ``extras["status"] == "infeasible"`` (the solver
    certified it) and ``failed`` otherwise; the duals ``y``, ``z``, ``z_box`` keep qpsolvers'
    signs (:class:`qpbench.backends.base.Solution`), and ``extras["iter"]`` (or
    ``extras["iterations"]``) is the iteration count.
    """

    function: ClassVar[Callable[..., Any]]
    source: ClassVar[str] = ""
    options: ClassVar[frozenset[str] | None] = None  # None: any keyword (**settings)
    sparse: ClassVar[bool] = False

    def __init__(self, **settings: Any) -> None:
        own = {k: v for k, v in settings.items() if k == "warm_start" and "warm_start" in self.DEFAULTS}
        passed = {k: v for k, v in settings.items() if k not in own}
        if self.options is not None:
            unknown = sorted(set(passed) - self.options)
            if unknown:
                raise UnknownBackendError(
                    f"backend {self.name!r}: unknown setting(s) {unknown}; its function takes "
                    f"{sorted(self.options | set(self.DEFAULTS)) or 'none'}"
                )
        super().__init__(**own)
        self._options = passed
        self.settings.update(passed)
        self._previous: np.ndarray | None = None

    def setup(self, dims, qp=None) -> None:
        super().setup(dims, qp)
        self._previous = None

    def version(self) -> str:
        """The plugin's source: the file's name and the first 12 hex digits of its SHA-256, or the
        module's name and ``__version__``."""
        return f"{self.name} ({self.source})"

    def prepare(self, qp: QPSnapshot) -> qpsolvers.Problem:
        """The snapshot as a :class:`qpsolvers.Problem` of private, writable copies."""
        matrix = (lambda M: None if M is None else csc(M).copy()) if self.sparse else _dense
        return qpsolvers.Problem(
            matrix(qp.P),
            _vector(qp.q),
            matrix(qp.G),
            _vector(qp.h),
            matrix(qp.A),
            _vector(qp.b),
            _vector(qp.lb),
            _vector(qp.ub),
        )

    def solve(self, qp: QPSnapshot, prepared: qpsolvers.Problem | None = None) -> Solution:
        problem = prepared if prepared is not None else self.prepare(qp)
        if "warm_start" in self.DEFAULTS:
            initvals = self._previous if self.settings["warm_start"] else None
            result = self.function(problem, initvals=initvals, **self._options)
        else:
            result = self.function(problem, **self._options)
        solution = from_qpsolvers(result, qp)
        if solution.status == SOLVED:
            self._previous = solution.x
        return solution


def from_qpsolvers(result: Any, qp: QPSnapshot) -> Solution:
    """A :class:`qpsolvers.Solution` as a qpbench :class:`Solution` (see :class:`FunctionBackend`);
    anything else is a ``failed`` step saying what came back. The vectors are checked afterwards
    by :func:`qpbench.backends.base.checked_solution`."""
    if not isinstance(result, qpsolvers.Solution):
        return Solution(
            None, FAILED, reason=f"the function returned a {type(result).__name__}, not a qpsolvers.Solution"
        )
    extras = result.extras if isinstance(result.extras, dict) else {}
    iterations = extras.get("iter", extras.get("iterations"))
    iterations = (
        int(iterations) if isinstance(iterations, (int, np.integer)) and not isinstance(iterations, bool) else None
    )
    if result.found is not True or result.x is None:
        if result.found is None:
            return Solution(
                None, FAILED, iterations=iterations, reason="the solution's found is None (set it true or false)"
            )
        infeasible = extras.get("status") == INFEASIBLE
        return Solution(
            None,
            INFEASIBLE if infeasible else FAILED,
            iterations=iterations,
            reason=str(
                extras.get("reason", "the solver certified the QP infeasible" if infeasible else "found is false")
            ),
        )
    solution = Solution(result.x, SOLVED, iterations=iterations)
    solution.y_eq = _dual(result.y, qp.A)
    solution.y_ineq = _dual(result.z, qp.G)
    solution.y_box = _dual(result.z_box, qp.lb if qp.lb is not None else qp.ub)
    return solution


def _dense(M):
    return None if M is None else dense(M, copy=True)


def _vector(v):
    return None if v is None else np.array(v, dtype=float)


def _dual(y, constraint) -> np.ndarray | None:
    """A dual as a float vector, or None when its constraint is absent or the dual is empty."""
    if constraint is None or y is None:
        return None
    y = np.asarray(y, dtype=float).ravel()
    return y if y.size else None
