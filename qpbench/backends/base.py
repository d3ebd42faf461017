"""The interface every solver backend implements, and the guarded call the harness makes.

A backend is created from its settings (keyword arguments), told the problem's dimensions and
shown the first QP once (:meth:`Backend.setup`, where allocation, symbolic factorisation and a
solver's own setup belong; timed apart from the solves), then asked for one :class:`Solution` per
QP snapshot (:meth:`Backend.solve`). It may keep state between steps: a warm start, reused
factorisations, or the dynamic state of a neural-dynamics solver.

Settings are the only way into a backend: besides its own, every backend is created with one
:class:`RunSettings` object, the settings of the run it is part of: ``label`` (the name its results
are reported under), ``budget`` (its time budgets, :class:`qpbench.core.budget.TimeBudget`) and
``communication`` (the problem's ``[communication]`` channel, which the distributed backends read).
:class:`BackendType` builds it from the keyword arguments of those names and hands it to
:meth:`Backend.__new__` before the backend's own ``__init__`` sees the rest of its settings, so a
subclass with its own ``__init__`` (or none) never passes it on. A dynamic backend also takes
``noise`` (the noise of its dynamics, :mod:`qpbench.core.noise`). Nothing outside a backend assigns
its attributes, and nothing reconfigures it after it is created.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import threading
import time
from abc import ABCMeta, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from qpbench.core.budget import BudgetExceeded, TimeBudget, Watchdog, backend_call_returned
from qpbench.core.channel import ChannelSettings
from qpbench.core.errors import BackendCreationError, BackendSettingError, BackendSettingValueError, UnknownBackendError
from qpbench.core.noise import Noise, make_noise
from qpbench.core.qp import QPSnapshot, all_finite, finite_vectors
from qpbench.core.status import (  # noqa: F401 (re-exported by qpbench.backends)
    DIVERGED,
    FAILED,
    INFEASIBLE,
    ITERATION_LIMIT,
    SOLVED,
    STATUSES,
)
from qpbench.core.version import __version__


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do; the harness acts on every flag:

    - ``inequalities``: it takes bounds and ``G x <= h``; without it, a problem with joint
      limits (or a sequence with inequalities) gives a ``not-applicable`` run, not a solve;
    - ``warm_start``: it has a boolean ``warm_start`` setting that makes a difference; the open
      loop runs it twice, ``<label> (warm)`` and ``<label> (cold)`` (without it, once);
    - ``dynamic``: it carries a state from step to step (a neural-dynamics solver); it has the
      ``dynamics`` noise channel (its ``noise`` setting, which the harness fills from the
      problem), the open loop runs it once as ``dynamic`` mode;
    - ``structure``: it reads :attr:`qpbench.core.qp.QPSnapshot.structure` (the scheme's structure:
      arm groups, Jacobians, the equality pattern, per-arm terms); without it, the harness hands
      it each QP without the structure (:meth:`qpbench.core.qp.QPSnapshot.without_structure`), so a
      backend that says it does not use the structure cannot;
    - ``coupled_rows``: it takes rows of ``G x <= h`` that couple two arms (the collision rows of
      :mod:`qpbench.model.collision`); a backend that splits the QP into one QP per arm and does
      not negotiate such rows sets it false, and a problem with ``[collision]`` gives it a
      ``not-applicable`` run. A general QP solver takes any ``G``: true by default.

    Capabilities are known from the class before a backend is created (a family of backends
    such as ``qpsolvers:<solver>`` gives them per member, :meth:`Backend.member_capabilities`),
    since the harness decides from them which settings to create it with and which runs to make.
    """

    inequalities: bool = False
    warm_start: bool = False
    dynamic: bool = False
    structure: bool = False
    coupled_rows: bool = True


@dataclass(frozen=True)
class RunSettings:
    """The settings every backend takes besides its own, given to its constructor in this one
    object and held apart from :attr:`Backend.settings` (they do not change what a result is keyed
    by: the channel a distributed backend runs is recorded in its own ``channel`` setting).

    Attributes:
        label: the name the backend's results are reported under (default: its registered name).
        budget: its time budgets (s per solve, s per run; None: unbounded), enforced by the
            harness's watchdog around each solve (:mod:`qpbench.core.budget`).
        communication: the problem's ``[communication]`` channel (delay in control steps, loss
            probability, quantisation step, rounds per control step, seed;
            :class:`qpbench.core.channel.ChannelSettings`), or None when the problem has none; the
            distributed backends run it under their own ``channel`` setting.
    """

    label: str | None = None
    budget: TimeBudget = TimeBudget(None, None)
    communication: ChannelSettings | None = None

    @classmethod
    def checked(cls, backend: str, label: Any, budget: Any, communication: Any = None) -> RunSettings:
        """The run settings from what a backend was created with; a clear error for a label that is
        not a non-empty string, a budget that is not a :class:`TimeBudget` or a table of
        ``step`` and ``run`` (s; a missing key is unbounded), or a communication that is not a
        :class:`ChannelSettings` (a problem's ``[communication]`` section is one)."""
        if label is not None and (not isinstance(label, str) or not label.strip()):
            raise BackendSettingError(
                f"backend {backend!r}: setting 'label' = {label!r} must be a non-empty string (the name it is reported under)"
            )
        if communication is not None and not isinstance(communication, ChannelSettings):
            raise BackendSettingError(
                f"backend {backend!r}: setting 'communication' = {communication!r:.80} must be the problem's "
                "[communication] section (a qpbench.core.channel.ChannelSettings) or None"
            )
        return cls(label, _checked_budget(backend, budget), communication)


def _checked_budget(backend: str, budget: Any) -> TimeBudget:
    """A :class:`TimeBudget` from a backend's ``budget`` setting (None: unbounded; a table of
    ``step`` and ``run`` in s), or a clear error naming the backend."""
    if budget is None:
        return TimeBudget(None, None)
    if isinstance(budget, Mapping):
        unknown = sorted(set(budget) - {"step", "run"})
        if unknown:
            raise BackendSettingError(
                f"backend {backend!r}: setting 'budget' has unknown key(s) {unknown}; a budget has step and run (s)"
            )
        try:
            return TimeBudget(budget.get("step"), budget.get("run"))
        except ValueError as exc:
            raise BackendSettingError(f"backend {backend!r}: setting 'budget': {exc}") from None
    if not isinstance(budget, TimeBudget):
        raise BackendSettingError(
            f"backend {backend!r}: setting 'budget' = {budget!r} must be a table of step and run (s) "
            "or a qpbench.core.budget.TimeBudget"
        )
    return budget


class BackendType(ABCMeta):
    """The type of every backend: creating one (``Backend(**settings)``, which
    :func:`qpbench.backends.create_backend` does) takes the run settings ``label``, ``budget`` and
    ``communication`` out of the settings into one :class:`RunSettings` (or takes one given as
    ``run``), passes it to the constructor :meth:`Backend.__new__`, then the rest to the backend's
    own ``__init__``, so that no backend has to pass them on and none receives them as a solver
    option."""

    def __call__(
        cls,
        *args: Any,
        run: RunSettings | None = None,
        label: str | None = None,
        budget: Any = None,
        communication: ChannelSettings | None = None,
        **settings: Any,
    ) -> Backend:
        name = getattr(cls, "name", cls.__name__)
        if run is None:
            run = RunSettings.checked(name, label, budget, communication)
        elif not isinstance(run, RunSettings) or (label, budget, communication) != (None, None, None):
            raise BackendSettingError(
                f"backend {name!r}: give the run settings either as run (a RunSettings) or as label, budget "
                "and communication, not both"
            )
        backend = cls.__new__(cls, run)
        backend.__init__(*args, **settings)
        return backend


@dataclass(frozen=True)
class Dimensions:
    """Sizes of the QPs of a run (variables, equalities, inequalities, bounds), whether they
    carry the scheme's structure, and the control period ``period`` (s) between them (None when
    the QPs are not a time sequence)."""

    n: int
    n_eq: int
    n_ineq: int = 0
    has_bounds: bool = False
    structured: bool = False
    period: float | None = None

    @classmethod
    def of(cls, qp: QPSnapshot, period: float | None = None) -> Dimensions:
        return cls(qp.n, qp.n_eq, qp.n_ineq, qp.lb is not None or qp.ub is not None, qp.structure is not None, period)


@dataclass
class Solution:
    """What a backend returns for one snapshot.

    ``x`` is the primal solution (rad/s^2 for scheme (10)); ``y_eq``, ``y_ineq``, ``y_box`` the
    duals with the signs of qpsolvers (``P x + q + A' y_eq + G' y_ineq + y_box = 0``);
    ``solve_time_ns`` and ``convert_time_ns`` are set by :func:`guarded_solve` around
    :meth:`Backend.solve` and :meth:`Backend.prepare` (wall clock, ``time.perf_counter_ns``);
    ``solve_cpu_ns`` and ``convert_cpu_ns`` are the calling thread's CPU time over the same spans
    (``time.thread_time_ns``: what the solve cost this thread, whatever else the machine ran).
    """

    x: np.ndarray | None
    status: str = SOLVED
    y_eq: np.ndarray | None = None
    y_ineq: np.ndarray | None = None
    y_box: np.ndarray | None = None
    iterations: int | None = None
    solve_time_ns: int = 0
    convert_time_ns: int = 0
    reason: str = ""
    solve_cpu_ns: int = 0
    convert_cpu_ns: int = 0
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == SOLVED

    @property
    def has_iterate(self) -> bool:
        """A checked primal the loop can apply: solved, or the iterate of a solve its iteration
        budget stopped (``iteration-limit``)."""
        return self.status in (SOLVED, ITERATION_LIMIT) and self.x is not None


class Backend(metaclass=BackendType):
    """Base class of solver backends.

    Subclasses set :attr:`name`, :attr:`capabilities` and :attr:`DEFAULTS` (their settings and
    default values), and implement :meth:`solve`. Override :meth:`known_settings` to accept more
    names (a solver's own options), and :meth:`setup` when work can be done once per run.

    A backend is configured only by what it is created with: its own settings
    (:attr:`settings`), the run settings :attr:`label` and :attr:`budget` (:class:`RunSettings`)
    and, for a dynamic backend, the noise of its dynamics (:attr:`noise`, the setting ``noise``,
    a table ``{kind, amplitude, seed}`` of :func:`qpbench.core.noise.make_noise`). The harness never
    assigns a backend's attributes.

    The contract (docs/plugins.md): :meth:`setup` is untimed and :meth:`prepare` is timed apart
    as the conversion, and may only reformat the snapshot; :meth:`solve` is the timed solve and
    includes all the solver's work for the step. ``infeasible`` is for a QP the solver certified
    infeasible, ``failed`` for any other stop without an answer. :meth:`version` names the solver
    as its distribution does (``"osqp 1.1.3"``, parts joined by ``", "``). ``iterations`` is the
    solver's own main-loop count (an active-set solver's passes, each changing the working set by
    one constraint). Duals have qpsolvers' signs (:class:`Solution`; conformance fails wrong ones).
    """

    name: ClassVar[str] = ""
    capabilities: ClassVar[Capabilities] = Capabilities()
    #: it forms the QP's matrices as dense arrays (``P``, ``A``: ``8 (n^2 + m n)`` bytes a copy),
    #: which the run's memory estimate counts (:func:`qpbench.core.resources.run_estimate`)
    densifies: ClassVar[bool] = False
    DEFAULTS: ClassVar[dict[str, Any]] = {}
    #: The backend's own setting that caps the iterations of one solve (``"max_iter"`` for OSQP,
    #: ProxQP and Clarabel), or None when it has none. The real-time loop's per-step budget
    #: (``[realtime] iterations``) is passed through it; a backend stopped by it returns its current
    #: iterate with status ``iteration-limit``.
    iteration_setting: ClassVar[str | None] = None

    @classmethod
    def iteration_budget(cls, n: int, settings: Mapping[str, Any]) -> dict[str, Any] | None:
        """The settings (merged over ``settings``) that cap one solve at ``n`` iterations: its
        :attr:`iteration_setting` set to ``n``; nothing for a dynamic backend (one update per step
        by construction); None when it cannot honour a budget (overridden where a backend applies
        one otherwise: the rounds of a distributed solver, nothing for a direct solve)."""
        if cls.iteration_setting is not None:
            return {cls.iteration_setting: n}
        if cls.capabilities.dynamic:
            return {}
        return None

    #: The noise of a dynamic backend's dynamics (None: none), from its ``noise`` setting.
    noise: Noise | None = None

    def __new__(cls, run: RunSettings | None = None, *args: Any, **settings: Any) -> Backend:
        """A backend of this class with its run settings ``run`` (:class:`RunSettings`; default:
        reported under its name, unbounded, no channel); its own settings go to ``__init__``."""
        self = super().__new__(cls)
        self._run = RunSettings() if run is None else run
        return self

    def __init__(self, **settings: Any) -> None:
        known = set(self.known_settings())
        dynamic = self.capabilities.dynamic
        if dynamic:
            known.add("noise")
        unknown = sorted(set(settings) - known)
        if unknown:
            hint = ""
            if "noise" in unknown:
                hint = (
                    " (noise is the dynamics channel of a dynamic backend, capabilities.dynamic; "
                    f"{self.name!r} has none: put the noise on another channel of the problem)"
                )
            raise UnknownBackendError(
                f"backend {self.name!r}: unknown setting(s) {unknown}; known settings: "
                f"{sorted(known) if known else 'none'}{hint}"
            )
        if self.capabilities.warm_start and "warm_start" not in known:
            raise BackendCreationError(
                f"backend {self.name!r} declares capabilities.warm_start but has no 'warm_start' setting; "
                "the open loop runs a warm-startable backend with warm_start = true and = false"
            )
        if dynamic:
            noise = settings.get("noise")
            try:
                self.noise = noise if isinstance(noise, Noise) else make_noise(noise)
            except (TypeError, ValueError) as exc:
                raise BackendSettingError(f"backend {self.name!r}: setting 'noise' = {noise!r}: {exc}") from None
            settings = {**settings, "noise": {} if self.noise is None else self.noise.spec()}
        defaults = self.setting_defaults()
        for key, value in settings.items():
            expected = self.SETTING_TYPES.get(key)
            if expected is None and key in defaults:
                expected = setting_types(defaults[key])
            if expected is not None and not _has_type(value, expected):
                raise BackendSettingError(
                    f"backend {self.name!r}: setting {key!r} = {value!r} ({type(value).__name__}) must be "
                    f"{_type_names(expected)} (its default is {defaults.get(key)!r})"
                )
            wrong = number_problem(key, value, defaults.get(key))
            if wrong is not None:
                raise BackendSettingValueError(
                    f"backend {self.name!r}: setting {key!r} = {value!r} {wrong} (its default is {defaults.get(key)!r})"
                )
        self.settings: dict[str, Any] = {**self.DEFAULTS, **settings}
        self.dims: Dimensions | None = None

    #: Accepted types of settings whose type is not that of their default (a setting that takes
    #: a name or a table, a default of None); ``type(None)`` admits None.
    SETTING_TYPES: ClassVar[dict[str, tuple[type, ...]]] = {}

    @property
    def label(self) -> str:
        """The name this backend's results are reported under (its ``label`` setting, else its name)."""
        return self._run.label if self._run.label is not None else self.name

    @property
    def budget(self) -> TimeBudget:
        """Its time budgets (its ``budget`` setting; unbounded by default), enforced around each
        solve by the harness (:class:`qpbench.core.budget.Watchdog`)."""
        return self._run.budget

    @property
    def run_settings(self) -> RunSettings:
        """The settings of the run it was created for (:class:`RunSettings`: label, budget,
        the problem's channel)."""
        return self._run

    @classmethod
    def member_capabilities(cls, member: str) -> Capabilities:
        """The capabilities of the member ``member`` of a family (``family:member``), known before
        it is created. Default: the class's :attr:`capabilities`."""
        return cls.capabilities

    @classmethod
    def known_settings(cls) -> set[str]:
        """Names of the settings this backend accepts (besides the run settings ``label``,
        ``budget`` and ``communication``, and ``noise`` for a dynamic backend, which every backend
        takes)."""
        return set(cls.DEFAULTS)

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """Default value of each setting whose type is checked (:meth:`__init__` accepts for a
        setting only the type of its default, :func:`setting_types`); a solver's own options may
        be added by overriding this. Default: :attr:`DEFAULTS`."""
        return dict(cls.DEFAULTS)

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        """Prepare for QPs of these dimensions; ``qp`` is the first one (called once per run,
        outside the timed solve)."""
        self.dims = dims

    def prepare(self, qp: QPSnapshot) -> Any:
        """Convert the snapshot to the solver's own data (timed apart from the solve, as the
        conversion time); the result is passed to :meth:`solve`. Default: nothing to convert."""
        return None

    @abstractmethod
    def solve(self, qp: QPSnapshot, prepared: Any = None) -> Solution:
        """Solve one snapshot (``prepared`` is what :meth:`prepare` returned); must not modify
        the snapshot."""

    def conformance_tolerance(self) -> float | None:
        """For dynamic backends: the relative primal error (``||x - x*||_inf / max(1, ||x*||_inf)``)
        their discretisation promises after the transient, or None when they promise none."""
        return None

    def version(self) -> str:
        """Version string of the solver behind this backend (for ``run.json``)."""

        return __version__


def setting_types(default: Any) -> tuple[type, ...] | None:
    """The types a setting with this default accepts: a bool only from a bool (``"no"`` is not
    false), an int from an int, a float from an int or a float, a str from a str, a table from
    a dict, a list from a list; None when the default says nothing (None)."""
    if default is None:
        return None
    if isinstance(default, bool):
        return (bool,)
    if isinstance(default, int):
        return (int,)
    if isinstance(default, float):
        return (int, float)
    if isinstance(default, (list, tuple)):
        return (list, tuple)
    return (type(default),)


#: A setting named as a tolerance (``eps_abs``, ``tol_feas``, ``epsilon``, ``dual_tolerance``, ...).
TOLERANCE_NAME = re.compile(r"(^|_)(eps|epsilon|tol|tolerance)($|_)")


def number_problem(key: str, value: Any, default: Any) -> str | None:
    """What is wrong with the number ``value`` of setting ``key`` (default ``default``), or None.

    The rule: NaN is never a setting (``x < nan`` is false for every x: a solver compares its
    residuals with it and never stops, or stops at once); an infinity only where the default is
    one (``time_limit = inf``); a tolerance (:data:`TOLERANCE_NAME`) whose default is positive
    must be positive, or zero when it is relative (``rel`` in its name: zero leaves the absolute
    tolerance alone), as a negative one can never be met."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if math.isnan(value):
        return "is NaN; give a number"
    if math.isinf(value) and not (isinstance(default, float) and math.isinf(default)):
        return "is infinite; give a finite number"
    if (
        isinstance(default, (int, float))
        and not isinstance(default, bool)
        and default > 0
        and TOLERANCE_NAME.search(key)
    ):
        relative = "rel" in key.split("_")
        if value < 0 or (value == 0 and not relative):
            need = "non-negative (a relative tolerance)" if relative else "positive"
            return f"is a tolerance and must be {need}"
    return None


def _has_type(value: Any, expected: tuple[type, ...]) -> bool:
    if isinstance(value, bool) and bool not in expected:
        return False  # True is an int to Python, not to a settings file
    return isinstance(value, expected)


def _type_names(expected: tuple[type, ...]) -> str:
    names = {
        bool: "a boolean (true or false)",
        int: "an integer",
        float: "a number",
        str: "a string",
        dict: "a table",
        list: "a list",
        tuple: "a list",
        type(None): "none",
    }
    unique = [names.get(t, t.__name__) for t in expected if t is not tuple or list not in expected]
    if int in expected and float in expected:
        unique = [n for n in unique if n != "an integer"]
    return " or ".join(dict.fromkeys(unique))


class SetupOnce(Backend):
    """A backend whose solver is built on the run's first QP (in :meth:`setup`, or on the first
    solve without one) and then updated in place; subclasses implement :meth:`_build`."""

    _solver = None  # the solver object, built by _build
    _fresh = None  # the QP the solver was just built on (its first solve needs no update)
    resetups = 0  # how often the solver had to be built again (a sparsity pattern changed)

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._solver = None
        self._fresh = None
        self.resetups = 0
        if qp is not None:
            self._build(qp)

    def _build(self, qp: QPSnapshot) -> None:
        raise NotImplementedError

    def _build_unless_fresh(self, qp: QPSnapshot) -> None:
        """Build the solver on ``qp`` (its :meth:`prepare` found it cannot be updated to it),
        unless it was just built on that QP; a build after the first counts in :attr:`resetups`."""
        if qp is self._fresh:
            return
        if self._solver is not None:
            self.resetups += 1
        self._build(qp)


def _caught(exc: BaseException) -> bool:
    """Whether the guard turns ``exc`` into a failed step: everything a backend may raise
    (``SystemExit`` and ``GeneratorExit`` included) except Ctrl-C and the time budget's
    interruption, which stop the run as they should."""
    return not isinstance(exc, (KeyboardInterrupt, BudgetExceeded))


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def guarded_setup(
    backend: Backend, dims: Dimensions, qp: QPSnapshot | None, watchdog: Watchdog | None = None
) -> str | None:
    """Call ``backend.setup(dims, qp)`` without raising; return the reason it failed, or None.

    A malformed first QP is not shown to the backend (``setup(dims, None)``); its solve will be
    refused by :func:`guarded_solve`. A setup that changes the QP it is shown fails. With a
    ``watchdog``, the setup is held to the run budget (interrupted when it passes it and the
    watchdog can reach it; not to the per-step budget, as a setup may rightly take longer).
    """
    if qp is not None and qp.problems() is not None:
        qp = None
    before = content_hash(qp) if qp is not None else None  # (a write around numpy's flags shows here)
    if watchdog is not None:
        watchdog.begin("the setup", per_step=False)
    try:
        backend.setup(dims, qp)
    except BaseException as exc:  # a backend must never take the run down
        if isinstance(exc, BudgetExceeded):
            return f"setup failed: {exc.message}"
        if not _caught(exc):
            raise
        return f"setup failed: {_describe(exc)}"
    finally:
        if watchdog is not None:
            watchdog.end()
        backend_call_returned()
    tampered = qp.tampered() if qp is not None else None
    if tampered is None and qp is not None and content_hash(qp) != before:
        tampered = "the values of its arrays changed (written around the read-only flags)"
    if tampered is not None:
        return f"setup failed: the backend changed the QP it was shown: {tampered}"
    return None


def content_hash(qp: QPSnapshot) -> bytes:
    """BLAKE2b (16 bytes) of the bytes and sizes of every array of the snapshot (the shared ones,
    ``P`` included): :func:`guarded_setup` compares it before and after the setup, once a run, so
    a setup that writes into the first QP through native memory is found like a solve that does."""
    digest = hashlib.blake2b(digest_size=16)
    for array in qp.arrays():
        digest.update(np.int64(array.size).tobytes())
        digest.update(array if array.flags.c_contiguous else np.ascontiguousarray(array))
    return digest.digest()


def _failed_prepare(exc: BaseException, start: int) -> Solution:
    """The failed solution of a ``prepare`` that raised ``exc`` (re-raised when it is not a
    backend's failure: Ctrl-C), its conversion timed from ``start`` (ns)."""
    if isinstance(exc, BudgetExceeded):
        return Solution(None, FAILED, convert_time_ns=time.perf_counter_ns() - start, reason=exc.message)
    if not _caught(exc):
        raise exc
    reason = f"while converting the QP: {_describe(exc)}"
    return Solution(None, FAILED, convert_time_ns=time.perf_counter_ns() - start, reason=reason)


def guarded_solve(backend: Backend, qp: QPSnapshot, watchdog: Watchdog | None = None) -> Solution:
    """Call ``backend.prepare(qp)`` then ``backend.solve(qp, prepared)``, timing each with
    ``time.perf_counter_ns``, and never raise (but on Ctrl-C).

    A malformed snapshot (:meth:`QPSnapshot.problems`: mismatched shapes, NaN or inf in the data)
    is refused before it reaches the backend, since some solvers abort the process on such input.
    Whatever the backend does gives a :class:`Solution` whose status says what happened:

    - an exception of any kind (``SystemExit`` included), a return value that is not a
      :class:`Solution`, an unknown status, a primal that is not a real vector of the QP's size,
      duals of the wrong size, or a non-integer iteration count: ``failed``, with the reason;
    - a primal with NaN or inf: ``diverged``;
    - a snapshot changed by the backend (:meth:`QPSnapshot.tampered`: its arrays are read-only,
      and a backend that makes them writable again or swaps a field is found out): ``failed``;
    - with a ``watchdog`` (:mod:`qpbench.core.budget`), a solve over the per-step budget: ``failed``
      (interrupted, when the watchdog can reach it).

    ``solve_time_ns`` covers the backend's solve alone; the check and the conversion are
    ``convert_time_ns``; ``solve_cpu_ns`` and ``convert_cpu_ns`` the same spans on the calling
    thread's CPU clock (``time.thread_time_ns``; a backend's own worker threads are not counted).
    """
    # Each wall span holds nothing of the harness's: the CPU clock (a system call, 1.8 us on some
    # virtual machines) is read before a span opens and after it closes, never inside it.
    cpu_start = time.thread_time_ns()
    start = time.perf_counter_ns()
    malformed = qp.problems()
    if malformed is not None:
        reason = f"malformed QP at step {qp.step}: {malformed}"
        return Solution(None, FAILED, convert_time_ns=time.perf_counter_ns() - start, reason=reason)
    if watchdog is not None:
        watchdog.begin()
    pid = os.getpid()
    try:
        try:
            prepared = backend.prepare(qp)
        except BaseException as exc:  # a backend must never take the run down
            return _failed_prepare(exc, start)
        converted_wall = time.perf_counter_ns()
        cpu_converted = time.thread_time_ns()
        converted = time.perf_counter_ns()  # (the solve's span opens after the CPU clock's read)
        try:
            # A backend without a prepare step may define solve(qp) alone.
            solution = backend.solve(qp) if prepared is None else backend.solve(qp, prepared)
        except BaseException as exc:  # a backend must never take the run down
            elapsed = time.perf_counter_ns() - converted
            if isinstance(exc, BudgetExceeded):
                return Solution(
                    None, FAILED, solve_time_ns=elapsed, convert_time_ns=converted_wall - start, reason=exc.message
                )
            if not _caught(exc):
                raise
            return Solution(
                None, FAILED, solve_time_ns=elapsed, convert_time_ns=converted_wall - start, reason=_describe(exc)
            )
        elapsed = time.perf_counter_ns() - converted
        cpu_elapsed = time.thread_time_ns() - cpu_converted
    finally:
        if os.getpid() != pid:
            end_forked_child(backend)
        if watchdog is not None:
            watchdog.end()
        backend_call_returned()
    solution = checked_solution(solution, qp)
    solution.solve_time_ns = elapsed
    solution.convert_time_ns = converted_wall - start
    solution.solve_cpu_ns, solution.convert_cpu_ns = cpu_elapsed, cpu_converted - cpu_start
    tampered = qp.tampered()
    if tampered is not None:
        solution.status, solution.reason = FAILED, f"the backend changed the QP it was given: {tampered}"
    elif watchdog is not None and watchdog.budget.step is not None:
        seconds = (time.perf_counter_ns() - start) / 1e9
        if seconds > watchdog.budget.step:
            solution.status, solution.reason = FAILED, watchdog.budget.step_message(seconds)
    return solution


#: The seconds a backend's ``version()`` may take before it is recorded as unknown (a version is
#: a string the backend has at hand: one that takes longer is taken to hang).
VERSION_SECONDS = 10.0


def backend_version(backend: Backend, seconds: float | None = None) -> str:
    """``backend.version()`` as recorded in ``run.json`` and a sweep's fingerprint: a plugin's
    ``version()`` that raises, returns no string or does not return within ``seconds``
    (:data:`VERSION_SECONDS` by default) is recorded as ``unknown (...)`` with what it did (the
    run's results are not lost to it at write time). The call runs in a daemon thread, which a
    hung ``version()`` keeps until the process ends; it never holds up the run."""
    limit = VERSION_SECONDS if seconds is None else seconds
    outcome: list[Any] = []

    def call() -> None:
        try:
            outcome.append(("returned", backend.version()))
        except BaseException as exc:  # a plugin's own code (SystemExit in a thread ends only it)
            outcome.append(("raised", exc))

    worker = threading.Thread(target=call, name="qpbench-version", daemon=True)
    worker.start()
    worker.join(limit)
    if not outcome:
        return f"unknown (version() did not return within {limit:g} s)"
    kind, value = outcome[0]
    if kind == "raised":
        return f"unknown (version() raised {type(value).__name__}: {str(value)[:120]})"
    if not isinstance(value, str):
        return f"unknown (version() returned a {type(value).__name__}, not a string)"
    return value


def end_forked_child(backend: Backend) -> None:
    """End, at once, a process that a backend forked inside a call and that returned into
    qpbench (``os.fork()`` in a solve: both processes come back from it). The child must not go
    on with the run: it would write the same staging folder, the same worker pipe, the same
    report as its parent. It says so on stderr and leaves with ``os._exit(0)`` (no exit handler,
    no buffered file of the parent's flushed a second time); the parent goes on alone."""
    try:
        os.write(
            2,
            f"qpbench: a process forked by backend {getattr(backend, 'name', '?')!r} in a call returned into "
            f"qpbench (pid {os.getpid()}); it ends here, the run goes on in its parent\n".encode(),
        )
    finally:
        os._exit(0)


def checked_solution(solution: Any, qp: QPSnapshot) -> Solution:
    """``solution`` if it is a well-formed answer to ``qp``, else a ``failed`` (or, for a
    non-finite primal, ``diverged``) :class:`Solution` saying what is wrong with it.

    Every vector of the answer (the primal ``x`` and the duals ``y_eq``, ``y_ineq``, ``y_box``
    that are given) must be real floating point of single or double precision
    (:data:`ANSWER_DTYPES`; converted to float64) and of its size (``n``, ``p``, ``r``, ``n``);
    a dual with NaN or inf fails the step (its KKT residual, its ranking would be void), a primal
    with them is ``diverged``. A vector given as a sequence of numbers is taken as a float
    vector."""
    if solution is None:
        return Solution(None, FAILED, reason="the backend returned None")
    if not isinstance(solution, Solution):
        return Solution(
            None, FAILED, reason=f"the backend returned a {type(solution).__name__}, not a qpbench Solution"
        )
    if solution.status not in STATUSES:
        return Solution(
            None,
            FAILED,
            reason=f"the backend returned the unknown status {solution.status!r} (known: {', '.join(STATUSES)})",
        )
    if not isinstance(solution.reason, str):
        solution.reason = str(solution.reason)
    iterations = solution.iterations
    if iterations is not None:
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            return Solution(
                None,
                FAILED,
                reason=f"the backend returned the iteration count {iterations!r}, not a non-negative integer",
            )
        solution.iterations = int(iterations)
    if solution.status not in (SOLVED, ITERATION_LIMIT):  # an iterate stopped by its budget is checked too
        return solution
    x, y_eq = solution.x, solution.y_eq
    if (  # the common answer, float64 primal and equality duals of their sizes, checked in one compiled call
        type(x) is np.ndarray
        and x.dtype is _FLOAT64
        and x.shape == (qp.n,)
        and solution.y_ineq is None
        and solution.y_box is None
        and (y_eq is None or type(y_eq) is np.ndarray and y_eq.dtype is _FLOAT64 and y_eq.shape == (qp.n_eq,))
        and finite_vectors(x, _NO_VALUES if y_eq is None else y_eq)
    ):
        return solution  # (else the checks below say what is wrong)
    if x is None:
        return _failed(solution, "the backend returned no primal solution")
    x, wrong = _real_vector(x, "the primal", qp.n)
    if wrong:
        return _failed(solution, wrong)
    solution.x = x
    for name, size in (("y_eq", qp.n_eq), ("y_ineq", qp.n_ineq), ("y_box", qp.n)):
        y = getattr(solution, name)
        if y is None:
            continue
        y, wrong = _real_vector(y, name, size)
        if wrong:
            return _failed(solution, wrong)
        if not all_finite(y):
            bad = int(np.count_nonzero(~np.isfinite(y)))
            return _failed(solution, f"{name} has {bad} NaN or inf entr{'y' if bad == 1 else 'ies'}")
        setattr(solution, name, y)
    if not all_finite(x):
        solution.status = DIVERGED
        bad = int(np.count_nonzero(~np.isfinite(x)))
        solution.reason = f"the primal has {bad} NaN or inf entr{'y' if bad == 1 else 'ies'}"
    return solution


_FLOAT64 = np.dtype(np.float64)  # (the builtin dtype object)
_NO_VALUES = np.zeros(0)

#: The dtypes an answer's vectors may have (converted to float64): single and double precision.
#: Half precision (about 3 significant digits) cannot meet any accuracy the bench measures, and
#: integers, complex numbers, text or objects are not an answer.
ANSWER_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def _real_vector(value: Any, what: str, size: int) -> tuple[np.ndarray | None, str]:
    """``value`` as a float64 vector of ``size`` entries, or ``(None, what is wrong)``. A
    sequence of numbers is taken as a vector; an array keeps its dtype, which must be one of
    :data:`ANSWER_DTYPES`."""
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return None, f"{what} is a {type(value).__name__}, not an array of numbers"
    if value.dtype not in ANSWER_DTYPES:
        return None, f"{what} has dtype {value.dtype}, not a real number type (float32 or float64)"
    if value.shape != (size,):
        return None, f"{what} has shape {value.shape}, expected ({size},)"
    return value.astype(np.float64, copy=False), ""


def _failed(solution: Solution, reason: str) -> Solution:
    return Solution(None, FAILED, iterations=solution.iterations, reason=reason)
