"""The per-arm terms of scheme (10) and the agent view (docs/scheme.md, "The per-arm (distributed) form").

Row block ``i`` of ``A_eq x = b_eq`` with ``M = (L + V) kron I_m`` reads, with
``(L + V)_ii = d_i + v_i`` (``d_i = sum_k W_ik``) and ``(L + V)_ik = -W_ik``::

    (d_i + v_i) a_i - sum_k W_ik a_k = v_i rdd_d - kappa_1 epsd_i - kappa_2 eps_i,
    a_i    = J_i x_i + Jd_i qd_i                        (task-space acceleration, m/s^2)
    eps_i  = sum_k W_ik (A_i - A_k)   + v_i (A_i - r_d)    (m)
    epsd_i = sum_k W_ik (Ad_i - Ad_k) + v_i (Ad_i - rd_d)  (m/s; Ad_i = J_i qd_i)

with ``kappa_1 = 1 + vs + rho + mu`` (1/s) and ``kappa_2 = vs + rho mu`` (1/s^2). It follows from
docs/scheme.md "The equality constraint": block ``i`` of ``M (1_s kron rdd_d - Jd qd)`` is
``v_i rdd_d - (d_i + v_i) Jd_i qd_i + sum_k W_ik Jd_k qd_k`` (because
``(d_i + v_i) - sum_k W_ik = v_i``), block ``i`` of ``M Jb x`` is
``(d_i + v_i) J_i x_i - sum_k W_ik J_k x_k``, and moving the drifts to the left gives the
``a``'s; ``eps_i`` and ``epsd_i`` are block ``i`` of ``eps`` and ``epsd`` the same way. So arm
``i`` needs its own state and kinematics, its neighbours' ``A_k``, ``Ad_k`` and ``a_k``, and
``r_d, rd_d, rdd_d`` only when ``v_i = 1``. The cost ``1/2 x'x + c'x`` is separable: arm ``i``
owns ``c_i``.

:class:`LocalTerms` is what the builder's pass already computed, for the whole team (the
"sensors" of all arms); :func:`agent_view` cuts arm ``i``'s :class:`AgentView` out of it, and is
the only code that reads team-wide data: an agent is handed its view and its inbox, nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from qpbench.core.channel import ChannelSettings


@dataclass(frozen=True)
class LocalTerms:
    """The per-arm terms of one step, for the whole team (built by the scheme's builder).

    ``translated`` ``A_i = f_i - h_i`` (m), ``velocities`` ``Ad_i = J_i qd_i`` (m/s), ``drifts``
    ``Jd_i qd_i`` (m/s^2), each ``(s, m)``; the command centre's ``desired`` ``r_d`` (m),
    ``rate`` ``rd_d`` (m/s), ``acceleration`` ``rdd_d`` (m/s^2); ``adjacency`` ``W`` and
    ``pinning`` ``v``; ``damping`` ``kappa_1`` (1/s) and ``stiffness`` ``kappa_2`` (1/s^2); the
    problem's ``[communication]`` channel (:class:`qpbench.core.channel.ChannelSettings`, or None),
    by which a distributed backend checks it was created for this problem.
    """

    translated: np.ndarray
    velocities: np.ndarray
    drifts: np.ndarray
    desired: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray
    adjacency: np.ndarray
    pinning: np.ndarray
    damping: float
    stiffness: float
    communication: ChannelSettings | None = None


@dataclass(frozen=True)
class Command:
    """What the command centre tells a pinned arm: ``r_d`` (m), ``rd_d`` (m/s), ``rdd_d`` (m/s^2)."""

    desired: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True)
class AgentView:
    """Arm ``i``'s local data at one step (0-based ``index``).

    Its own ``position`` ``A_i`` (m), ``velocity`` ``Ad_i`` (m/s), ``drift`` ``Jd_i qd_i``
    (m/s^2), ``jacobian`` ``J_i`` (m x n_i, m/rad) and ``cost`` ``c_i`` (rad/s^2, its block of
    ``c``); its ``neighbours`` (0-based) with the ``weights`` ``W_ik``, ``degree`` ``d_i`` and
    ``pinned`` ``v_i``; the gains ``damping`` ``kappa_1`` and ``stiffness`` ``kappa_2``; and
    ``command`` (:class:`Command`) only when ``v_i > 0`` (None otherwise: an unpinned arm never
    sees ``r_d``).
    """

    index: int
    position: np.ndarray
    velocity: np.ndarray
    drift: np.ndarray
    jacobian: np.ndarray
    cost: np.ndarray
    neighbours: tuple[int, ...]
    weights: np.ndarray
    degree: float
    pinned: float
    damping: float
    stiffness: float
    command: Command | None

    @property
    def diagonal(self) -> float:
        """``d_i + v_i``, the diagonal of ``L + V`` at ``i``."""
        return self.degree + self.pinned

    def consensus_errors(self, positions: np.ndarray, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``eps_i`` (m) and ``epsd_i`` (m/s) from the neighbours' ``A_k`` and ``Ad_k`` (rows in
        the order of :attr:`neighbours`)."""
        w = self.weights
        eps = w.sum() * self.position - w @ positions
        epsd = w.sum() * self.velocity - w @ velocities
        if self.command is not None:
            eps = eps + self.pinned * (self.position - self.command.desired)
            epsd = epsd + self.pinned * (self.velocity - self.command.rate)
        return eps, epsd

    def offset(self, eps: np.ndarray, epsd: np.ndarray) -> np.ndarray:
        """``g_i = v_i rdd_d - kappa_1 epsd_i - kappa_2 eps_i`` (m/s^2), the right-hand side of
        row block ``i``."""
        g = -self.damping * epsd - self.stiffness * eps
        if self.command is not None:
            g = g + self.pinned * self.command.acceleration
        return g


def neighbourhoods(adjacency: np.ndarray) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """Per arm, its neighbours (0-based, increasing) and the weights ``W_ik`` to them
    (``adjacency`` dense, or sparse: read row by row from its CSR form, no ``s x s`` array)."""
    out = []
    if sp.issparse(adjacency):
        W = sp.csr_matrix(adjacency)
        W.sort_indices()
        for i in range(W.shape[0]):
            cols = W.indices[W.indptr[i] : W.indptr[i + 1]]
            vals = W.data[W.indptr[i] : W.indptr[i + 1]]
            keep = (vals != 0) & (cols != i)
            out.append((tuple(int(k) for k in cols[keep]), np.array(vals[keep], dtype=float)))
        return out
    for i in range(adjacency.shape[0]):
        nbrs = tuple(int(k) for k in np.flatnonzero(adjacency[i] != 0) if k != i)
        out.append((nbrs, np.array([adjacency[i, k] for k in nbrs], dtype=float)))
    return out


def agent_view(
    terms: LocalTerms,
    jacobian: np.ndarray,
    cost: np.ndarray,
    index: int,
    neighbourhood: tuple[tuple[int, ...], np.ndarray] | None = None,
) -> AgentView:
    """Arm ``index``'s view: row ``index`` of the team's terms, its own ``J_i`` and ``c_i``, its
    row of ``W`` (neighbours only) and the command only when it is pinned. Nothing of another
    arm is read (``neighbourhood`` may be given precomputed from :func:`neighbourhoods`)."""
    i = index
    if neighbourhood is None and sp.issparse(terms.adjacency):
        row = sp.csr_matrix(terms.adjacency[[i]])
        row.sort_indices()
        keep = (row.data != 0) & (row.indices != i)
        nbrs, weights = tuple(int(k) for k in row.indices[keep]), np.array(row.data[keep], dtype=float)
    elif neighbourhood is None:
        row = terms.adjacency[i]
        nbrs = tuple(int(k) for k in np.flatnonzero(row != 0) if k != i)
        weights = np.array([row[k] for k in nbrs], dtype=float)
    else:
        nbrs, weights = neighbourhood
    pinned = float(terms.pinning[i])
    command = Command(terms.desired, terms.rate, terms.acceleration) if pinned > 0 else None
    return AgentView(
        i,
        terms.translated[i],
        terms.velocities[i],
        terms.drifts[i],
        jacobian,
        cost,
        nbrs,
        weights,
        float(weights.sum()),
        pinned,
        terms.damping,
        terms.stiffness,
        command,
    )


def team_views(qp) -> list[AgentView]:
    """Every arm's view of a snapshot built by the scheme's builder (``qp.structure.local``)."""
    st = qp.structure
    if st is None or st.local is None:
        raise ValueError("the QP carries no per-arm terms: build it with qpbench's SchemeBuilder")
    terms = st.local
    hoods = neighbourhoods(terms.adjacency)
    off = st.offsets
    return [agent_view(terms, J, qp.q[off[i] : off[i + 1]], i, hoods[i]) for i, J in enumerate(st.jacobians)]
