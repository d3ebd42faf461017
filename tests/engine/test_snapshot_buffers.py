"""The dense builder's snapshots are views of read-only blocks it owns (no per-step freeze), reused
only when nothing holds them; the closed loop checks them and records the KKT residual in one
compiled pass (qpbench.core.kkt.guard_pass), with the values the numpy code gives."""

import ctypes
import dataclasses
import gc

import numpy as np
import pytest

from qpbench import create_backend, load_problem
from qpbench.apps.bench.closed_loop import BARE_LOOP, NAIVE_LOOP, closed_loop_cost, naive_loop
from qpbench.backends import FAILED, Backend
from qpbench.core.kkt import guard_pass, kkt_residual
from qpbench.engine.harness import closed_loop
from qpbench.engine.replay import reference_sequence
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.bench import closed_loop_cost_lines, targets


@pytest.fixture(scope="module")
def pentagram():
    problem = load_problem("pentagram", ["time.duration=0.3"])
    return problem, instantiate(problem)


def _state(inst, k):
    rng = np.random.default_rng(k)
    return inst.q0 + rng.uniform(-0.05, 0.05, inst.q0.size), rng.uniform(-0.3, 0.3, inst.q0.size)


@pytest.mark.parametrize("structured", [True, False])
def test_snapshots_are_views_of_read_only_blocks_reused_when_free(pentagram, structured):
    """Every own array of a snapshot is a read-only view of the block its builder owns; two blocks
    alternate when the caller keeps one snapshot at a time, and a reused block holds the new
    step's values only (A's zeros off the pattern written again)."""
    _, inst = pentagram
    builder = instantiate(pentagram[0]).builder
    first, _ = builder.build(0.0, *_state(inst, 0), 0, structured=structured)
    view, layout = first.block
    assert not view.flags.writeable and not view.flags.owndata
    for array in first._own_arrays():
        assert not array.flags.writeable
        assert np.shares_memory(array, view)
    second, _ = builder.build(0.001, *_state(inst, 1), 1, structured=structured)
    assert not np.shares_memory(second.q, view)  # the first is alive: another block
    A1 = first.A
    del first, A1, view
    gc.collect()
    third, _ = builder.build(0.002, *_state(inst, 2), 2, structured=structured)
    assert third.block[0].base is not second.block[0].base  # the first block, free again
    fresh = instantiate(pentagram[0]).builder
    fresh._buffers = None  # the snapshot made without the blocks
    expected, _ = fresh.build(0.002, *_state(inst, 2), 2, structured=structured)
    for name in ("q", "A", "b", "q_state", "qd_state"):
        np.testing.assert_array_equal(getattr(third, name), getattr(expected, name))
    assert third.content() == expected.content() and third.tampered() is None and third.step == 2
    if structured:
        np.testing.assert_array_equal(third.structure.stacked, expected.structure.stacked)


@pytest.mark.parametrize("kept", ["snapshot", "A", "view of b", "structure", "groups", "jacobians", "block"])
def test_what_a_caller_keeps_keeps_its_own_values(pentagram, kept):
    """A snapshot, one of its arrays, a view made from one, its structure, the structure's groups or
    Jacobians, or its block, kept while the builder goes on, keeps its step's values: its block is
    not reused while it is held."""
    _, inst = pentagram
    builder = instantiate(pentagram[0]).builder
    qp, _ = builder.build(0.0, *_state(inst, 0), 0)
    copies = {name: getattr(qp, name).copy() for name in ("q", "A", "b")}
    stacked = qp.structure.stacked.copy()
    held = {
        "snapshot": qp,
        "A": qp.A,
        "view of b": qp.b[2:],
        "structure": qp.structure,
        "groups": qp.structure.groups,
        "jacobians": qp.structure.jacobians,
        "block": qp.block,
    }[kept]
    del qp
    for k in range(1, 12):
        builder.build(0.001 * k, *_state(inst, k), k)
    if kept == "snapshot":
        for name, value in copies.items():
            np.testing.assert_array_equal(getattr(held, name), value)
    elif kept == "A":
        np.testing.assert_array_equal(held, copies["A"])
    elif kept == "view of b":
        np.testing.assert_array_equal(held, copies["b"][2:])
    elif kept == "structure":
        np.testing.assert_array_equal(held.stacked, stacked)
    elif kept == "groups":
        ((_, stack),) = held.values()
        np.testing.assert_array_equal(stack.reshape(-1), stacked)
    elif kept == "jacobians":
        np.testing.assert_array_equal(np.concatenate([J.reshape(-1) for J in held]), stacked)
    else:
        view, layout = held
        np.testing.assert_array_equal(view[layout[0] : layout[0] + copies["q"].size], copies["q"])


class KeepsLast(Backend):
    """exact, keeping every snapshot it is handed and, at each solve, checking that the one of
    the step before still holds the values it copied then (a backend that reads a snapshot a
    step later)."""

    name = "keeps-last"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.exact = create_backend("exact")
        self.last = None
        self.mismatches = 0

    def solve(self, qp, prepared=None):
        if self.last is not None:
            old, copies = self.last
            self.mismatches += any(not np.array_equal(getattr(old, n), c) for n, c in copies.items())
        self.last = (qp, {n: getattr(qp, n).copy() for n in ("q", "A", "b", "q_state")})
        return self.exact.solve(qp)


def test_a_backend_that_keeps_a_snapshot_reads_its_own_step(pentagram):
    problem, _ = pentagram
    backend = KeepsLast()
    run = rollout(problem, backend)
    assert run.completed and backend.mismatches == 0
    np.testing.assert_array_equal(run.q, rollout(problem, create_backend("exact")).q)


class WritesNatively(Backend):
    """exact, then one entry of a snapshot array changed through its memory (as native code can,
    around the read-only flag) at step 5."""

    name = "writes-natively"
    field = "q"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.exact = create_backend("exact-structured")

    capabilities = create_backend("exact-structured").capabilities

    def solve(self, qp, prepared=None):
        solution = self.exact.solve(qp)
        if qp.step == 5:
            array = qp.structure.stacked if self.field == "stacked" else getattr(qp, self.field)
            changed = np.ascontiguousarray(array).copy()
            changed.reshape(-1)[0] += 1.0
            ctypes.memmove(array.ctypes.data, changed.ctypes.data, changed.nbytes)
        return solution


@pytest.mark.parametrize("field", ["q", "A", "b", "q_state", "qd_state", "stacked"])
def test_a_native_write_into_a_block_fails_the_step(pentagram, field):
    problem, _ = pentagram
    backend = type("Writes", (WritesNatively,), {"field": field})()
    run = rollout(problem, backend)
    assert run.status == FAILED and run.failed_step == 5
    assert "changed the QP it was given in place" in run.reason


class Unfreezes(Backend):
    """Makes the snapshot's q writable again at step 3 (its step fails: tampered)."""

    name = "unfreezes"

    def solve(self, qp, prepared=None):
        if qp.step == 3:
            qp.q.flags.writeable = True
            qp.P.flags.writeable = True
        return create_backend("exact").solve(qp)


def test_the_next_solver_after_a_tampering_one_gets_clean_read_only_snapshots(pentagram):
    """A block one backend made writable again is never handed out again; the next solver on the
    same builder runs as it does alone."""
    problem, _ = pentagram
    alone = rollout(problem, create_backend("exact"))
    real_create = SolverEntry.create

    def create(entry, **run):
        return Unfreezes(**run) if entry.label == "unfreezes" else real_create(entry, **run)

    try:
        SolverEntry.create = create
        runs = closed_loop(problem, [SolverEntry("unfreezes", "exact"), SolverEntry("exact", "exact")])
    finally:
        SolverEntry.create = real_create
    assert runs[0].status == FAILED and runs[0].failed_step == 3 and "writable again" in runs[0].reason
    assert runs[1].completed
    np.testing.assert_array_equal(runs[1].q, alone.q)
    np.testing.assert_array_equal(runs[1].kkt_residual, alone.kkt_residual)


def test_the_guard_pass_gives_the_numpy_residual_and_sees_every_changed_bit():
    """On the pentagram reference sequence (real snapshots, exact's answers): the pass's KKT
    residual is kkt_residual's bit for bit and the plain numpy formula's to 1e-12 relative (its
    mean, a sum that cancels, to 1e-12 of the data's size); and
    the tamper check reports a change of one bit anywhere in the block, and none otherwise (a NaN
    copied as it is included)."""
    problem = load_problem("pentagram", ["time.duration=0.2"])
    sequence = reference_sequence(problem)
    exact = create_backend("exact")
    checked = 0
    for qp in sequence.qps[::20]:
        inst = instantiate(problem)
        live, _ = inst.builder.build(qp.t, qp.q_state, qp.qd_state, qp.step, structured=False)
        view, layout = live.block
        solution = exact.solve(live)
        x, y = solution.x, solution.y_eq
        private = view.copy()
        e = np.empty(x.size + y.size)
        changed, squares, total = guard_pass(live.P, view, private, layout, x, y, True, e)
        assert not changed
        norm, mean = kkt_residual(live, x, y)
        assert (np.sqrt(squares), total / e.size) == (norm, mean)
        plain = np.concatenate([live.P @ x + live.A.T @ y + live.q, live.A @ x - live.b])
        assert np.sqrt(squares) == pytest.approx(np.linalg.norm(plain), rel=1e-12)
        scale = max(np.abs(live.q).max(), np.abs(live.b).max())  # the mean cancels: relative to the data
        assert total / e.size == pytest.approx(plain.mean(), rel=1e-12, abs=1e-12 * scale)
        for index in (0, layout[1], layout[2], layout[3], layout[4], layout[5], view.size - 1):
            flipped = private.copy()
            flipped.view(np.int64)[index] ^= 1
            assert guard_pass(live.P, view, flipped, layout, x, y, False, e)[0]
        nan = view.copy()
        nan[0] = np.nan
        nan.flags.writeable = False  # (read-only, as the loop's block is)
        assert not guard_pass(live.P, nan, nan.copy(), layout, x, y, False, e)[0]
        checked += 1
    assert checked >= 10


@pytest.mark.parametrize("name", ["exact", "exact-structured", "ntznn", "osqp"])
def test_the_closed_loop_on_blocks_is_the_closed_loop_without_them(pentagram, name):
    """Every record of a rollout on the builder's blocks (the one-pass check and residual) equals
    the rollout on snapshots made and frozen each step (content check, kkt_residual), bit for bit;
    ntznn keeps the snapshot of the step before."""
    problem, _ = pentagram
    runs = []
    for buffered in (True, False):
        inst = instantiate(problem)
        if not buffered:
            inst.builder._buffers = None
        runs.append(rollout(problem, create_backend(name), instance=inst))
    on_blocks, without = runs
    assert on_blocks.status == without.status and on_blocks.completed
    for field in dataclasses.fields(on_blocks):
        value = getattr(on_blocks, field.name)
        if isinstance(value, np.ndarray) and not field.name.endswith(("time_ns", "cpu_ns")):  # (clocks)
            np.testing.assert_array_equal(value, getattr(without, field.name), err_msg=field.name)


def test_the_naive_loop_is_the_scheme():
    """The bench's naive loop (pinocchio per arm, numpy KKT) drives the arms as the closed loop
    with exact does, to rounding, after 300 steps."""
    problem = load_problem("pentagram")
    wall, final = naive_loop(problem, steps=300)
    run = rollout(problem, create_backend("exact"), steps=300)
    assert wall > 0
    np.testing.assert_allclose(final, run.q[-1], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="joint limits"):
        naive_loop(load_problem("pentagram-limited"), steps=1)


def test_the_closed_loop_cost_rows_and_their_targets():
    """closed_loop_cost on a short pentagram: a row per loop, the ratios the quotients of the
    medians, the loops agreeing on the final state; bench.md's lines and the targets judged from
    those ratios (no time is asserted)."""
    problem = load_problem("pentagram", ["time.duration=0.05"])
    cost = closed_loop_cost(repeats=1, problem=problem)
    rows = {r["loop"]: r for r in cost["rows"]}
    assert set(rows) == {NAIVE_LOOP, BARE_LOOP, "exact", "exact-structured"}
    for row in rows.values():
        assert row["steps"] == 51 and row["cpu_s"] > 0
        assert row["vs_naive"] == pytest.approx(row["cpu_s"] / rows[NAIVE_LOOP]["cpu_s"])
        assert row["vs_bare"] == pytest.approx(row["cpu_s"] / rows[BARE_LOOP]["cpu_s"])
        assert row["final_agreement"] < 1e-9
    text = "\n".join(closed_loop_cost_lines({"closed_loop_cost": cost}))
    assert text.count("\n| ") == 5  # the header and four loops
    results = {
        "solver_ratios": [
            {"solver": "exact", "ours_median_us": 20.0, "vs_exact": 1.0},
            {"solver": "exact-structured", "ours_median_us": 9.0, "vs_exact": 0.45},
        ],
        "exact_vs_numpy": [{"solver": "exact-structured", "speedup": 4.5}],
        "rollout": [{"solver": "exact", "wall_s": 0.4, "overhead_ratio": 1.1}],
        "scaling": {"table": [], "exponents": {}, "fit_from": 64},
        "closed_loop_cost": cost,
    }
    judged = {r["target"]: r for r in targets(results)}
    for name in ("exact", "exact-structured"):
        naive = judged[f"closed-loop 20 s pentagram, {name}, against a naive pinocchio + numpy loop"]
        bare = judged[f"closed-loop 20 s pentagram, {name}, against the bare loop"]
        assert naive["measured"] == f"{rows[name]['vs_naive']:.3f} x"
        assert naive["met"] == ("yes" if rows[name]["vs_naive"] <= 0.15 else "no")
        assert bare["met"] == ("yes" if rows[name]["vs_bare"] <= 2.0 else "no")
    with pytest.raises(ValueError, match="repeats"):
        closed_loop_cost(repeats=0, problem=problem)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_copied_snapshot_buffers_make_their_own_blocks(pentagram, how):
    """The blocks are not copied with their pool (a copy's views would no longer be views of its
    block): a pool pickled or deep-copied after some steps starts empty and builds, for the same
    builder, the snapshots the original does, on blocks of its own."""
    import copy
    import pickle

    _, inst = pentagram
    builder = instantiate(pentagram[0]).builder
    kept = [builder.build(0.001 * k, *_state(inst, k), k)[0] for k in range(3)]
    assert len(builder._buffers.sets) == 3
    pool = pickle.loads(pickle.dumps(builder._buffers)) if how == "pickle" else copy.deepcopy(builder._buffers)
    assert pool.sets == [] and pool.next == 0
    reference = instantiate(pentagram[0]).builder
    reference._buffers = None
    pool.builder = builder  # (the copy's own builder copy is not one that builds: its pinocchio views are copies)
    builder._buffers = pool
    for k in (3, 4, 5):
        ours, _ = builder.build(0.001 * k, *_state(inst, k), k)
        theirs, _ = reference.build(0.001 * k, *_state(inst, k), k)
        assert ours.content() == theirs.content() and ours.tampered() is None
        view = ours.block[0]
        assert all(np.shares_memory(a, view) for a in ours._own_arrays())
        assert not any(np.shares_memory(view, old.q) for old in kept)
        del ours, theirs, view
