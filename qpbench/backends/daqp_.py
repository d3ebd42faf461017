"""DAQP (dual active set) through its workspace interface, ``daqp.Model``, set up once per run.

DAQP takes ``minimise 1/2 x'Hx + f'x  s.t.  blower <= [I; A_c] x <= bupper`` with simple bounds
first: here ``H = P``, ``f = q``, ``A_c = [A; G]`` (the equalities with sense 5, the rows
``G x <= h`` with sense 0), ``bupper = [ub; b; h]``, ``blower = [lb; b; -inf]`` (the bounds
block only when the QP has bounds; infinite entries clipped to DAQP's infinity, ``1e30``). DAQP is
dense: ``H`` and ``A_c`` are row-major arrays, kept for the run and written in place each step (the
snapshot's arrays are read-only and ``daqp.Model`` takes writable buffers).

:meth:`DAQPBackend.setup` calls ``Model.setup`` on the first QP of the run (the workspace is
allocated once: the recommended interface for sequences of similar QPs, its docstring says);
every later step passes the new data to ``Model.update`` (``H`` only when ``P`` is another
matrix than the previous step's) and calls ``Model.solve``. With ``warm_start = true`` the
update leaves out ``sense``, so that DAQP starts from the previous solve's working set; with
``false`` each update passes the initial ``sense`` again, which resets the working set (a cold
start). DAQP is single-threaded.
"""

from __future__ import annotations

from importlib.metadata import version
from typing import Any

import daqp
import numpy as np
import scipy.sparse as sp

from qpbench.backends.base import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot

#: DAQP's infinity (``DAQP_INF``): a bound at or beyond it is absent.
INFINITY = 1e30

#: DAQP's exit flags (``daqp/include/constants.h``) -> qpbench's status.
STATUS = {
    2: SOLVED,  # DAQP_EXIT_SOFT_OPTIMAL (soft constraints; qpbench gives none)
    1: SOLVED,  # DAQP_EXIT_OPTIMAL
    -1: INFEASIBLE,  # DAQP_EXIT_INFEASIBLE
    -2: FAILED,  # DAQP_EXIT_CYCLE
    -3: FAILED,  # DAQP_EXIT_UNBOUNDED
    -4: ITERATION_LIMIT,  # DAQP_EXIT_ITERLIMIT
    -5: FAILED,  # DAQP_EXIT_NONCONVEX
    -6: FAILED,  # DAQP_EXIT_OVERDETERMINED_INITIAL
    -7: FAILED,  # DAQP_EXIT_TIMELIMIT
}
REASONS = {
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "overdetermined initial working set",
    -7: "time limit",
}
SENSE_EQUALITY, SENSE_INEQUALITY = 5, 0


def _daqp_defaults() -> dict[str, Any]:
    return dict(daqp.Model().settings)


def _into(out: np.ndarray, M) -> None:
    """Write the matrix ``M`` (dense or sparse) into the dense buffer ``out``."""
    if type(M) is np.ndarray:
        out[...] = M
    elif sp.issparse(M):
        out[...] = M.toarray()
    else:
        out[...] = np.asarray(M, dtype=float)


def _key(qp: QPSnapshot) -> tuple:
    """What a run's workspace depends on: the sizes and which blocks are present."""
    A, G = qp.A, qp.G
    return (qp.q.shape, None if A is None else A.shape, None if G is None else G.shape, qp.lb is None, qp.ub is None)


class DAQPBackend(SetupOnce):
    """DAQP, workspace interface (``daqp.Model``), set up once per run, with optional warm start.

    Settings: ``warm_start`` (bool, default true) and any DAQP setting (``primal_tol``,
    ``dual_tol``, ``iter_limit``, ``eps_prox``, ...) at DAQP's defaults. ``iter_limit`` caps the
    active-set iterations of one solve: a solve stopped by it returns DAQP's iterate with status
    ``iteration-limit``. A sparse snapshot is densified into the run's buffers (DAQP is dense).
    """

    _P_source = None
    name = "daqp"
    densifies = True
    capabilities = Capabilities(inequalities=True, warm_start=True)
    DEFAULTS: dict[str, Any] = {"warm_start": True}
    iteration_setting = "iter_limit"

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | set(_daqp_defaults())

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """DAQP's own defaults (``daqp.Model().settings``), for the type check of the settings."""
        return {**_daqp_defaults(), **cls.DEFAULTS}

    def version(self) -> str:
        return f"daqp {version('daqp')}"  # (daqp has no __version__)

    def _build(self, qp: QPSnapshot) -> None:
        n, n_eq, n_ineq = qp.n, qp.n_eq, qp.n_ineq
        box = self._box = n if (qp.lb is not None or qp.ub is not None) else 0
        self._key = _key(qp)
        self._H = np.empty((n, n))
        self._f = np.empty(n)
        self._A = np.empty((n_eq + n_ineq, n))
        self._upper = np.empty(box + n_eq + n_ineq)
        self._lower = np.empty(box + n_eq + n_ineq)
        self._lower[box + n_eq :] = -INFINITY
        self._sense = np.full(box + n_eq + n_ineq, SENSE_INEQUALITY, dtype=np.int32)
        self._sense[box : box + n_eq] = SENSE_EQUALITY
        # views of the buffers, made once: each step writes through them
        self._views = (
            self._A[:n_eq],
            self._A[n_eq:],
            self._upper[box : box + n_eq],
            self._lower[box : box + n_eq],
            self._upper[box + n_eq :],
            self._upper[:box],
            self._lower[:box],
        )
        _into(self._H, qp.P)
        self._P_source = qp.P
        self._fill(qp)
        model = daqp.Model()
        model.settings = {k: v for k, v in self.settings.items() if k != "warm_start"}
        flag, _ = model.setup(self._H, self._f, self._A, self._upper, self._lower, self._sense.copy())
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed (exit flag {flag}: {REASONS.get(flag, 'unknown')})")
        self._solver = model
        self._fresh = qp
        # the update's arguments, made once (an argument passed as None still costs DAQP's update)
        self._update = {"f": self._f, "bupper": self._upper, "blower": self._lower}
        if self._A.shape[0]:  # (no rows: DAQP's update takes no empty A)
            self._update["A"] = self._A
        if not self.settings["warm_start"]:
            self._update["sense"] = self._sense

    def _fill(self, qp: QPSnapshot) -> None:
        """Write the step's ``f``, ``A_c`` and bounds into the run's buffers."""
        A_eq, A_in, b_up, b_low, h_up, ub, lb = self._views
        self._f[:] = qp.q
        A, G = qp.A, qp.G
        if A is not None:
            if type(A) is np.ndarray:
                A_eq[...] = A
            else:
                _into(A_eq, A)
            b_up[:] = b_low[:] = qp.b
        if G is not None:
            if type(G) is np.ndarray:
                A_in[...] = G
            else:
                _into(A_in, G)
            h_up[:] = qp.h
        if self._box:
            if qp.ub is not None:
                np.minimum(qp.ub, INFINITY, out=ub)
            else:
                ub[:] = INFINITY
            if qp.lb is not None:
                np.maximum(qp.lb, -INFINITY, out=lb)
            else:
                lb[:] = -INFINITY

    def prepare(self, qp: QPSnapshot):
        """The step's data written into the run's buffers (True: ``H`` changed too); None: set up
        again (other dimensions)."""
        if self._solver is None or qp is self._fresh or _key(qp) != self._key:
            return None
        new_H = qp.P is not self._P_source
        if new_H:
            _into(self._H, qp.P)
        self._fill(qp)
        return new_H

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        model = self._solver
        if prepared is None:
            self._build_unless_fresh(qp)
            model = self._solver
        else:
            # cold: the initial sense again resets the working set (DAQP reads it, never writes it)
            flag = model.update(H=self._H, **self._update) if prepared else model.update(**self._update)
            if flag < 0:
                return Solution(None, FAILED, reason=f"DAQP update failed (exit flag {flag})")
            if prepared:
                self._P_source = qp.P
        self._fresh = None
        x, _, flag, info = model.solve()
        status = STATUS.get(int(flag), FAILED)
        iterations = int(info["iterations"])
        if status == INFEASIBLE:
            return Solution(None, INFEASIBLE, iterations=iterations, reason="DAQP exit flag -1: infeasible")
        if status == FAILED:
            return Solution(
                None,
                FAILED,
                iterations=iterations,
                reason=f"DAQP exit flag {flag}: {REASONS.get(int(flag), 'unknown')}",
            )
        lam = info["lam"]  # (x and lam are new arrays at each solve: no copy needed)
        box, n_eq = self._box, qp.n_eq
        return Solution(
            x,
            status,
            y_eq=lam[box : box + n_eq] if qp.A is not None else None,
            y_ineq=lam[box + n_eq :] if qp.G is not None else None,
            y_box=lam[:box] if box else None,
            iterations=iterations,
            reason="" if status == SOLVED else "DAQP exit flag -4: iteration limit",
            extras={"resetups": self.resetups},
        )
