"""Solver configuration files: which backends a run compares, under which labels and settings.

A file is a TOML list of ``[[solver]]`` tables::

    description = "..."

    [[solver]]
    backend = "osqp"              # a registered backend name (qpbench list)
    label = "osqp-cold"           # optional; defaults to the backend name; unique in the file
    settings = { warm_start = false, eps_abs = 1e-9 }

    applies = "limits"            # optional: run it only on problems with a [limits] section
                                  # ("limits") or only on those without ("no-limits")
    cold = false                  # optional: the open loop replays a warm-starting solver warm
                                  # only (default true: warm and cold); also a top-level key,
                                  # for every table of the file (quick.toml: false)

    [solver.problems.point-to-point]   # optional per-problem settings, merged over `settings`
    alpha = 25.0

Validated on load: an unknown key, an unknown backend or an unknown setting is an error that
names the file and lists what is known. ``qpbench run --solvers`` takes a file path, the name of a
shipped file (``quick``, the default of ``qpbench run``; ``default``, ``high-accuracy``,
``low-accuracy``, ``paper``, ...; :func:`qpbench.core.catalogue.shipped_configs`) or a
comma-separated list of backend names.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qpbench.backends import (
    Backend,
    Capabilities,
    available_backends,
    backend_capabilities,
    backend_factory,
    create_backend,
)
from qpbench.backends.plugins import is_code, load_plugin, refuse_code
from qpbench.core.catalogue import shipped_configs
from qpbench.core.errors import QPBenchError, UnknownBackendError
from qpbench.core.noise import make_noise
from qpbench.core.textfile import NotUTF8Error, read_utf8
from qpbench.spec.problem import Problem


class SolverConfigError(QPBenchError):
    """A solver configuration file is malformed."""


@dataclass(frozen=True)
class SolverEntry:
    """One solver of a configuration: the label it is reported under, its backend and settings."""

    label: str
    backend: str
    settings: dict[str, Any] = field(default_factory=dict)
    #: whether the open loop replays it cold too when it warm starts (its ``warm_start`` setting
    #: off): the configuration file's ``cold`` key (per solver table, or for the whole file)
    cold: bool = True

    @property
    def capabilities(self) -> Capabilities:
        """The capabilities of its backend, known before it is created."""
        return backend_capabilities(self.backend)

    def create(
        self, *, overrides: dict[str, Any] | None = None, factory: Callable[..., Backend] | None = None, **run: Any
    ) -> Backend:
        """A fresh backend with these settings, reporting under :attr:`label`, created once through
        :func:`qpbench.backends.create_backend` with the run settings ``run`` the harness gives
        (``budget``, and ``noise`` for a dynamic backend under dynamics noise). The entry's own
        ``budget`` setting, if any, is kept over the run's; a ``noise`` given both by the entry and
        by the run must be the same noise. ``overrides`` take precedence over the entry's own
        settings: the real-time loop's per-step iteration budget
        (:func:`qpbench.engine.realtime.budget_settings`) caps a configuration's ``max_iter``.
        ``factory``: :func:`qpbench.backends.backend_factory` of :attr:`backend`, when the caller
        has looked its class up once for many entries."""
        if "label" in self.settings:
            raise SolverConfigError(
                f"solver {self.label!r}: 'label' is not a setting; give it as the solver table's label field"
            )
        if (
            "noise" in run
            and "noise" in self.settings
            and make_noise(run["noise"]) != make_noise(self.settings["noise"])
        ):
            raise SolverConfigError(
                f"solver {self.label!r}: its setting noise = {self.settings['noise']!r} and the run's noise on the "
                f"dynamics channel {run['noise']!r} differ; give the dynamics noise in one place"
            )
        settings = {**run, **self.settings, **(overrides or {}), "label": self.label}
        return create_backend(self.backend, **settings) if factory is None else factory(**settings)


def _read(name_or_path: str) -> tuple[str, dict[str, Any]]:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise SolverConfigError(f"{path}: no such solver configuration file")
        try:
            source, text = str(path), read_utf8(path)
        except NotUTF8Error as exc:
            raise SolverConfigError(str(exc)) from None
    else:
        resource = importlib.resources.files("qpbench.solvers") / f"{name_or_path}.toml"
        source, text = f"solver configuration {name_or_path}.toml", resource.read_text()
    try:
        return source, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SolverConfigError(f"{source}: is not valid TOML: {exc}") from None


#: The values of a solver table's ``applies`` field: problems with a ``[limits]`` section (bounds or
#: inequalities in their QPs) or problems without.
APPLIES = ("limits", "no-limits")

#: Suffixes the open loop gives the warm- and cold-started runs of a solver.
_MODE_SUFFIXES = (" (warm)", " (cold)")


def _file_stem(label: str) -> str:
    """The name a label's figure files get (as ``qpbench.report`` writes them), folded to lower
    case (case-insensitive file systems)."""
    return label.replace(":", "-").replace(" ", "_").replace("(", "").replace(")", "").lower()


def _check_label(label: str, stems: dict[str, str], where: str) -> None:
    """A label must name one solver in every table and figure file: no path separator, no
    open-loop suffix, no figure file name shared with another label (``stems``: the figure file
    stem of each label so far, so the check is one look-up, linear in the file)."""
    if any(c in label for c in "/\\") or any(ord(c) < 32 for c in label):
        raise SolverConfigError(
            f"{where}: field 'label' {label!r} has a path separator or control character; labels name figure files"
        )
    if label.endswith(_MODE_SUFFIXES):
        raise SolverConfigError(
            f"{where}: field 'label' {label!r} ends like the open loop's warm/cold runs; choose another label"
        )
    other = stems.get(_file_stem(label))
    if other is not None:
        raise SolverConfigError(
            f"{where}: label {label!r} and label {other!r} would write the same figure "
            f"files ({_file_stem(label)}); give them labels that differ in more than "
            "case, ':', ' ' or parentheses"
        )


def _problem_name(problem) -> str | None:
    """The name of ``problem``: a name, a :class:`qpbench.spec.problem.Problem` or None."""
    return problem if problem is None or isinstance(problem, str) else problem.name


def load_solver_config(name_or_path: str, problem: str | Problem | None = None) -> list[SolverEntry]:
    """The entries of a configuration file, with ``problem``'s per-problem settings applied.

    ``problem`` is a problem name (its per-problem settings) or a loaded
    :class:`qpbench.spec.problem.Problem`, which also keeps only the entries that apply to it
    (their ``applies`` field: ``"limits"`` for a problem with a ``[limits]`` section,
    ``"no-limits"`` for one without); with a name or None every entry is kept. Every entry is
    checked by creating its backend once (its class looked up once per file), so unknown settings fail here.
    """
    name = _problem_name(problem)
    limited = None if problem is None or isinstance(problem, str) else problem.limits is not None
    source, raw = _read(name_or_path)
    unknown = set(raw) - {"description", "solver", "cold"}
    if unknown:
        raise SolverConfigError(
            f"{source}: unknown key(s) {sorted(unknown)}; a file has description, cold and [[solver]]"
        )
    cold_default = raw.get("cold", True)
    if not isinstance(cold_default, bool):
        raise SolverConfigError(f"{source}: field 'cold' must be true or false, got {cold_default!r}")
    tables = raw.get("solver")
    if not isinstance(tables, list) or not tables:
        raise SolverConfigError(f"{source}: needs at least one [[solver]] table")
    entries, labels, stems, factories = [], set(), {}, {}
    known_backends = available_backends()
    for k, table in enumerate(tables, start=1):
        where = f"{source}: solver[{k}]"
        if not isinstance(table, dict):
            raise SolverConfigError(f"{where}: must be a table")
        extra = set(table) - {"backend", "label", "settings", "problems", "applies", "cold"}
        if extra:
            raise SolverConfigError(
                f"{where}: unknown key(s) {sorted(extra)}; known: backend, label, settings, problems, applies, cold"
            )
        cold = table.get("cold", cold_default)
        if not isinstance(cold, bool):
            raise SolverConfigError(f"{where}: field 'cold' must be true or false, got {cold!r}")
        applies = table.get("applies")
        if applies is not None and applies not in APPLIES:
            raise SolverConfigError(f"{where}: field 'applies' must be one of {list(APPLIES)}, got {applies!r}")
        backend = table.get("backend")
        if isinstance(backend, str):
            refuse_code(backend, f"{where}: field 'backend'")
        if not isinstance(backend, str) or backend.partition(":")[0] not in known_backends:
            raise SolverConfigError(
                f"{where}: field 'backend': unknown backend {backend!r}; available: {sorted(known_backends)}"
            )
        if not isinstance(table.get("settings", {}), dict):
            raise SolverConfigError(f"{where}: field 'settings' must be a table, got {table['settings']!r}")
        settings = dict(table.get("settings", {}))
        per_problem = table.get("problems", {})
        if not isinstance(per_problem, dict) or not all(isinstance(v, dict) for v in per_problem.values()):
            raise SolverConfigError(f"{where}: field 'problems' must be a table of per-problem settings")
        if name is not None and name in per_problem:
            settings.update(per_problem[name])
        label = table.get("label", backend)
        # Labels name the solver in every table and figure file: strings only, so that 7 and "7"
        # cannot both be given and then collide once written out.
        if not isinstance(label, str) or not label.strip():
            raise SolverConfigError(f"{where}: field 'label' must be a non-empty string, got {label!r}")
        if label in labels:
            raise SolverConfigError(f"{where}: label {label!r} is used twice; give each solver its own label")
        _check_label(label, stems, where)
        labels.add(label)
        stems[_file_stem(label)] = label
        entry = SolverEntry(label, backend, settings, cold)
        try:
            entry.create(factory=factories.get(backend) or factories.setdefault(backend, backend_factory(backend)))
        except (UnknownBackendError, ValueError, TypeError) as exc:
            raise SolverConfigError(f"{where} ({label}): {exc}") from None
        if limited is None or applies is None or (applies == "limits") == limited:
            entries.append(entry)
    if not entries:
        raise SolverConfigError(
            f"{source}: no solver applies to {name} (each has applies = "
            f"{'no-limits' if limited else 'limits'}); add one that applies to every problem"
        )
    return entries


def resolve_solvers(
    spec: str, problem: str | Problem | None = None, *, command_line: bool = False
) -> list[SolverEntry]:
    """``--solvers``: a configuration file or shipped name (:func:`load_solver_config`, with
    ``problem``), else comma-separated backend names (all of them, whatever the problem).

    A name of code (``path/to/file.py:Name``, ``package.module:Name``;
    :mod:`qpbench.backends.plugins`) is loaded only when ``spec`` comes from the command line
    (``command_line``: ``qpbench run --solvers``), and refused otherwise (a sweep file's
    ``solvers``, a library call with a string)."""
    if spec.endswith(".toml") or Path(spec).is_file() or spec in shipped_configs():
        return load_solver_config(spec, problem)
    names = [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise SolverConfigError("--solvers names no solver")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SolverConfigError(
            f"--solvers lists {', '.join(map(repr, twice))} more than once; each solver is reported under its "
            "name, so name each once (to compare one backend under several settings, write a solver file "
            "with a label per entry)"
        )
    entries = []
    for name in names:
        if is_code(name):
            if not command_line:
                refuse_code(name, "solvers")
            name = load_plugin(name)
        entry = SolverEntry(name, name, {})
        entry.create()  # unknown names fail here, before any work
        entries.append(entry)
    return entries
