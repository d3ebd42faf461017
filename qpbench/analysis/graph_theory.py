"""What each graph predicts for the distributed solvers (docs/scheme.md, "The per-arm (distributed)
form").

With ``D = diag(W 1)``, ``V = diag(v)`` and ``S = (D + V)^{-1} W``:

- Jacobi rounds on ``(L + V) a = g`` (``best-response``) contract the error by
  ``rho(S) = rho((D + V)^{-1} W)`` per round, so ``rho(S)^R`` per control step with ``R`` rounds
  (on a frozen QP; the iterate is warm from the previous step). ``rho(S) < 1`` for every graph
  that reaches each arm from a pinned one: ``S`` is similar to the symmetric
  ``(D + V)^{-1/2} W (D + V)^{-1/2}``, whose eigenvalues ``lambda`` satisfy ``1 - lambda > 0``
  (``L + V`` positive definite) and ``1 + lambda > 0`` (``D + V + W`` positive definite: the
  signless Laplacian ``D + W`` is singular only on a bipartite component, which then holds a
  pinned arm).
- Gauss-Seidel along a colouring: the spectral radius of ``(D + V - W_<)^{-1} W_>`` in the
  colour order (computed).
- ``distributed-znn`` / ``-ntznn`` with the linear activation, Euler, on a frozen QP: per
  eigenvalue ``lambda`` of the symmetric ``S`` (``mu = 1 - lambda``, ``c = (1 - lambda^R) / mu``)
  the constraint error ``e_hat`` (scaled by ``(D + V)^{-1/2}``), the scaled Jacobi iterate
  ``z`` and (``ntznn``) the integral ``I_hat`` evolve by :func:`neural_mode_matrix`; the
  stationarity rows evolve as in the centralised model (``1 - tau gamma``, or the 2 x 2 of
  ``alpha, beta``). The distributed dynamics converge when the largest spectral radius of these
  matrices (:func:`neural_factor`) is below 1.
- The closed loop of ``best-response`` (the arms moving while the rounds run):
  :func:`closed_loop_factor`, the per-step spectral radius of the consensus error's dynamics
  with ``R`` warm Jacobi rounds per step, per mode of ``S``. An odd ``R`` keeps the sign of a
  negative ``lambda`` (``lambda^R < 0``: on a bipartite graph ``lambda_min = -rho``), which can
  destabilise the loop where an even ``R`` does not.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from qpbench.backends.distributed.runtime import greedy_colouring
from qpbench.core.topology import Topology


def _scaled(topology: Topology) -> np.ndarray:
    W = topology.adjacency
    d = W.sum(axis=1) + topology.pinning
    root = 1.0 / np.sqrt(d)
    return root[:, None] * W * root[None, :]


def graph_eigenvalues(topology: Topology) -> np.ndarray:
    """The eigenvalues ``lambda`` of ``(D + V)^{-1/2} W (D + V)^{-1/2}`` (those of ``S``), increasing."""
    return np.linalg.eigvalsh(_scaled(topology))


def jacobi_factor(topology: Topology) -> float:
    """``rho((D + V)^{-1} W)``, the Jacobi iteration factor per round: from every eigenvalue for
    a dense graph; for a sparse one (a large team, :func:`qpbench.model.arms.problem_topology`)
    from the two extreme eigenvalues of the scaled ``W`` alone (ARPACK's Lanczos,
    ``scipy.sparse.linalg.eigsh``, to a relative ``1e-10``), the spectrum being real."""
    if not topology.size:
        return 0.0
    if not sp.issparse(topology.adjacency):
        return float(np.max(np.abs(graph_eigenvalues(topology))))
    W = sp.csr_matrix(topology.adjacency, dtype=float)
    root = 1.0 / np.sqrt(np.asarray(W.sum(axis=1)).ravel() + np.asarray(topology.pinning, dtype=float))
    scaled = sp.diags(root) @ W @ sp.diags(root)
    if topology.size <= 2:
        return float(np.max(np.abs(np.linalg.eigvalsh(scaled.toarray()))))
    extremes = spla.eigsh(scaled, k=2, which="BE", tol=1e-10, return_eigenvectors=False)
    return float(np.max(np.abs(extremes)))


def gauss_seidel_factor(topology: Topology) -> float:
    """The spectral radius of Gauss-Seidel on ``(L + V) a = g`` in the order of
    :func:`~.runtime.greedy_colouring` (colour after colour)."""
    W = topology.adjacency
    neighbours = [tuple(int(k) for k in np.flatnonzero(W[i])) for i in range(topology.size)]
    order = [i for colour in greedy_colouring(neighbours) for i in colour]
    LV = topology.consensus[np.ix_(order, order)]
    lower = np.tril(LV)
    G = -np.linalg.solve(lower, np.triu(LV, 1))
    return float(np.max(np.abs(np.linalg.eigvals(G))))


def neural_mode_matrix(lam: float, rounds: int, tau: float, model: str, gains: tuple[float, ...]) -> np.ndarray:
    """The per-step map of one constraint mode (module docstring): state ``(z, e_hat)`` for
    ``znn`` (gain ``gamma``), ``(z, e_hat, I_hat)`` for ``ntznn`` (gains ``alpha, beta``)."""
    mu = 1.0 - lam
    lr = lam**rounds
    c = (1.0 - lr) / mu
    if model == "znn":
        (gamma,) = gains
        return np.array([[lr, -gamma * c], [tau * mu * lr, 1.0 - tau * mu * gamma * c]])
    alpha, beta = gains
    k1, k2 = alpha + beta, alpha * beta
    return np.array(
        [[lr, -k1 * c, -k2 * c], [tau * mu * lr, 1.0 - tau * mu * k1 * c, -tau * mu * k2 * c], [0.0, tau, 1.0]]
    )


def local_factor(tau: float, model: str, gains: tuple[float, ...]) -> float:
    """The spectral radius of the stationarity rows' map (as in the centralised model)."""
    if model == "znn":
        return abs(1.0 - tau * gains[0])
    alpha, beta = gains
    return float(
        np.max(np.abs(np.linalg.eigvals(np.array([[1.0 - tau * (alpha + beta), -tau * alpha * beta], [tau, 1.0]]))))
    )


def neural_factor(topology: Topology, rounds: int, tau: float, model: str, gains: tuple[float, ...]) -> float:
    """The largest per-step spectral radius over the graph's modes and the stationarity rows;
    below 1 is the convergence condition of the distributed neural dynamics (frozen QP, linear
    activation)."""
    radii = [
        float(np.max(np.abs(np.linalg.eigvals(neural_mode_matrix(lam, rounds, tau, model, gains)))))
        for lam in graph_eigenvalues(topology)
    ]
    return max([local_factor(tau, model, gains), *radii])


def centralised_neural_factor(tau: float, model: str, gains: tuple[float, ...]) -> float:
    """The same for the centralised model (every mode as with infinitely many rounds)."""
    return local_factor(tau, model, gains)


def closed_loop_mode_matrix(lam: float, rounds: int, tau: float, damping: float, stiffness: float) -> np.ndarray:
    """The closed loop of ``best-response`` in one mode of ``S`` (eigenvalue ``lambda``).

    Each arm's translated trajectory obeys ``A_i'' = a_i`` (``a_i = J_i qdd_i + Jd_i qd_i``), and
    the scheme asks ``a* = 1 rdd_d - kappa_1 delta' - kappa_2 delta`` (``delta = A - 1 r_d``: ``M``
    cancels at the fixed point). ``R`` warm Jacobi rounds per step give
    ``a_k - a*_k = S^R (a_{k-1} - a*_k)``, so with ``a~ = a - 1 rdd_d`` (``rdd_d`` slow) and the
    semi-implicit Euler step (in task space, to first order in ``tau``)::

        a~_k        = lambda^R a~_{k-1} - (1 - lambda^R) (kappa_1 delta'_k + kappa_2 delta_k)
        delta'_{k+1} = delta'_k + tau a~_k,     delta_{k+1} = delta_k + tau delta'_{k+1}

    the map of ``(delta, delta', a~_{k-1})`` returned here."""
    L = lam**rounds
    c = 1.0 - L
    a = np.array([-c * stiffness, -c * damping, L])
    velocity = np.array([0.0, 1.0, 0.0]) + tau * a
    position = np.array([1.0, 0.0, 0.0]) + tau * velocity
    return np.array([position, velocity, a])


def closed_loop_factor(topology: Topology, rounds: int, tau: float, damping: float, stiffness: float) -> float:
    """The largest spectral radius of :func:`closed_loop_mode_matrix` over the graph's modes: the
    closed loop of ``best-response`` with ``R`` Jacobi rounds per step is predicted stable when
    it is below 1 (the centralised loop's own factor, ``lambda = 0``, is the floor)."""
    return max(
        float(np.max(np.abs(np.linalg.eigvals(closed_loop_mode_matrix(lam, rounds, tau, damping, stiffness)))))
        for lam in [0.0, *graph_eigenvalues(topology)]
    )
