"""Scheme (10) as built by SchemeBuilder, checked against docs/scheme.md's formulas computed afresh."""

import ctypes
import dataclasses
import math
import pickle

import numpy as np
import pytest
import scipy.linalg as la
from shared import MIXED

from qpbench.backends import create_backend
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.model.scheme import psi
from qpbench.spec.problem import load_problem


def random_state(inst, seed):
    rng = np.random.default_rng(seed)
    return inst.q0 + rng.uniform(-0.2, 0.2, inst.q0.size), rng.uniform(-0.5, 0.5, inst.q0.size)


def test_psi_schedule():
    T = 20.0
    assert psi(0.0, T) == 1.0
    assert psi(T / 6 - 1e-9, T) == pytest.approx(0.0, abs=1e-8)  # 1 - 2 sin(pi/6) = 0: continuous
    assert psi(T / 2, T) == 0.0
    assert psi(T, T) == pytest.approx(1.0)
    assert psi(5 * T / 6 + 1e-9, T) == pytest.approx(0.0, abs=1e-8)


@pytest.mark.parametrize("t", [0.0, 1.0, 7.5, 18.0])
def test_snapshot_matches_scheme_formulas(pentagram, t):
    problem, inst = pentagram
    b = inst.builder
    g = problem.gains
    q, qd = random_state(inst, int(t * 10))
    qp, cs = b.build(t, q, qd, 3)
    LV = problem_topology(problem).consensus
    M = np.kron(LV, np.eye(3))
    kins = [arm.evaluate(qi, qdi) for arm, qi, qdi in zip(inst.arms, b.split(q), b.split(qd))]
    Jb = la.block_diag(*[k.jacobian for k in kins])
    A_i = np.concatenate([k.position - arm.h for k, arm in zip(kins, inst.arms)])
    Jd_qd = np.concatenate([k.drift for k in kins])
    r, rd, rdd = problem.path.evaluate(t)
    ones = np.ones(len(inst.arms))
    eps = M @ (A_i - np.kron(ones, r))
    epsd = M @ (Jb @ qd - np.kron(ones, rd))
    k1, k0 = 1 + g.vs + g.rho + g.mu, g.vs + g.rho * g.mu
    np.testing.assert_allclose(cs.eps, eps, atol=1e-14)
    errors = np.linalg.norm(A_i.reshape(-1, 3) - r, axis=1)
    assert cs.worst_error == pytest.approx(errors.max(), rel=1e-12)
    np.testing.assert_allclose(cs.epsd, epsd, atol=1e-13)
    np.testing.assert_allclose(qp.A, M @ Jb, atol=1e-14)
    np.testing.assert_allclose(qp.b, M @ (np.kron(ones, rdd) - Jd_qd) - k1 * epsd - k0 * eps, rtol=1e-12, atol=1e-10)
    hjd = (g.rho + g.mu) * qd + g.rho * g.mu * (q - b.q_desired)
    c = g.gamma * g.varrho * qd + g.omega * psi(t, problem.duration) * hjd
    np.testing.assert_allclose(qp.q, c, atol=1e-12)
    np.testing.assert_array_equal(qp.P, np.eye(b.N))
    assert qp.t == t and qp.step == 3
    np.testing.assert_array_equal(qp.q_state, q)
    # The structure carried for backends reproduces A.
    st = qp.structure
    np.testing.assert_allclose(np.kron(st.consensus, np.eye(3)) @ la.block_diag(*st.jacobians), qp.A, atol=1e-14)
    # The exact solution puts the consensus error on the closed loop of docs/scheme.md:
    # epsdd = M (Jb x + Jd qd - 1 kron rdd) = -(1 + vs + rho + mu) epsd - (vs + rho mu) eps.
    x = create_backend("exact").solve(qp).x
    epsdd = M @ (Jb @ x + Jd_qd - np.kron(ones, rdd))
    np.testing.assert_allclose(epsdd, -k1 * epsd - k0 * eps, rtol=1e-9, atol=1e-8)


def test_exact_solution_is_the_equilibrium_of_eq_12(pentagram):
    """x* = -c + A'(AA')^{-1}(b + A c) solves Gamma zeta = Upsilon (docs/scheme.md, "The equilibrium")."""
    _, inst = pentagram
    q, qd = random_state(inst, 5)
    qp, _ = inst.builder.build(2.0, q, qd)
    A, b, c = qp.A, qp.b, qp.q
    closed_form = -c + A.T @ np.linalg.solve(A @ A.T, b + A @ c)
    n, p = A.shape[1], A.shape[0]
    Gamma = np.block([[np.eye(n), A.T], [A, np.zeros((p, p))]])
    zeta = np.linalg.solve(Gamma, np.concatenate([-c, b]))
    sol = create_backend("exact").solve(qp)
    scale = np.abs(closed_form).max()
    np.testing.assert_allclose(sol.x, closed_form, atol=1e-10 * scale)
    np.testing.assert_allclose(zeta[:n], closed_form, atol=1e-10 * scale)
    np.testing.assert_allclose(sol.y_eq, zeta[n:], atol=1e-10 * np.abs(zeta[n:]).max())


def test_sparse_and_dense_builds_agree():
    dense = instantiate(load_problem("pentagram", ['simulation.matrix_format="dense"']))
    sparse = instantiate(load_problem("pentagram", ['simulation.matrix_format="sparse"']))
    q, qd = random_state(dense, 11)
    qd_, _ = dense.builder.build(0.5, q, qd)
    qs_, _ = sparse.builder.build(0.5, q, qd)
    assert not qd_.is_sparse and qs_.is_sparse
    np.testing.assert_allclose(qs_.A.toarray(), qd_.A, atol=0)
    np.testing.assert_allclose(qs_.P.toarray(), qd_.P, atol=0)
    np.testing.assert_array_equal(qs_.b, qd_.b)
    x_sparse = create_backend("exact").solve(qs_).x
    x_dense = create_backend("exact").solve(qd_).x
    np.testing.assert_allclose(x_sparse, x_dense, rtol=1e-12, atol=1e-12)


def test_cost_constant_is_the_dropped_term(pentagram):
    problem, inst = pentagram
    qd = np.full(inst.builder.N, 0.1)
    g = problem.gains
    assert inst.builder.cost_constant(qd) == pytest.approx(0.5 * g.gamma * g.varrho**2 * 0.01 * inst.builder.N)
    assert math.isfinite(inst.builder.cost_constant(qd))


def test_the_local_terms_are_made_when_read_and_survive_pickling(pentagram, monkeypatch):
    """The per-arm terms of a snapshot (read only by the distributed backends) are made from the
    step's pass when first read, then kept; a pickled snapshot carries them, not the builder."""
    _, inst = pentagram
    builder = inst.builder
    made = []
    real = builder._local_terms
    monkeypatch.setattr(builder, "_local_terms", lambda cs: made.append(cs) or real(cs))
    qp, cs = builder.build(0.4, inst.q0, inst.qd0, 3)
    assert made == []
    local = qp.structure.local
    assert made == [cs] and qp.structure.local is local  # made once
    np.testing.assert_array_equal(local.translated, cs.translated)
    np.testing.assert_array_equal(local.drifts, cs.drifts)
    np.testing.assert_array_equal(local.rate, cs.desired_rates[0])
    assert local.damping == builder.gains.damping and local.adjacency is builder.topology.adjacency
    other, _ = builder.build(0.5, inst.q0, inst.qd0, 4)
    blob = pickle.dumps(other)
    assert len(made) == 2  # pickling made the second snapshot's terms
    back = pickle.loads(blob).structure.local
    np.testing.assert_array_equal(back.velocities, other.structure.local.velocities)
    assert dataclasses.replace(other.structure, local=None).local is None


@pytest.mark.parametrize("field", ["q", "A", "b", "qd_state"])
def test_the_closed_loop_content_check_sees_a_native_write(pentagram, field):
    """QPSnapshot.content (the closed loop's per-step check) covers the step's own arrays, not
    those the builder shares, and changes when one entry is changed around the read-only flags."""
    _, inst = pentagram
    qp, _ = inst.builder.build(0.2, inst.q0, inst.qd0, 1)
    own = qp._own_arrays()
    assert not any(a is qp.P or a is qp.structure.consensus for a in own)
    before = qp.content()
    assert len(before) == sum(a.nbytes for a in own)
    array = getattr(qp, field)
    original = array.copy()
    changed = original.copy()
    changed.reshape(-1)[-1] += 1.0
    ctypes.memmove(array.ctypes.data, changed.ctypes.data, changed.nbytes)
    try:
        assert qp.content() != before
    finally:
        ctypes.memmove(array.ctypes.data, original.ctypes.data, original.nbytes)
    assert qp.content() == before


@pytest.mark.parametrize("structured", [True, False])
@pytest.mark.parametrize("variant", ["pentagram", "mixed-team", "sparse"])
def test_a_built_snapshot_is_frozen_as_freeze_would_freeze_it(variant, structured):
    """The builder freezes its snapshots from the arrays it knows (QPSnapshot.freeze_known): the
    same arrays, read-only, and the same own arrays in the same order (what the content check
    compares) as QPSnapshot.freeze finds by walking the snapshot; without structure, the snapshot
    is the structured one's QP (without_structure)."""
    overrides = {
        "pentagram": [],
        "mixed-team": MIXED,  # (tests/core/test_team_kinematics.py: UR5 and three-axis arms)
        "sparse": ['simulation.matrix_format="sparse"'],
    }[variant]
    problem = load_problem("swarm" if variant == "mixed-team" else "pentagram", overrides)
    builder = instantiate(problem).builder
    inst = instantiate(problem)
    qp, _ = builder.build(0.3, inst.q0, inst.qd0 + 0.1, 3, structured=structured)
    assert (qp.structure is not None) == structured
    identity, arrays, own = qp._frozen
    walked = dataclasses.replace(qp)  # the same fields, not frozen: freeze walks them
    walked.freeze(builder._shared_ids)
    assert sorted(map(id, arrays)) == sorted(map(id, walked._frozen[1]))
    assert [id(a) for a in own] == [id(a) for a in walked._frozen[2]]
    assert identity == walked._frozen[0]
    assert not any(a.flags.writeable for a in arrays)
    assert qp.tampered() is None
    plain = builder.build(0.3, inst.q0, inst.qd0 + 0.1, 3)[0].without_structure()
    for name in ("P", "q", "A", "b", "q_state", "qd_state"):
        left, right = getattr(qp, name), getattr(plain, name)
        left, right = (left.toarray(), right.toarray()) if hasattr(left, "toarray") else (left, right)
        np.testing.assert_array_equal(left, right)
    if not structured:
        assert qp.content() == plain.content()


def test_a_pickled_snapshot_is_frozen_again_not_tampered(pentagram):
    """A frozen snapshot sent to another process (pickled) is not read as tampered there: it is
    frozen again on loading, its arrays read-only, its content and the check's arrays the same;
    an unfrozen one stays unfrozen."""
    _, inst = pentagram
    for structured in (True, False):
        qp, _ = inst.builder.build(0.4, inst.q0, inst.qd0, 2, structured=structured)
        back = pickle.loads(pickle.dumps(qp))
        assert back.frozen and back.tampered() is None
        assert not any(a.flags.writeable for a in back.arrays())
        assert back.content() == qp.content() and back.digest() == qp.digest()
        back.q.setflags(write=True)
        assert back.tampered() is not None  # the check still works on the copy
    plain = pickle.loads(pickle.dumps(dataclasses.replace(qp)))
    assert not plain.frozen and plain.tampered() is None
