"""Problem files: what to solve. TOML, validated on load, with ``--set key=value`` overrides.

A problem file describes the team (robots, bases, offsets ``h_i``), the communication graph,
the command centre's path, the gains of scheme (10), the time grid and the initial state. See
the README ("Problem files") for every field. Each section is a small frozen dataclass with its
own validator, in a module of its own (:class:`qpbench.spec.time.TimeSection`,
:class:`qpbench.spec.arms.ArmsSection`, ...; every error names the file and the field),
assembled by :meth:`ProblemSpec.from_table`; :func:`load_problem` reads a file and returns a
:class:`Problem`, which exposes the sections (``problem.simulation``, ``problem.metrics``, ...)
and keeps the graph validation built. :func:`qpbench.model.instance.instantiate` builds the arms
and the QP builder from it (:mod:`qpbench.model.arms`: the arms, the graph, ``q(0)``).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import re
import tomllib
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path as FilePath
from typing import Any

from qpbench.core.catalogue import builtin_problem_names
from qpbench.core.errors import ProblemFileError
from qpbench.core.names import name_problem
from qpbench.core.paths import Path
from qpbench.core.robot import RobotDescription, team_joint_limits
from qpbench.core.textfile import NotUTF8Error, read_utf8
from qpbench.spec.arms import ArmsSection
from qpbench.spec.checker import Checker
from qpbench.spec.collision import KEYS as COLLISION_KEYS
from qpbench.spec.collision import CollisionSection
from qpbench.spec.communication import CommunicationSection
from qpbench.spec.gains import GainsSection
from qpbench.spec.initial import InitialSection
from qpbench.spec.limits import KEYS as LIMITS_KEYS
from qpbench.spec.limits import LimitsSection
from qpbench.spec.metrics import MetricsSection
from qpbench.spec.noise import NoiseSection
from qpbench.spec.path import PathSection
from qpbench.spec.realtime import KEYS as REALTIME_KEYS
from qpbench.spec.realtime import RealtimeSection
from qpbench.spec.section import Section
from qpbench.spec.simulation import SimulationSection
from qpbench.spec.time import TimeSection
from qpbench.spec.topology import TopologySection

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


@dataclass(frozen=True)
class ProblemSpec(Section):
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
        cls,
        raw: dict[str, Any],
        source: str,
        base_dir: FilePath | None = None,
        check_memory: bool = True,
        cache: SectionCache | None = None,
    ) -> ProblemSpec:
        """Validate a raw problem table (as parsed from TOML), section by section: each error
        names the file and the field (:class:`~qpbench.core.errors.ProblemFileError`); with
        ``check_memory``, a problem whose run would not fit in memory is refused. ``cache``
        (:class:`SectionCache`) gives back a section already validated from the same inputs."""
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
        memo = (cache or SectionCache()).bind(ck)
        return cls(name, str(raw.get("description", "")), seed, *_sections(memo, ck, raw, tables, seed, base_dir))


def _sections(memo, ck: Checker, raw: dict[str, Any], tables: dict[str, Any], seed: int, base_dir) -> tuple:
    """The sections of :class:`ProblemSpec` in its order, each validated by its module (``memo``:
    :meth:`SectionCache.bind`'s, keyed by what each validation reads: its table, the sections it
    depends on, and the seed only where it draws from it)."""
    time = memo("time", (tables["time"],), lambda: TimeSection.from_table(ck, tables["time"]))
    path = memo("path", (tables["path"],), lambda: PathSection.from_table(ck, tables["path"]))
    robots_table = raw.get("robots", {})
    arms = memo(
        "arms",
        (tables["arms"], robots_table, str(base_dir), time.steps),
        lambda: ArmsSection.from_table(ck, tables["arms"], robots_table, base_dir, time.steps),
    )
    initial = memo("initial", (tables["initial"], arms), lambda: InitialSection.from_table(ck, tables["initial"], arms))
    matrix_format = tables["simulation"].get("matrix_format", "auto")
    drawn = seed if tables["topology"].get("graph") == "random-geometric" else None  # (its graph draws)
    topology = memo(
        "topology",
        (tables["topology"], arms, drawn, time.steps, matrix_format),
        lambda: TopologySection.from_table(ck, tables["topology"], arms, seed, time.steps, matrix_format),
    )
    gains = memo("gains", (tables["gains"],), lambda: GainsSection.from_table(ck, tables["gains"]))
    simulation = memo(
        "simulation", (tables["simulation"],), lambda: SimulationSection.from_table(ck, tables["simulation"])
    )
    metrics = memo("metrics", (tables["metrics"],), lambda: MetricsSection.from_table(ck, tables["metrics"]))
    noise = NoiseSection.from_table(ck, tables["noise"], seed, simulation.plant) if tables["noise"] else None
    communication = (
        CommunicationSection.from_table(ck, tables["communication"], seed, time.steps)
        if tables["communication"]
        else None
    )
    limits = realtime = collision = None
    if "limits" in raw:  # joint limits (qpbench.spec.limits)
        robots = [arms.descriptions[r] for r in arms.robot]
        limits = memo(
            "limits",
            (raw["limits"], arms, time.period),
            lambda: LimitsSection.from_table(ck, raw, team_joint_limits(robots), time.period, robots),
        )
    if "realtime" in raw:
        realtime = memo(
            "realtime",
            (tables["realtime"], time.period),
            lambda: RealtimeSection.from_table(ck, tables["realtime"], time.period),
        )
    if "collision" in raw:
        collision = memo(
            "collision",
            (raw["collision"], "limits" in raw, arms, time.period),
            lambda: CollisionSection.from_table(ck, raw, arms.joints, time.period),
        )
    return (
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


class SectionCache:
    """Validated sections by the inputs their validation reads, for many validations of one
    problem file under different overrides (a sweep's cells, :func:`problem_from_dict`): a section
    whose table, dependencies (the sections it is given, by identity: the cache holds them) and
    file (its errors name the file; the memory check on or off) are those of a section validated
    before is that section again, since each validator is a function of its inputs; every check
    still runs once for each distinct input. ``validated`` counts the validations run, ``reused``
    the sections given back."""

    def __init__(self) -> None:
        self._sections: dict[str, Any] = {}
        self._checked: dict[int, dict[str, Any]] = {}
        self._values: dict[str, Any] = {}
        self._held: set[int] = set()  # the ids of the sections held in _sections
        self._tables: dict[int, tuple[dict[str, Any], str]] = {}  # a held section's table and its JSON
        self._robots: dict[int, tuple[dict[str, Any], str]] = {}
        self.validated = 0
        self.reused = 0

    def check_nesting(self, raw: dict[str, Any], source: str) -> None:
        """:func:`check_nesting` of ``raw`` unless this very table (held here) passed it before."""
        if id(raw) not in self._checked:
            check_nesting(raw, source)
            self._checked[id(raw)] = raw

    def value(self, text: str, key: str, source: str) -> Any:
        """:func:`_override_value` of ``text``, parsed once when it is a number, a boolean or a
        string (a table or list is parsed again each time: the caller's table holds it)."""
        if text in self._values:
            return self._values[text]
        value = _override_value(text, key, source)
        if isinstance(value, (bool, int, float, str)):
            self._values[text] = value
        return value

    def resolved(self, spec: ProblemSpec) -> tuple[dict[str, Any], str]:
        """``spec.to_table()`` and its canonical JSON (what :attr:`Problem.hash` digests), with the
        table and JSON of each section held here made once: the resolved tables of the problems
        validated through one cache share their sections' tables (read only, as every reader of
        :attr:`Problem.resolved` treats it: one that changes a table copies it first). The JSON of
        a table is its items' JSON in the order of their keys, so it is made of its parts'."""
        out: dict[str, Any] = {}
        parts: dict[str, str] = {}
        for f in fields(spec):
            value = getattr(spec, f.name)
            if value is None or not f.metadata.get("table", True):
                continue
            if not hasattr(value, "to_table"):  # (the name, description and seed)
                out[f.name] = value
            elif id(value) in self._held:
                if id(value) not in self._tables:
                    table = value.to_table()
                    self._tables[id(value)] = (table, _canonical(table))
                out[f.name], parts[f.name] = self._tables[id(value)]
            else:
                out[f.name] = value.to_table()
        if id(spec.arms) not in self._robots:
            robots = spec.arms.robot_tables()
            self._robots[id(spec.arms)] = (robots, _canonical(robots))
        out["robots"], parts["robots"] = self._robots[id(spec.arms)]
        items = (f"{json.dumps(k)}:{parts[k] if k in parts else _canonical(out[k])}" for k in sorted(out))
        return out, "{" + ",".join(items) + "}"

    def bind(self, ck: Checker):
        """``memo(name, inputs, make)`` for the validation of ``ck``'s table."""
        prefix = (ck.source, ck.check_memory)

        def memo(name: str, inputs: tuple, make):
            key = json.dumps([name, prefix, inputs], sort_keys=True, default=_identity)
            if key in self._sections:
                self.reused += 1
                return self._sections[key]
            section = make()
            self.validated += 1
            self._sections[key] = section
            self._held.add(id(section))
            return section

        return memo


def _canonical(value: Any) -> str:
    """The canonical JSON of a resolved table (keys sorted, no spaces): what the hash digests."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _identity(value: Any) -> str:
    """A key for an input JSON does not serialise: a section by identity (held by the cache), the
    rest (TOML's dates and times) by their repr."""
    if isinstance(value, Section):
        return f"{type(value).__name__}@{id(value)}"
    return f"{type(value).__name__}:{value!r}"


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


def check_unique_overrides(overrides: list[str], source: str) -> None:
    """Refuse, naming ``source`` (``--set``, a sweep file) and the key, overrides that give one key
    more than once (the last would win unseen; a million of them made the load slow): one pass
    over the list, a set of the keys seen."""
    seen: dict[str, str] = {}
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            continue  # (malformed: apply_overrides names it)
        key = ".".join(part.strip() for part in item.split("=", 1)[0].split("."))
        if key in seen:
            count = sum(1 for other in overrides if isinstance(other, str) and other.split("=", 1)[0].strip() == key)
            raise ProblemFileError(
                source, key, f"given {count} times ({seen[key]!r}, then {item!r}); give each key once"
            )
        seen[key] = item


def apply_overrides(
    raw: dict[str, Any], overrides: list[str], source: str, cache: SectionCache | None = None
) -> dict[str, Any]:
    """Apply ``key=value`` overrides (dotted keys, TOML values: ``arms.count=16``,
    ``gains.omega=0``, ``path.kind="point"``; a bare word is taken as a string). Refuses a table
    or an override nested deeper than :data:`MAX_NESTING` (:func:`check_nesting`). ``raw`` is not
    changed: the result copies the tables an override enters (copy on write, not the whole table:
    a sweep applies its cells' overrides to one file's table) and shares the rest, which
    validation only reads. ``cache`` (:class:`SectionCache`) remembers a table already checked for
    its nesting and the scalar values of override texts already parsed."""
    if isinstance(overrides, (str, bytes)) or not all(isinstance(item, str) for item in overrides):
        raise TypeError(
            f"argument 'overrides' must be a list of 'key=value' strings (as --set takes), got {overrides!r}"
        )
    if cache is None:
        check_nesting(raw, source)
    else:
        cache.check_nesting(raw, source)
    raw = dict(raw)  # the caller's table is left as it was: each table an override enters is copied first
    copied = {id(raw)}
    for item in overrides:
        if "=" not in item:
            raise ProblemFileError(source, None, f"override {item!r} must have the form key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if not all(part.strip() for part in key.split(".")):  # '=5', 'time.=1', 'a..b=1'
            raise ProblemFileError(
                source, None, f"override {item!r} must have the form key=value with a dotted key (arms.count=16)"
            )
        value = _override_value(text, key, source) if cache is None else cache.value(text, key, source)
        check_nesting({key: value}, f"{source} (override {key})")
        parts = key.split(".")
        node = raw
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ProblemFileError(source, key, f"cannot override inside {part!r}, which is not a table")
            if id(child) not in copied:
                child = node[part] = dict(child)
                copied.add(id(child))
            node = child
        node[parts[-1]] = value
    return raw


def _override_value(text: str, key: str, source: str) -> Any:
    """The TOML value of an override's text (a bare word: the text, a string)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:
        raise ProblemFileError(source, key, f"the override nests deeper than {MAX_NESTING} levels") from None


def _check_name(name_or_path: object) -> None:
    """A ``TypeError`` naming the argument ``name_or_path`` unless it is a string or a path."""
    if not isinstance(name_or_path, (str, FilePath)):
        raise TypeError(
            f"argument 'name_or_path' must be a built-in problem name or a path, got {type(name_or_path).__name__} "
            f"{name_or_path!r}"
        )


def load_problem(name_or_path: str | FilePath, overrides: list[str] | None = None) -> Problem:
    """Load and validate a problem by built-in name or file path, applying ``overrides`` (a list
    of ``key=value`` strings, as ``--set`` takes). A ``TypeError`` names the argument of the
    wrong type (``name_or_path`` checked first); a file nested deeper than :data:`MAX_NESTING` is a
    :class:`ProblemFileError`."""
    _check_name(name_or_path)
    if overrides is not None and (
        isinstance(overrides, (str, bytes))
        or not isinstance(overrides, (list, tuple))
        or not all(isinstance(item, str) for item in overrides)
    ):
        raise TypeError(
            f"argument 'overrides' must be a list of 'key=value' strings (as --set takes), got {overrides!r}"
        )
    raw, source, base_dir = read_problem_table(name_or_path)
    return problem_from_dict(raw, source, list(overrides or []), base_dir)


def read_problem_table(name_or_path: str | FilePath) -> tuple[dict[str, Any], str, FilePath | None]:
    """The raw table of a problem by built-in name or file path (UTF-8 TOML, not yet validated),
    with the source its errors name and the folder its relative robot files are read from: what
    :func:`load_problem` validates, read once by a caller that loads one file under many
    overrides (a sweep's cells, :func:`problem_from_dict` on each)."""
    _check_name(name_or_path)
    path = FilePath(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ProblemFileError(str(path), None, "no such problem file")
        try:
            source, text, base_dir = str(path), read_utf8(path), path.parent
        except NotUTF8Error as exc:
            raise ProblemFileError(str(path), None, exc.reason) from None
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
    return raw, source, base_dir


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
    raw: dict[str, Any],
    source: str = "<problem>",
    overrides: list[str] | None = None,
    base_dir: FilePath | None = None,
    cache: SectionCache | None = None,
) -> Problem:
    """Validate a raw problem table (as parsed from TOML, or a resolved table such as
    ``run.json``'s ``resolved_problem``, which gives the same problem and hash back); ``cache``
    (:class:`SectionCache`, one per file) shares the sections validated from the same inputs
    across calls (a sweep's cells)."""
    raw = apply_overrides(raw, overrides or [], source, cache)
    spec = ProblemSpec.from_table(raw, source, base_dir, cache=cache)
    return Problem(spec, source, *(() if cache is None else cache.resolved(spec)))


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

    def __init__(
        self, spec: ProblemSpec, source: str, resolved: dict[str, Any] | None = None, canonical: str | None = None
    ) -> None:
        """``resolved`` and ``canonical``: ``spec.to_table()`` and its canonical JSON when already
        made (:meth:`SectionCache.resolved`)."""
        self.spec = spec
        self.source = source
        self.robots: dict[str, RobotDescription] = spec.arms.descriptions
        self.resolved: dict[str, Any] = spec.to_table() if resolved is None else resolved
        self._canonical = canonical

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
        text = _canonical(self.resolved) if self._canonical is None else self._canonical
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
