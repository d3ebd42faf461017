"""Scheme (10) of the paper as a time-varying QP in the joint accelerations ``x = qdd``.

Everything here follows ``SCHEME.md`` (cited by section). With ``M = (L + V) kron I_m``:

Consensus error ("The consensus error")::

    eps   = M (A - 1_s kron r_d),       A = [f_1(q_1) - h_1; ...; f_s(q_s) - h_s]
    epsd  = M (Jb qd - 1_s kron rd_d)

Equality constraint ("The equality constraint"), in m/s^2::

    A_eq = M Jb
    b_eq = M (1_s kron rdd_d - Jd qd) - (1 + vs + rho + mu) epsd - (vs + rho mu) eps

so that the closed loop obeys ``epsdd + (1 + vs + rho + mu) epsd + (vs + rho mu) eps = 0``.

Objective ("The objective"): ``minimise 1/2 x'x + c'x`` with::

    c      = gamma varrho qd + omega psi(t) hjd
    hjd    = (rho_j + mu_j) qd + rho_j mu_j (q - q_d)     (rho_j, mu_j default to rho, mu)
    psi(t) = 1 - 2 sin(pi t / T)  if t < T/6 or t > 5T/6, else 0
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .kinematics import Arm
from .paths import Path
from .qp import QPSnapshot, SchemeStructure
from .topology import Topology


@dataclass(frozen=True)
class Gains:
    """Parameters of scheme (10) (the paper's notation, Sec. III and V).

    gamma: MVN weight (dimensionless); varrho: the paper's varrho in ``qdd = -varrho qd`` (1/s);
    vs: the paper's varsigma, closed-loop gain of eq. (9) (1/s); rho, mu: deviation-feedback gains
    of eq. (7) (1/s); omega: JDF weight; jdf_rho, jdf_mu: the JDF gains of ``hjd`` (default: rho,
    mu; SCHEME.md's third choice).
    """

    gamma: float
    varrho: float
    vs: float
    rho: float
    mu: float
    omega: float
    jdf_rho: float | None = None
    jdf_mu: float | None = None

    @property
    def damping(self) -> float:
        """``1 + vs + rho + mu``, the coefficient of ``epsd`` in the closed loop (1/s)."""
        return 1.0 + self.vs + self.rho + self.mu

    @property
    def stiffness(self) -> float:
        """``vs + rho mu``, the coefficient of ``eps`` in the closed loop (1/s^2)."""
        return self.vs + self.rho * self.mu

    @property
    def jdf_gains(self) -> tuple[float, float]:
        rho = self.rho if self.jdf_rho is None else self.jdf_rho
        mu = self.mu if self.jdf_mu is None else self.jdf_mu
        return rho, mu


def psi(t: float, duration: float) -> float:
    """The JDF schedule ``psi(t)`` of eq. (8a): active in the first and last sixth of the task."""
    if t < duration / 6 or t > 5 * duration / 6:
        return 1.0 - 2.0 * math.sin(math.pi * t / duration)
    return 0.0


@dataclass
class ConsensusState:
    """``eps`` (m) and ``epsd`` (m/s), each of length ``m s``, and the per-arm ``A_i``."""

    eps: np.ndarray
    epsd: np.ndarray
    translated: np.ndarray  # (s, m): A_i = f_i(q_i) - h_i
    velocities: np.ndarray  # (s, m): J_i qd_i


class SchemeBuilder:
    """Builds the QP of scheme (10) from the live state of the arms.

    Args:
        arms: the team, in order; their joints are stacked in ``q``.
        topology: the communication graph (validated: ``L + V`` nonsingular).
        path: the command centre's desired path ``r_d(t)``.
        gains: the scheme's gains.
        duration: the task period ``T`` (s), used by ``psi``.
        q_desired: the preset configuration ``q_d`` (rad), stacked.
        matrix_format: ``"dense"``, ``"sparse"`` (CSC), or ``"auto"`` (sparse above 200 joints).
    """

    def __init__(
        self,
        arms: list[Arm],
        topology: Topology,
        path: Path,
        gains: Gains,
        duration: float,
        q_desired: np.ndarray,
        matrix_format: str = "auto",
    ) -> None:
        topology.validate()
        self.arms = arms
        self.topology = topology
        self.path = path
        self.gains = gains
        self.duration = float(duration)
        self.q_desired = np.asarray(q_desired, dtype=float)
        self.m = 3
        self.s = len(arms)
        self.sizes = [arm.nq for arm in arms]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.N = int(self.offsets[-1])
        self.consensus = topology.consensus
        if matrix_format == "auto":
            matrix_format = "sparse" if self.N > 200 else "dense"
        if matrix_format not in ("dense", "sparse"):
            raise ValueError(f"matrix_format must be dense, sparse or auto, got {matrix_format!r}")
        self.sparse = matrix_format == "sparse"
        self._M_sparse = sp.kron(sp.csr_matrix(self.consensus), sp.eye(self.m), format="csr")
        self._P = sp.eye(self.N, format="csc") if self.sparse else np.eye(self.N)
        sizes = np.array(self.sizes)
        self._groups = {int(n): np.flatnonzero(sizes == n) for n in np.unique(sizes)}
        self._slot = {int(i): (int(sizes[i]), int(np.flatnonzero(self._groups[int(sizes[i])] == i)[0]))
                      for i in range(self.s)}
        self.kinematics_ns = 0  # time spent in pinocchio, summed over build() calls
        self.assembly_ns = 0  # time spent assembling the QP from the kinematics

    def split(self, v: np.ndarray) -> list[np.ndarray]:
        """Split a stacked joint vector into per-arm pieces."""
        return [v[self.offsets[i] : self.offsets[i + 1]] for i in range(self.s)]

    def build(self, t: float, q: np.ndarray, qd: np.ndarray, step: int = 0) -> tuple[QPSnapshot, ConsensusState]:
        """The QP of the step at time ``t`` (s) and state ``(q, qd)``, and the consensus error."""
        g = self.gains
        m, s = self.m, self.s
        start = time.perf_counter_ns()
        r, rd, rdd = self.path.evaluate(t)
        translated = np.empty((s, m))
        velocities = np.empty((s, m))
        drifts = np.empty((s, m))
        stacks = {n: np.empty((len(arms), m, n)) for n, arms in self._groups.items()}
        jacobians = []
        for i, (arm, qi, qdi) in enumerate(zip(self.arms, self.split(q), self.split(qd))):
            kin = arm.evaluate(qi, qdi)
            translated[i] = kin.position - arm.h
            velocities[i] = kin.jacobian @ qdi
            drifts[i] = kin.drift
            n, slot = self._slot[i]
            stacks[n][slot] = kin.jacobian
            jacobians.append(stacks[n][slot])
        kinematics_done = time.perf_counter_ns()
        LV = self.consensus
        eps = (LV @ (translated - r)).ravel()
        epsd = (LV @ (velocities - rd)).ravel()
        b = (LV @ (rdd - drifts)).ravel() - g.damping * epsd - g.stiffness * eps
        A = self._equality_matrix(jacobians)
        jr, jm = g.jdf_gains
        hjd = (jr + jm) * qd + jr * jm * (q - self.q_desired)
        c = g.gamma * g.varrho * qd + g.omega * psi(t, self.duration) * hjd
        snapshot = QPSnapshot(
            P=self._P,
            q=c,
            A=A,
            b=b,
            t=float(t),
            step=int(step),
            q_state=q.copy(),
            qd_state=qd.copy(),
            structure=SchemeStructure(tuple(jacobians), LV, m,
                                      {n: (self._groups[n], stacks[n]) for n in stacks}),
        )
        end = time.perf_counter_ns()
        self.kinematics_ns += kinematics_done - start
        self.assembly_ns += end - kinematics_done
        return snapshot, ConsensusState(eps, epsd, translated, velocities)

    def consensus_state(self, t: float, q: np.ndarray, qd: np.ndarray) -> ConsensusState:
        """``eps``, ``epsd`` and the translated positions at a state, without building the QP."""
        r, rd, _ = self.path.evaluate(t)
        translated = np.empty((self.s, self.m))
        velocities = np.empty((self.s, self.m))
        for i, (arm, qi, qdi) in enumerate(zip(self.arms, self.split(q), self.split(qd))):
            kin = arm.evaluate(qi, qdi)
            translated[i] = kin.position - arm.h
            velocities[i] = kin.jacobian @ qdi
        LV = self.consensus
        return ConsensusState((LV @ (translated - r)).ravel(), (LV @ (velocities - rd)).ravel(), translated, velocities)

    def _equality_matrix(self, jacobians: list[np.ndarray]):
        """``A_eq = ((L + V) kron I_m) blkdiag(J_1..J_s)``: block (i, k) is ``(L+V)_ik J_k``."""
        if self.sparse:
            return (self._M_sparse @ sp.block_diag(jacobians, format="csr")).tocsc()
        m = self.m
        A = np.zeros((m * self.s, self.N))
        LV = self.consensus
        for i in range(self.s):
            for k in np.flatnonzero(LV[i]):
                A[m * i : m * (i + 1), self.offsets[k] : self.offsets[k + 1]] = LV[i, k] * jacobians[k]
        return A

    def cost_constant(self, qd: np.ndarray) -> float:
        """``gamma varrho^2 qd'qd / 2``: the constant of the paper's cost left out of the QP
        (SCHEME.md, "The objective"); add it to reported objective values."""
        return 0.5 * self.gains.gamma * self.gains.varrho**2 * float(qd @ qd)
