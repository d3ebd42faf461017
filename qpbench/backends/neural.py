"""The neural-dynamics solvers, in discrete time at the control period ``tau``.

They solve the equilibrium ``Gamma zeta = Upsilon`` of docs/scheme.md ("The equilibrium"), with
``Gamma = [[P, A'], [A, 0]]``, ``zeta = [x; theta]``, ``Upsilon = [-q; b]`` and the error
``e = Gamma zeta - Upsilon``, as *dynamic* solvers: their state is carried from step to step,
and the ``x`` they return at step ``k`` is the current estimate ``zeta_k[:n]``, not a converged
solve. At step ``k`` a solver returns ``zeta_k`` and then advances its state to ``zeta_{k+1}``
with the derivative ``zeta_dot_k`` of its model:

- ``ntznn``, the noise-tolerant model (14) (docs/scheme.md, "The neural-dynamics solver")::

      zeta_dot = Gamma^{-1} (-Gamma_dot zeta + Upsilon_dot - alpha F(e) - beta F(e + alpha I) + n(t)),
      dI/dt = F(e)

- ``znn``, the original zeroing dynamics ``de/dt = -gamma F(e)``::

      zeta_dot = Gamma^{-1} (-Gamma_dot zeta + Upsilon_dot - gamma F(e) + n(t))

- ``gnn``, the gradient neural network (no inverse, no time derivatives)::

      zeta_dot = -gamma Gamma' F(e)   (+ Gamma^{-1} n(t) when noise is injected)

``n(t)`` is noise injected in error space, where the paper's Theorems 2-4 put it.

Discretisations of ``s_{k+1}`` from ``s_k`` (``s = (zeta, I)``):

- ``euler``: ``s_{k+1} = s_k + tau s_dot_k`` (truncation error ``O(tau^2)`` per step);
- ``four-instant``, the Zhang-type formula
  ``s_{k+1} = tau s_dot_k + 3/2 s_k - s_{k-1} + 1/2 s_{k-2}`` (truncation error ``O(tau^3)``;
  zero-stable: its other roots have modulus ``1/sqrt(2)``); Euler for the first two steps.

``Gamma`` is never formed when the snapshot carries the scheme's structure: products are
``[P x + A' theta; A x]`` and solves use the structure as ``exact-structured`` does (a dense
symmetric solve otherwise). ``Gamma_dot zeta`` and ``Upsilon_dot`` come from backward differences
of the QPs seen so far:
first order ``(G_k - G_{k-1}) / tau`` (error ``O(tau)``) or second order
``(3 G_k - 4 G_{k-1} + G_{k-2}) / (2 tau)`` (error ``O(tau^2)``); zero at the first step. A
first-order difference caps the four-instant formula at ``O(tau^2)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg as la
from numba.experimental import structref

from qpbench.backends.base import FAILED, Backend, Capabilities, Dimensions, Solution
from qpbench.backends.structured import ExactStructured, solve_structured_dense
from qpbench.core._jit import Workspace, WorkspaceType, compiler_version, define_workspace, kernel
from qpbench.core.activations import activate, make_activation
from qpbench.core.kkt import dense_kkt_error, has_dense_operands, kkt_apply, kkt_error, kkt_matrix, kkt_rhs
from qpbench.core.qp import QPSnapshot
from qpbench.core.version import __version__

DISCRETISATIONS = ("euler", "four-instant")

_NTZNN, _ZNN = 0, 1  # the models of the compiled bracket
_NO_NOISE = np.zeros(0)  # the noise of the compiled step when none is injected
_NO_DIFFERENCE, _FIRST_ORDER_AFTER_EULER, _FIRST_ORDER, _SECOND_ORDER = range(4)  # its difference modes


def check_common_settings(name: str, s: dict[str, Any]) -> None:
    """Refuse a ``discretisation``, ``difference_order`` or ``initial`` the dynamic solvers do not
    have (ValueError naming the backend and the setting)."""
    if s["discretisation"] not in DISCRETISATIONS:
        raise ValueError(f"{name}: discretisation must be one of {list(DISCRETISATIONS)}, got {s['discretisation']!r}")
    if s["difference_order"] not in (1, 2):
        raise ValueError(f"{name}: difference_order must be 1 or 2, got {s['difference_order']!r}")
    if s["initial"] not in ("zero", "exact"):
        raise ValueError(f"{name}: initial must be 'zero' or 'exact', got {s['initial']!r}")


def missing_period(name: str, tau: float | None) -> Solution | None:
    """The failed :class:`Solution` of a dynamic solver run without its control period ``tau``
    (s), or None when it has one."""
    if tau is None or tau <= 0:
        return Solution(
            None,
            FAILED,
            reason=f"{name} needs the control period: run it through a rollout or replay, or set its 'period' setting (s)",
        )
    return None


class DynamicBackend(Backend):
    """Shared machinery: history, backward differences, the discretisation, noise."""

    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=True, structure=True)
    COMMON: dict[str, Any] = {
        "activation": "linear",
        "discretisation": "euler",
        "difference_order": 1,
        "initial": "zero",
        "noise": {},
        "period": None,
    }
    uses_derivatives = True
    uses_inverse = True

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.settings = {**self.COMMON, **self.settings}
        s = self.settings
        self.activation = make_activation(s["activation"])
        check_common_settings(self.name, s)
        self._reset()

    def _reset(self) -> None:
        self._states: list[np.ndarray] = []  # s_k, s_{k-1}, s_{k-2} (newest first)
        self._previous: list[QPSnapshot] = []  # the QPs of steps k-1, k-2 (their Gamma)
        self._last_error: np.ndarray | None = None  # e_{k-1}
        self._last_image: np.ndarray | None = None  # Gamma_{k-1} zeta_dot_{k-1} after an Euler step
        self._tau: float | None = None
        self._structured = None
        # the settings as the compiled step takes them (read again at each setup)
        self._four_instant = self.settings["discretisation"] == "four-instant"
        self._order = int(self.settings["difference_order"])
        gains = [float(self.settings[name]) for name in self._GAINS]
        self._gains = (*gains, 0.0, 0.0)[:2]  # as the compiled bracket takes them
        self._workspace: DynamicWorkspace | None = None  # made at the first step (the period known)
        self._workspace_factor = None  # the ConsensusFactor whose inverse the workspace holds

    #: the settings that are the model's gains, in the order :func:`_bracket` takes them
    _GAINS: tuple[str, ...] = ()

    SETTING_TYPES = {"activation": (str, dict), "period": (int, float, type(None))}

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | set(cls.COMMON)

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        return {**cls.COMMON, **cls.DEFAULTS}

    def version(self) -> str:

        return (
            f"qpbench {__version__} ({self.settings['discretisation']}, {self.activation.kind}), {compiler_version()}"
        )

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._reset()
        self._tau = dims.period if dims.period is not None else self.settings["period"]

    # -- per-model pieces ---------------------------------------------------------------
    def _state_size(self, size: int) -> int:
        return size

    def _rate(self, qp, state, size, tau) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, float]:
        """At ``state`` (``zeta = state[:size]``): the model's ``s_dot``, ``Gamma zeta_dot`` (the
        bracket it solved with, None when the model does not solve with ``Gamma``), the error
        ``e = Gamma zeta - Upsilon`` and ``e'e``. Here for the models of :func:`_bracket`:
        ``zeta_dot = Gamma^{-1} bracket``, followed (``ntznn``) by ``dI/dt = F(e)``."""
        rate = np.empty(state.size)
        bracket, e, squares = self._bracket(qp, state, size, tau, rate[size:])
        return self._solve_gamma(qp, bracket, rate), bracket, e, squares

    @property
    def _identity_P(self):
        """The ``P`` object last found to be the identity by the structured solves (the scheme's
        builder hands the same identity to every snapshot), or None."""
        return None if self._structured is None else self._structured._identity_P

    # -- the step --------------------------------------------------------------------------
    def _differences(self, zeta: np.ndarray, size: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """What the compiled step needs for ``-Gamma_dot zeta + Upsilon_dot`` by a backward
        difference over the QPs seen so far: ``(mode, e1, image, e2)`` for :func:`_bracket`.

        Both derivatives come from the same difference, so with ``e_j = Gamma_{k-j} zeta -
        Upsilon_{k-j}`` (the current ``zeta`` against the QP of step ``k - j``; ``e_0 = e``) the
        term is ``-(e_0 - e_1) / tau`` (first order) or ``-(3 e_0 - 4 e_1 + e_2) / (2 tau)``
        (second order); zero at the first step. After an Euler step ``zeta = zeta_{k-1} + tau
        zeta_dot_{k-1}``, so ``e_1 = e_{k-1} + tau Gamma_{k-1} zeta_dot_{k-1}``, and ``Gamma_{k-1}
        zeta_dot_{k-1}`` is the bracket the last step solved with (``image``): no product with
        the old QP.
        """
        mode, q1, q2 = self._difference_plan(size)
        if mode == _NO_DIFFERENCE:
            return mode, zeta, zeta, zeta
        if mode == _FIRST_ORDER_AFTER_EULER:
            return mode, self._last_error, self._last_image, zeta
        e1 = kkt_error(q1, zeta, q1.P is self._identity_P)
        e2 = kkt_error(q2, zeta, q2.P is self._identity_P) if mode == _SECOND_ORDER else e1
        return mode, e1, e1, e2

    def _difference_plan(self, size: int) -> tuple[int, QPSnapshot | None, QPSnapshot | None]:
        """The difference mode of this step and the old QPs it needs products with: those of
        steps ``k-1`` and ``k-2`` (``k-1`` twice for a first-order difference; None for none)."""
        previous = self._previous
        if not previous:
            return _NO_DIFFERENCE, None, None
        if self._order == 1 and self._last_image is not None and len(self._last_image) == size:
            return _FIRST_ORDER_AFTER_EULER, None, None
        if self._order == 2 and len(previous) >= 2:
            return _SECOND_ORDER, previous[0], previous[1]
        return _FIRST_ORDER, previous[0], previous[0]

    def _solve_gamma(self, qp: QPSnapshot, rhs: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``Gamma^{-1} rhs``: through the scheme's structure when the QP carries it (the same
        algebra as ``exact-structured``), else a dense symmetric solve; written into the head of
        ``out`` when given."""
        if out is None:
            out = np.empty(len(rhs))
        n = len(qp.q)
        structured = self._structure_for(qp)
        if structured is not None:
            structured.solve_kkt(qp, rhs[:n], rhs[n:], out[:n], out[n : len(rhs)])
        else:
            out[: len(rhs)] = la.solve(kkt_matrix(qp.P, qp.A), rhs, assume_a="sym", check_finite=False)
        return out

    def _structure_for(self, qp: QPSnapshot) -> ExactStructured | None:
        """The structured solver, ready for ``qp``, when ``qp`` carries the scheme's structure
        with ``P = I`` and no inequalities (else None)."""
        structured = self._structured
        if structured is None:
            structured = self._structured = ExactStructured()
        if not structured.applies(qp):
            return None
        if not structured.ready_for(qp.structure):
            structured.prepare_structure(qp)
        return structured

    def _noise(self, t: float, step: int, size: int) -> np.ndarray | None:
        return None if self.noise is None else self.noise.sample(t, step, size)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if qp.has_inequalities:
            return Solution(None, FAILED, reason=f"{self.name} solves equality-constrained QPs only")
        tau = self._tau
        failed = missing_period(self.name, tau)
        if failed is not None:
            return failed
        n = len(qp.q)
        size = n if qp.A is None else n + qp.A.shape[0]  # (guarded_solve refuses malformed QPs)
        if self._workspace is None or self._workspace_tau != tau:
            self._workspace = self._make_workspace(tau)
        if not self._states:
            exact = self.settings["initial"] == "exact"
            zeta0 = self._solve_gamma(qp, kkt_rhs(qp)) if exact else np.zeros(size)
            state = np.zeros(self._state_size(size))
            state[:size] = zeta0
            self._states = [state]
        state = self._states[0]
        zeta = state[:size]
        four_instant = self._four_instant and len(self._states) >= 3
        s0, s1, s2 = self._states[:3] if four_instant else (state, state, state)
        whole = self._whole_step(qp, state, size, tau, s0, s1, s2, four_instant)
        if whole is not None:
            new, image, e, squares = whole
        else:
            rate, image, e, squares = self._rate(qp, state, size, tau)
            new = np.empty_like(state)
            advance(tau, rate, s0, s1, s2, four_instant, new)
        # After an Euler step, Gamma_k (zeta_{k+1} - zeta_k) / tau is the bracket, for the next step.
        self._last_error, self._last_image = e, None if four_instant else image
        self._states = [new, *self._states[:2]]
        self._previous = [qp, *self._previous[:1]]
        return Solution(
            zeta[:n].copy(), y_eq=zeta[n:].copy() if qp.A is not None else None, extras={"residual": math.sqrt(squares)}
        )

    #: the model's code for the compiled step (None: a model without one, taken piece by piece)
    _MODEL: int | None = None

    def _make_workspace(self, tau: float, structured: ExactStructured | None = None, m: int = 0) -> DynamicWorkspace:
        """The run's constants as the kernels take them (:class:`DynamicWorkspace`), with the
        structured solve's (the explicit inverse of ``L + V``, task dimension ``m``) when
        ``structured`` has them."""
        code, a, b = self.activation.code, *self.activation.parameters
        gain1, gain2 = self._gains
        model = _ZNN if self._MODEL is None else self._MODEL
        factor = None if structured is None else structured.factor
        self._workspace_tau, self._workspace_factor = tau, factor
        if factor is None:
            inverse, offsets = np.zeros((0, 0)), np.zeros(1, np.int64)
        else:
            inverse, offsets = np.ascontiguousarray(factor.inverse), np.array(structured.offsets, dtype=np.int64)
        return DynamicWorkspace(
            int(model), gain1, gain2, int(code), float(a), float(b), float(tau), inverse, offsets, int(m)
        )

    def _whole_step(
        self,
        qp: QPSnapshot,
        state: np.ndarray,
        size: int,
        tau: float,
        s0: np.ndarray,
        s1: np.ndarray,
        s2: np.ndarray,
        four_instant: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """The whole step (error, bracket and the injected noise, ``Gamma^{-1}`` through the
        structure, update) as one compiled call (:func:`_compiled_step`), when it can be: a model
        that has it, a dense QP carrying the scheme's structure with ``P = I``, and a team small
        enough for the explicit inverse of ``L + V``. Returns the new state, the bracket, the error and
        ``e'e``, or None (the step is then taken piece by piece, with the same arithmetic)."""
        model = self._MODEL
        if model is None or not has_dense_operands(qp):
            return None
        structured = self._structure_for(qp)
        if structured is None or structured.factor.kind != "dense":
            return None
        factor = structured.factor
        if self._workspace_factor is not factor:
            self._workspace = self._make_workspace(tau, structured, qp.structure.task_dim)
        ws = self._workspace
        mode, q1, q2 = self._difference_plan(size)
        # e1 (and e2) from the old QPs inside the compiled step when they are dense with this P = I
        from_old = (
            q1 is not None and q1.P is qp.P and q2.P is qp.P and has_dense_operands(q1) and has_dense_operands(q2)
        )
        if from_old:
            e1 = image = e2 = state  # unread: the step computes them
        else:
            mode, e1, image, e2 = self._differences(state[:size], size)
            q1 = q2 = qp  # unread
        new, bracket, e, squares, ok = _compiled_step(
            ws,
            (qp.P, qp.A, qp.q, qp.b),
            qp.structure.stacked,
            ((q1.A, q1.q, q1.b), (q2.A, q2.q, q2.b)),
            from_old,
            (e1, image, e2, mode),
            (s0, s1, s2),
            four_instant,
            _NO_NOISE if self.noise is None else self._noise(qp.t, qp.step, size),
        )
        if not ok:
            raise np.linalg.LinAlgError("a J_i J_i' block is not positive definite")
        return new, bracket, e, squares

    def _bracket(
        self, qp: QPSnapshot, state: np.ndarray, size: int, tau: float, integral_rate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The bracket of :func:`_bracket` (the noise added), the error ``e`` at ``state`` and
        ``e'e``; for a dense QP the error and the bracket are one compiled call."""
        model = self._MODEL
        zeta = state[:size]
        mode, e1, image, e2 = (
            self._differences(zeta, size) if self.uses_derivatives else (_NO_DIFFERENCE, zeta, zeta, zeta)
        )
        identity = qp.P is self._identity_P
        ws = self._workspace
        if has_dense_operands(qp):
            bracket, e, squares = _dense_error_and_bracket(
                ws, qp.P, qp.A, qp.q, qp.b, identity, state, e1, image, e2, mode, integral_rate
            )
        else:
            e = kkt_error(qp, zeta, identity)
            bracket = np.empty(size)
            squares = _bracket(
                ws, e, e1, image, e2, mode, state[size:] if model == _NTZNN else e, bracket, integral_rate
            )
        noise = self._noise(qp.t, qp.step, size)
        if noise is not None:
            bracket += noise
        return bracket, e, squares

    def conformance_tolerance(self) -> float | None:
        """Measured on the built-in sequences at tau = 1 ms with the default gains (relative primal
        error after 0.3 s): Euler with first-order differences leaves up to 1.5e-4 (znn) and
        8e-5 (ntznn), the four-instant formula with second-order differences up to 2e-6. The
        bounds below leave a margin of about 7 and 50 times."""
        if not self.uses_derivatives:
            return None
        if self.settings["discretisation"] == "four-instant" and self.settings["difference_order"] == 2:
            return 1e-4
        return 1e-3


class NTZNN(DynamicBackend):
    """The noise-tolerant model (14) of the paper (``ntznn``).

    Settings: ``alpha``, ``beta`` (1/s; default 70, the paper's pentagram gains), ``activation``
    (``linear``, ``projection``, ``bipolar-sigmoid``, ``power-sigmoid``, ``sign-bi-power``, or a
    table with its parameters), ``discretisation`` (``euler``, ``four-instant``),
    ``difference_order`` (1 or 2), ``initial`` (``zero`` or ``exact``: the first state),
    ``noise`` (a table ``{kind, amplitude, seed}`` injected in error space), ``period`` (s; only
    when not run by qpbench's loops, which give it).
    """

    name = "ntznn"
    DEFAULTS = {"alpha": 70.0, "beta": 70.0}
    _MODEL = _NTZNN
    _GAINS = ("alpha", "beta")

    def _state_size(self, size: int) -> int:
        return 2 * size  # zeta and the integral I


class ZNN(DynamicBackend):
    """The original zeroing neural network ``de/dt = -gamma F(e)`` (``znn``).

    Settings: ``gamma`` (1/s, default 70) and the settings shared with ``ntznn``.
    """

    name = "znn"
    DEFAULTS = {"gamma": 70.0}
    _MODEL = _ZNN
    _GAINS = ("gamma",)


class GNN(DynamicBackend):
    """The gradient neural network ``dzeta/dt = -gamma Gamma' F(e)`` (``gnn``): no inverse and
    no time derivatives, so it lags a time-varying solution (the classical baseline).

    Its Euler discretisation is stable for ``tau gamma lambda_max(Gamma)^2 < 2``.
    Settings: ``gamma`` (1/s, default 50) and the settings shared with ``ntznn``
    (``difference_order`` is unused).
    """

    name = "gnn"
    DEFAULTS = {"gamma": 50.0}
    uses_derivatives = False
    _GAINS = ("gamma",)

    def _whole_step(self, qp, state, size, tau, s0, s1, s2, four_instant):
        """The whole step as one compiled call (:func:`_compiled_gradient_step`) for a dense QP
        without injected noise."""
        if self.noise is not None or not has_dense_operands(qp):
            return None
        new, e, squares = _compiled_gradient_step(
            self._workspace, qp.P, qp.A, qp.q, qp.b, qp.P is self._identity_P, s0, s1, s2, four_instant
        )
        return new, None, e, squares

    def _rate(self, qp, state, size, tau):
        identity = qp.P is self._identity_P
        e = kkt_error(qp, state[:size], identity)
        rate = kkt_apply(qp, self.activation(e), identity)  # Gamma' = Gamma
        rate *= -self._gains[0]
        noise = self._noise(qp.t, qp.step, size)
        if noise is not None:
            rate += self._solve_gamma(qp, noise)
        return rate, None, e, float(e @ e)


@structref.register
class _DynamicWorkspaceType(WorkspaceType):
    pass


class DynamicWorkspace(Workspace):
    """The constants of a dynamic solver's run, as its kernels take them (numba structref,
    :mod:`qpbench.core._jit`): ``model`` (``ntznn`` 0, ``znn`` 1), ``gain1``, ``gain2`` (``alpha,
    beta`` or ``gamma, 0``; 1/s), the activation's ``code`` and parameters ``a``, ``b``
    (:func:`~qpbench.core.activations.activate`), the period ``tau`` (s); and for the structured solve
    (:class:`~qpbench.backends.structured.ExactStructured`) ``inverse`` ``(L + V)^{-1}``
    (row-major), ``offsets`` (where each arm's joints start) and the task dimension ``m``."""

    FIELDS = ("model", "gain1", "gain2", "code", "a", "b", "tau", "inverse", "offsets", "m")


@kernel
def _new_dynamic_workspace(model, gain1, gain2, code, a, b, tau, inverse, offsets, m):  # pragma: no cover
    return DynamicWorkspace(model, gain1, gain2, code, a, b, tau, inverse, offsets, m)


define_workspace(DynamicWorkspace, _DynamicWorkspaceType, _new_dynamic_workspace)


@kernel
def _bracket(ws, e, e1, image, e2, mode, integral, out, integral_rate):  # pragma: no cover
    """The right-hand side the models solve ``Gamma zeta_dot = bracket`` with, element by
    element, and ``e'e`` (the model and its gains from ``ws``, :class:`DynamicWorkspace`):

    - ``ntznn`` (``gain1, gain2 = alpha, beta``): ``d - alpha F(e) - beta F(e + alpha I)``, and
      ``integral_rate = F(e)`` (``dI/dt``);
    - ``znn`` (``gain1 = gamma``): ``d - gamma F(e)``;

    with ``F`` the activation (:func:`~qpbench.core.activations.activate`) and ``d = -Gamma_dot zeta
    + Upsilon_dot`` by ``mode`` (:meth:`DynamicBackend._differences`): 0 at the first step; ``(e1 +
    tau image - e) / tau`` (first order after an Euler step, with ``e1`` the last step's error);
    ``(e1 - e) / tau`` (first order); ``(4 e1 - 3 e - e2) / (2 tau)`` (second order)."""
    tau, model, gain1, gain2, code, a, b = ws.tau, ws.model, ws.gain1, ws.gain2, ws.code, ws.a, ws.b
    squares = 0.0
    for i in range(e.size):
        v = e[i]
        squares += v * v
        if mode == _NO_DIFFERENCE:
            d = 0.0
        elif mode == _FIRST_ORDER_AFTER_EULER:
            d = (e1[i] + tau * image[i] - v) / tau
        elif mode == _FIRST_ORDER:
            d = (e1[i] - v) / tau
        else:
            d = (4.0 * e1[i] - 3.0 * v - e2[i]) / (2.0 * tau)
        Fe = activate(code, a, b, v)
        if model == _NTZNN:
            out[i] = d - gain1 * Fe - gain2 * activate(code, a, b, v + gain1 * integral[i])
            integral_rate[i] = Fe
        else:
            out[i] = d - gain1 * Fe
    return squares


@kernel
def _dense_error_and_bracket(ws, P, A, q, b, identity_P, state, e1, image, e2, mode, integral_rate):  # pragma: no cover
    """``e = Gamma zeta - Upsilon`` of a dense QP (:func:`~qpbench.core.kkt.dense_kkt_error`) at
    ``zeta = state[:size]``, then :func:`_bracket` at that ``e`` (the integral ``I =
    state[size:]`` for ``ntznn``), in one call; returns ``(bracket, e, e'e)``."""
    n, size = q.size, q.size + b.size
    e, bracket = np.empty(size), np.empty(size)
    dense_kkt_error(P, A, q, b, state[:n], state[n:size], identity_P, 1.0, e)
    integral = state[size:] if ws.model == _NTZNN else e
    return bracket, e, _bracket(ws, e, e1, image, e2, mode, integral, bracket, integral_rate)


@kernel
def _compiled_step(ws, qp, stacked, old, from_old, differences, states, four_instant, noise):  # pragma: no cover
    """One whole step of ``ntznn`` or ``znn`` (``ws``, :class:`DynamicWorkspace`) on a dense QP
    ``qp = (P, A, q, b)`` with ``P = I`` and the scheme's structure (the Jacobians ``stacked``),
    from the state ``s0`` of ``states = (s0, s1, s2)``: when ``from_old``, first ``e1`` (and
    ``e2`` for a second-order difference), the errors of the current ``zeta`` against the QPs
    ``(P, A1, q1, b1)`` of step ``k-1`` and ``(P, A2, q2, b2)`` of step ``k-2`` (``old = ((A1, q1,
    b1), (A2, q2, b2))``; else ``e1``, ``image``, ``e2`` of ``differences = (e1, image, e2, mode)``
    are given); then
    :func:`_dense_error_and_bracket` and the injected ``noise`` added to the bracket (none when
    it is empty), ``zeta_dot = Gamma^{-1} bracket`` by
    :func:`~qpbench.backends.structured.solve_structured_dense` into the head of the rate (with
    ``dI/dt = F(e)`` in its tail for ``ntznn``), then :func:`advance`. Returns ``(s_{k+1},
    bracket, e, e'e, ok)``, ``ok`` false when a ``J_i J_i'`` block is not positive definite."""
    P, A, q, b = qp
    (A1, q1, b1), (A2, q2, b2) = old
    e1, image, e2, mode = differences
    s0, s1, s2 = states
    n, size = q.size, q.size + b.size
    x, theta = s0[:n], s0[n:size]
    if from_old:
        e1 = np.empty(size)
        dense_kkt_error(P, A1, q1, b1, x, theta, True, 1.0, e1)
        image = e1
        if mode == _SECOND_ORDER:
            e2 = np.empty(size)
            dense_kkt_error(P, A2, q2, b2, x, theta, True, 1.0, e2)
        else:
            e2 = e1
    rate, new = np.empty(s0.size), np.empty(s0.size)
    bracket, e, squares = _dense_error_and_bracket(ws, P, A, q, b, True, s0, e1, image, e2, mode, rate[size:])
    for i in range(noise.size):
        bracket[i] += noise[i]
    m = ws.m
    s = (size - n) // m
    V = np.empty((s, m))
    ok = solve_structured_dense(
        ws.inverse,
        stacked,
        ws.offsets,
        bracket[:n],
        bracket[n:size].reshape((s, m)),
        rate[:n],
        V,
        rate[n:size].reshape((s, m)),
    )
    if ok:
        advance(ws.tau, rate, s0, s1, s2, four_instant, new)
    return new, bracket, e, squares, ok


@kernel
def _compiled_gradient_step(ws, P, A, q, b, identity_P, s0, s1, s2, four_instant):  # pragma: no cover
    """One whole step of ``gnn`` (gain ``gamma = ws.gain1``, :class:`DynamicWorkspace`) on a
    dense QP from the state ``s0``: ``e = Gamma zeta - Upsilon``, ``rate = -gamma Gamma F(e)``
    (``Gamma' = Gamma``), then :func:`advance`; returns ``(s_{k+1}, e, e'e)``."""
    n, size = q.size, s0.size
    e, Fe, rate, new = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    squares, _ = dense_kkt_error(P, A, q, b, s0[:n], s0[n:], identity_P, 1.0, e)
    code, a, b_ = ws.code, ws.a, ws.b
    for i in range(size):
        Fe[i] = activate(code, a, b_, e[i])
    dense_kkt_error(P, A, q, b, Fe[:n], Fe[n:], identity_P, 0.0, rate)
    gamma = ws.gain1
    for i in range(size):
        rate[i] *= -gamma
    advance(ws.tau, rate, s0, s1, s2, four_instant, new)
    return new, e, squares


@kernel
def advance(tau, rate, s0, s1, s2, four_instant, out):  # pragma: no cover
    """The discretisations of the module docstring: ``out = s0 + tau rate`` (Euler) or
    ``out = tau rate + 3/2 s0 - s1 + 1/2 s2`` (four-instant)."""
    for i in range(out.size):
        if four_instant:
            out[i] = tau * rate[i] + 1.5 * s0[i] - s1[i] + 0.5 * s2[i]
        else:
            out[i] = s0[i] + tau * rate[i]
