"""The QP of one control step, and its conversion to and from :class:`qpsolvers.Problem`.

A snapshot is the quadratic program

    minimise    1/2 x' P x + q' x
    subject to  A x = b,   G x <= h,   lb <= x <= ub

exported at step ``step`` (time ``t``, seconds) together with the robot state ``(q, qd)`` it was
built from and, optionally, the structure a backend may exploit. Matrices are either dense
``numpy`` arrays or ``scipy.sparse`` CSC matrices; nothing here densifies them.
"""

from __future__ import annotations

import operator
import zlib
from dataclasses import dataclass, field

import numpy as np
import qpsolvers
import scipy.sparse as sp

from qpbench.core._jit import kernel, read_only, reduction_kernel
from qpbench.core.structure import (  # noqa: F401 (their old import path)
    SchemeStructure,
    arm_groups,
    consensus_arrays,
    equality_pattern,
)

Matrix = np.ndarray | sp.spmatrix | sp.sparray


@dataclass
class QPSnapshot:
    """The quadratic program of one control step.

    Attributes:
        P, q: objective ``1/2 x'Px + q'x`` (for scheme (10), ``P = I`` and ``q = c``).
        A, b: equality constraints ``A x = b`` (``None`` when absent).
        G, h: inequality constraints ``G x <= h`` (``None`` when absent).
        lb, ub: bounds ``lb <= x <= ub`` (``None`` when absent).
        t: time of the step (s); ``step``: its index.
        q_state, qd_state: joint angles (rad) and velocities (rad/s) the QP was built from.
        structure: structure a backend may exploit, or ``None``.
    """

    P: Matrix
    q: np.ndarray
    A: Matrix | None = None
    b: np.ndarray | None = None
    G: Matrix | None = None
    h: np.ndarray | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    t: float = 0.0
    step: int = 0
    q_state: np.ndarray | None = None
    qd_state: np.ndarray | None = None
    structure: SchemeStructure | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        """Number of decision variables."""
        return int(self.q.shape[0])

    @property
    def n_eq(self) -> int:
        """Number of equality constraints."""
        return 0 if self.A is None else int(self.A.shape[0])

    @property
    def n_ineq(self) -> int:
        """Number of inequality constraints (bounds not included)."""
        return 0 if self.G is None else int(self.G.shape[0])

    @property
    def has_inequalities(self) -> bool:
        """True when the QP has inequalities or bounds."""
        return self.G is not None or self.lb is not None or self.ub is not None

    @property
    def is_sparse(self) -> bool:
        return sp.issparse(self.P) or (self.A is not None and sp.issparse(self.A))

    def to_qpsolvers(self) -> qpsolvers.Problem:
        """The same QP as a :class:`qpsolvers.Problem` (matrices are passed as they are)."""
        return qpsolvers.Problem(
            P=_as_csc_or_dense(self.P),
            q=self.q,
            G=_as_csc_or_dense(self.G),
            h=self.h,
            A=_as_csc_or_dense(self.A),
            b=self.b,
            lb=self.lb,
            ub=self.ub,
        )

    @classmethod
    def from_qpsolvers(
        cls,
        problem: qpsolvers.Problem,
        *,
        t: float = 0.0,
        step: int = 0,
        q_state: np.ndarray | None = None,
        qd_state: np.ndarray | None = None,
        structure: SchemeStructure | None = None,
    ) -> QPSnapshot:
        """Wrap a :class:`qpsolvers.Problem`; ``to_qpsolvers`` gives it back unchanged."""
        return cls(
            P=problem.P,
            q=problem.q,
            A=problem.A,
            b=problem.b,
            G=problem.G,
            h=problem.h,
            lb=problem.lb,
            ub=problem.ub,
            t=t,
            step=step,
            q_state=q_state,
            qd_state=qd_state,
            structure=structure,
        )

    def dense(self) -> QPSnapshot:
        """A copy with every matrix dense (for export in the ``qpsolvers.Problem.save`` format)."""
        return QPSnapshot(
            P=dense(self.P, copy=True),
            q=self.q.copy(),
            A=dense(self.A, copy=True),
            b=None if self.b is None else self.b.copy(),
            G=dense(self.G, copy=True),
            h=None if self.h is None else self.h.copy(),
            lb=None if self.lb is None else self.lb.copy(),
            ub=None if self.ub is None else self.ub.copy(),
            t=self.t,
            step=self.step,
            q_state=self.q_state,
            qd_state=self.qd_state,
            structure=self.structure,
        )

    def problems(self) -> str | None:
        """What is malformed about this QP (mismatched shapes, NaN or inf in the data), or None.

        Bounds may be infinite; nothing else may be.
        """
        P, q, A, b = self.P, self.q, self.A, self.b
        if (
            type(P) is np.ndarray
            and type(q) is np.ndarray
            and type(A) is np.ndarray
            and type(b) is np.ndarray
            and self.G is None
            and self.h is None
            and self.lb is None
            and self.ub is None
        ):
            # The closed loop's case, checked in one compiled pass (the general code below says
            # what is wrong).
            n = q.shape[0] if q.ndim == 1 else -1
            if (
                n >= 0
                and P.shape == (n, n)
                and A.ndim == 2
                and A.shape[1] == n
                and b.shape == (A.shape[0],)
                and P.dtype == q.dtype == A.dtype == b.dtype == np.float64
                and _finite_qp(read_only(P), read_only(q), read_only(A), read_only(b))  # (one compilation)
            ):
                return None
        for name in ("P", "q", "A", "b", "G", "h", "lb", "ub"):  # (a snapshot made by hand, from lists)
            value = getattr(self, name)
            if value is not None and not (isinstance(value, np.ndarray) or sp.issparse(value)):
                return f"{name} is a {type(value).__name__}, not a numpy array or a scipy sparse matrix"
        n = q.shape[0] if q.ndim == 1 else -1
        if n < 0:
            return f"q must be a vector, got shape {q.shape}"
        if P.shape != (n, n):
            return f"P has shape {P.shape}, expected ({n}, {n})"
        pairs = (("A", "b", A, b), ("G", "h", self.G, self.h))
        for mname, vname, M, v in pairs:
            if (M is None) != (v is None):
                return f"{mname} and {vname} must be given together"
            if M is not None and (M.shape[1] != n or v.shape != (M.shape[0],)):
                return f"{mname} has shape {M.shape} and {vname} {v.shape}; expected (k, {n}) and (k,)"
        for vname, v in (("lb", self.lb), ("ub", self.ub)):
            if v is not None and v.shape != (n,):
                return f"{vname} has shape {v.shape}, expected ({n},)"
        for name in ("P", "q", "A", "b", "G", "h"):
            value = getattr(self, name)
            if value is None:
                continue
            data = value.data if sp.issparse(value) else np.asarray(value)
            if not all_finite(data):
                return f"{name} has NaN or inf entries"
        for name in ("lb", "ub"):
            value = getattr(self, name)
            if value is not None and np.any(np.isnan(value)):
                return f"{name} has NaN entries"
        return None

    def arrays(self) -> list[np.ndarray]:
        """Every array a backend is handed with this snapshot: the QP's data (sparse matrices by
        their ``data``, ``indices`` and ``indptr``), the state and the structure."""
        out: list[np.ndarray] = []
        ndarray = np.ndarray
        for value in (self.P, self.q, self.A, self.b, self.G, self.h, self.lb, self.ub, self.q_state, self.qd_state):
            if type(value) is ndarray:
                out.append(value)
            elif value is not None and sp.issparse(value):
                out += [value.data, value.indices, value.indptr]
        structure = self.structure
        if structure is not None:
            out += consensus_arrays(structure.consensus)
            if structure.flat is not None:
                out.append(structure.flat)
            for members, stack in structure.groups.values():
                out += [members, stack]
        return out

    def freeze(self, shared_ids: frozenset[int] | None = None) -> QPSnapshot:
        """Make every array of the snapshot read-only, so that a backend that writes into what
        it is handed fails (numpy raises), and remember which arrays they are, so that one that
        makes them writable again or swaps a field is found out (:meth:`tampered`). Returns the
        snapshot. A solver that needs writable arrays copies them in its ``prepare``.

        ``shared_ids``: the ids of the arrays a builder shares between its snapshots, when it
        knows them (:meth:`qpbench.model.scheme.SchemeBuilder.build`; found here otherwise)."""
        arrays = self.arrays()
        for array in arrays:
            array.setflags(write=False)
        skip = self._shared_ids() if shared_ids is None else shared_ids
        self._frozen = (self.identity(), arrays, [array for array in arrays if id(array) not in skip])
        return self

    def freeze_known(self, shared: list[np.ndarray], own: list[np.ndarray]) -> QPSnapshot:
        """:meth:`freeze` for a builder that knows the snapshot's arrays, without walking it:
        ``shared`` the arrays it shares between its snapshots and ``own`` the step's own, which
        together must be :meth:`arrays` (in any order; the tests check that they are). Returns
        the snapshot."""
        for array in shared:
            array.setflags(write=False)
        for array in own:
            array.setflags(write=False)
        self._frozen = (self.identity(), [*shared, *own], own)
        return self

    def __getstate__(self) -> dict:
        """Pickled without what :meth:`freeze` recorded (the ids of this process's objects, which
        another process's copy would read as replaced fields): only whether it was frozen, so
        that the copy is frozen again when it is loaded (:meth:`__setstate__`)."""
        state = dict(self.__dict__)
        state["_frozen"] = state.get("_frozen") is not None
        state.pop("_block", None)  # (the builder's memory, not the copy's)
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        frozen = state.pop("_frozen", False)
        self.__dict__.update(state)
        if frozen:
            self.freeze()

    @property
    def block(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(view, layout)`` when every array of the snapshot but those its builder shares is a
        view of one read-only block (:class:`qpbench.model.scheme.SchemeBuilder`'s dense
        snapshots): ``view`` the whole block and ``layout`` the int64 offsets of ``q``, ``A``,
        ``b`` (then the state and the Jacobians, the block's size, ``A``'s rows and columns), so
        that the closed loop checks the whole step's data in one compiled pass
        (:func:`qpbench.core.kkt.guard_pass`); None otherwise (then :meth:`content`)."""
        return self.__dict__.get("_block")

    @property
    def frozen(self) -> bool:
        return getattr(self, "_frozen", None) is not None

    def digest(self, shared: bool = True) -> int:
        """CRC-32 of the bytes of every array of :meth:`arrays`, with their sizes: it changes
        when any value, size or array of the snapshot does (content check of a whole sequence,
        :meth:`qpbench.engine.replay.ReferenceSequence.verify`). ``shared = False`` leaves out the
        arrays a builder shares between its snapshots (``P``, ``L + V``, the arm groups), which
        :meth:`qpbench.model.scheme.SchemeBuilder.shared_digest` checks once per rollout (the
        closed loop checks the others each step by their bytes, :meth:`content`)."""
        arrays = self.arrays() if shared else self._own_arrays()
        crc = 0
        for array in arrays:
            crc = zlib.crc32(array if array.flags.c_contiguous else np.ascontiguousarray(array), crc)
        return crc

    def content(self) -> bytes:
        """The bytes of the arrays :meth:`digest` with ``shared = False`` reads (each array's
        bytes in turn, C order): the closed loop's per-step check that a solve left the QP as it
        was, comparing these bytes before and after (a copy of a few kB, cheaper than a CRC, and
        exact)."""
        return b"".join([array.tobytes() for array in self._own_arrays()])

    def _own_arrays(self) -> list[np.ndarray]:
        """The arrays of :meth:`arrays` but those a builder shares between its snapshots (the
        list kept by :meth:`freeze`)."""
        frozen = getattr(self, "_frozen", None)
        if frozen is not None and len(frozen) > 2:
            return frozen[2]
        skip = self._shared_ids()
        return [array for array in self.arrays() if id(array) not in skip]

    def _shared_ids(self) -> set[int]:
        ids = {id(self.P)}
        if sp.issparse(self.P):
            ids |= {id(self.P.data), id(self.P.indices), id(self.P.indptr)}
        if self.structure is not None:
            ids.add(id(self.structure.consensus))
            ids |= {id(a) for a in consensus_arrays(self.structure.consensus)}
            ids |= {id(members) for members, _ in self.structure.groups.values()}
        return ids

    def tampered(self) -> str | None:
        """None when the snapshot is as :meth:`freeze` left it (or was never frozen); otherwise
        what changed: a field given another array, or an array made writable again. (A change
        of content made through memory a solver reached around numpy shows in :meth:`digest`.)"""
        frozen = getattr(self, "_frozen", None)
        if frozen is None:
            return None
        identity, arrays = frozen[0], frozen[1]
        if self.identity() != identity:
            return "a field of the QP snapshot was replaced"
        if any(map(_writeable, arrays)):
            return "an array of the QP snapshot was made writable again (the QP's arrays are read-only)"
        return None

    def identity(self) -> tuple[int, ...]:
        """The ids of the objects in the snapshot's fields (the QP, the state, the structure)."""
        return tuple(map(id, _FIELDS(self)))

    def without_structure(self) -> QPSnapshot:
        """The same QP without :attr:`structure` (its arrays shared, not copied; read-only like this
        one's when this one is frozen): what a backend that does not declare
        ``capabilities.structure`` is handed (:class:`qpbench.backends.Capabilities`)."""
        structure = self.structure
        if structure is None:
            return self
        plain = object.__new__(QPSnapshot)  # (per step in the closed loop: no copy, no new freeze)
        fields = plain.__dict__
        fields.update(self.__dict__)
        fields["structure"] = None
        frozen = fields.get("_frozen")
        if frozen is not None:
            if isinstance(frozen, tuple) and len(frozen) == 3:  # freeze's record, less the structure's arrays
                skip = {id(structure.consensus), id(structure.flat)}
                skip.update(id(a) for a in consensus_arrays(structure.consensus))
                skip.update(id(a) for pair in structure.groups.values() for a in pair)
                fields["_frozen"] = (
                    plain.identity(),
                    [a for a in frozen[1] if id(a) not in skip],
                    [a for a in frozen[2] if id(a) not in skip],
                )
            else:
                fields["_frozen"] = None
                plain.freeze()
        return plain

    def equality_residual(self, x: np.ndarray) -> float:
        """``||A x - b||_inf`` (units of ``b``), 0 when there are no equalities."""
        if self.A is None:
            return 0.0
        return float(np.max(np.abs(self.A @ x - self.b)))


#: the fields of a snapshot whose objects :meth:`QPSnapshot.tampered` checks by identity
_FIELDS = operator.attrgetter("P", "q", "A", "b", "G", "h", "lb", "ub", "q_state", "qd_state", "structure")
_writeable = operator.attrgetter("flags.writeable")


def all_finite(values: np.ndarray) -> bool:
    """True when no entry of a numeric array is NaN or inf (one compiled pass for float64 and
    float32)."""
    values = np.asarray(values)
    if values.dtype is not _FLOAT64 and values.dtype is not _FLOAT32:  # (the builtin dtype objects)
        return bool(np.all(np.isfinite(values)))
    return bool(_finite(read_only(values.reshape(-1))))  # (read-only: one compilation for every caller)


_FLOAT64, _FLOAT32 = np.dtype(np.float64), np.dtype(np.float32)


@kernel
def _finite_qp(P, q, A, b):  # pragma: no cover
    """:func:`_finite` of the four arrays of an equality-constrained QP, in one call."""
    return _finite(P.ravel()) and _finite(q) and _finite(A.ravel()) and _finite(b)


@kernel
def finite_vectors(x, y):  # pragma: no cover
    """True when no entry of the float64 vectors ``x`` and ``y`` is NaN or inf (:func:`_finite`
    of each, in one call: a solution's primal and duals)."""
    return _finite(x) and _finite(y)


@reduction_kernel
def _finite(flat):  # pragma: no cover
    """``sum(v * 0) == 0``: ``v * 0`` is 0 for a finite ``v`` and NaN for NaN or inf, in any
    order (so the sum is vectorised), and the sum has no branch to stop the loop."""
    acc = 0.0
    for i in range(flat.size):  # (an indexed loop: numba's array iterator is not vectorised)
        acc += flat[i] * 0.0
    return acc == 0.0


def _as_csc_or_dense(M: Matrix | None) -> Matrix | None:
    if M is None:
        return None
    if sp.issparse(M):
        return sp.csc_matrix(M)
    return np.asarray(M)


def dense(M: Matrix | None, copy: bool = False) -> np.ndarray | None:
    """``M`` as a dense float array (None stays None); a copy when ``copy`` or when ``M`` is sparse."""
    if type(M) is np.ndarray and M.dtype == np.float64 and not copy:
        return M
    if M is None:
        return None
    if sp.issparse(M):
        return M.toarray()
    return np.array(M, dtype=float) if copy else np.asarray(M, dtype=float)


def csc(M: Matrix | None) -> sp.csc_matrix | None:
    """``M`` as a CSC matrix (None stays None)."""
    return None if M is None else sp.csc_matrix(M)
