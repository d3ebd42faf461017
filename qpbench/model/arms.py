"""The objects a validated problem's team is made of: its arms (pinocchio models), its graph and
its initial configuration ``q(0)``, from the ``[arms]``, ``[topology]`` and ``[initial]`` sections
(:mod:`qpbench.spec.arms`, :mod:`qpbench.spec.topology`, :mod:`qpbench.spec.initial`)."""

from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp

from qpbench.core.kinematics import Arm, ArmModel, placement
from qpbench.core.topology import DENSE_TOPOLOGY_ARMS, Topology
from qpbench.spec.problem import Problem

#: Each problem's graph, made on first use (:func:`problem_topology`) and kept as long as the problem.
_TOPOLOGIES: weakref.WeakKeyDictionary[Problem, Topology] = weakref.WeakKeyDictionary()


def problem_topology(problem: Problem) -> Topology:
    """The graph of the ``[topology]`` section (``problem.spec.topology``): the graph validation
    built (sparse), made dense on first use for a team of at most :data:`DENSE_TOPOLOGY_ARMS` arms
    and kept sparse (CSR) above (an ``s x s`` array is 800 MB at 10000 arms); kept, read-only,
    shared by every instance of the problem."""
    topology = _TOPOLOGIES.get(problem)
    if topology is None:
        built = problem.spec.topology.graph_built
        W = built.adjacency
        if sp.issparse(W) and W.shape[0] > DENSE_TOPOLOGY_ARMS:
            W = sp.csr_matrix(W, dtype=float)
            W.sort_indices()
            arrays = [W.data, W.indices, W.indptr]
        else:
            W = W.toarray() if sp.issparse(W) else np.array(W, dtype=float)
            arrays = [W]
        v = np.array(built.pinning, dtype=float)
        for array in (*arrays, v):
            array.flags.writeable = False
        topology = _TOPOLOGIES[problem] = Topology(W, v)
    return topology


def build_arms(problem: Problem) -> list[Arm]:
    """The arms of ``[arms]``, each at its base; the arms of one robot share one pinocchio model
    for their one-arm computations (:class:`qpbench.core.kinematics.ArmModel`)."""
    a = problem.spec.arms
    shared = {name: ArmModel(problem.robots[name]) for name in dict.fromkeys(a.robot)}
    return [
        Arm(
            i + 1,
            problem.robots[a.robot[i]],
            placement(list(a.bases[i]), list(a.base_rpy)),
            np.array(a.h[i]),
            shared[a.robot[i]],
        )
        for i in range(a.count)
    ]


def initial_configuration(problem: Problem, arms: list[Arm]) -> np.ndarray:
    """``q(0)`` of ``problem``'s ``arms``: given, drawn around each robot's home from the problem's
    seed, or solved by inverse kinematics so that ``f_i(q_i(0)) - h_i = r_d(0)`` (SCHEME.md, "The
    objective")."""
    init = problem.spec.initial
    if init.q is not None:
        return np.concatenate([np.array(q, dtype=float) for q in init.q])
    if init.mode == "random":
        rng = np.random.default_rng(problem.seed)
        return np.concatenate([arm.home + rng.uniform(-init.spread, init.spread, arm.nq) for arm in arms])
    r0 = problem.path.position(0.0)
    return np.concatenate([arm.inverse_kinematics(r0 + arm.h) for arm in arms])
