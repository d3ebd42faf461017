"""The distributed backends: locality by construction, reproduction of the centralised solution
with enough rounds, and the graph's effect with one round per step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qpbench.backends import Dimensions, create_backend
from qpbench.backends.distributed.best_response import BestResponseAgent
from qpbench.core.channel import Inbox
from qpbench.core.qp import QPSnapshot, SchemeStructure
from qpbench.engine.simulate import rollout
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.model.terms import agent_view, neighbourhoods
from qpbench.spec.problem import load_problem


class Poison:
    """Raises on any use: an agent that reads it fails loudly."""

    def _raise(self, *args, **kwargs):
        raise AssertionError("read data the agent must not see")

    __getattr__ = __getitem__ = __array__ = __add__ = __radd__ = __sub__ = __rsub__ = __mul__ = __rmul__ = _raise
    __matmul__ = __rmatmul__ = __float__ = __iter__ = __len__ = _raise


def first_qp(overrides=()):
    problem = load_problem("pentagram", ["time.duration=0.2", *overrides])
    inst = instantiate(problem)
    # a moving state, so that every term (velocities, drifts, consensus errors) is non-zero
    rng = np.random.default_rng(3)
    q = inst.q0 + 0.01 * rng.standard_normal(inst.q0.size)
    qd = 0.05 * rng.standard_normal(inst.q0.size)
    qp, _ = inst.builder.build(0.3, q, qd)
    return problem, qp


def poisoned(qp: QPSnapshot, arm: int, rd_poison) -> QPSnapshot:
    """The snapshot with every datum arm ``arm`` must not read replaced: the states, Jacobians
    and costs of its non-neighbours (NaN) and the command centre's path (``rd_poison``)."""
    st, terms = qp.structure, qp.structure.local
    nbrs = set(neighbourhoods(terms.adjacency)[arm][0]) | {arm}
    others = [k for k in range(st.arms) if k not in nbrs]
    rows = {name: getattr(terms, name).copy() for name in ("translated", "velocities", "drifts")}
    for value in rows.values():
        value[others] = np.nan
    bad = dataclasses.replace(terms, **rows, desired=rd_poison, rate=rd_poison, acceleration=rd_poison)
    jac = [np.full_like(J, np.nan) if k in others else J for k, J in enumerate(st.jacobians)]
    c = qp.q.copy()
    for k in others:
        c[st.offsets[k] : st.offsets[k + 1]] = np.nan
    structure = dataclasses.replace(SchemeStructure.from_jacobians(jac, st.consensus), local=bad)
    # each array read-only or writable as the one of qp it replaces (the builder's translated rows,
    # velocities and drifts are writable, c and the stacked Jacobians read-only): numba types an
    # array's writability, so the compiled steps see one type for both snapshots and compile once
    replaced = [(c, qp.q), (structure.stacked, st.stacked), *((rows[name], getattr(terms, name)) for name in rows)]
    replaced += list(zip(structure.jacobians, st.jacobians))
    if isinstance(rd_poison, np.ndarray):
        replaced.append((rd_poison, terms.desired))
    for array, original in replaced:
        array.flags.writeable = original.flags.writeable
    return dataclasses.replace(qp, q=c, structure=structure)


def test_agent_view_reads_only_its_own_data():
    """An unpinned arm's view and response are the same when everything it must not read is
    poisoned: non-neighbours' states (NaN) and r_d, rd_d, rdd_d (objects that raise on use)."""
    _, qp = first_qp()
    terms, st = qp.structure.local, qp.structure
    arm = 2  # arm 3 of the chain, unpinned (arms 1 and 6 are)
    assert terms.pinning[arm] == 0
    bad = poisoned(qp, arm, Poison())
    views = []
    for snapshot in (qp, bad):
        t, s = snapshot.structure.local, snapshot.structure
        views.append(agent_view(t, s.jacobians[arm], snapshot.q[s.offsets[arm] : s.offsets[arm + 1]], arm))
    clean, dirty = views
    assert dirty.command is None and dirty.neighbours == (1, 3)
    inbox_rows = {
        k: np.stack([terms.translated[k], terms.velocities[k], terms.drifts[k] + 0.1 * k]) for k in clean.neighbours
    }

    def inbox(neighbours):
        box = Inbox(neighbours)
        for k in neighbours:
            box.put(k, inbox_rows[k])
        return box

    results = []
    for view in (clean, dirty):
        agent = BestResponseAgent(arm, view.neighbours, inbox(view.neighbours))
        agent.begin(view, 0)
        agent.update(0)
        results.append(agent.action())
    np.testing.assert_array_equal(results[0], results[1])
    assert np.all(np.isfinite(results[1]))
    # a pinned arm does hear the command centre
    pinned = agent_view(terms, st.jacobians[0], qp.q[:6], 0)
    assert pinned.command is not None
    view = agent_view(poisoned(qp, 0, Poison()).structure.local, st.jacobians[0], qp.q[:6], 0)
    agent = BestResponseAgent(0, view.neighbours, inbox((1,)))
    agent.begin(view, 0)
    with pytest.raises((AssertionError, TypeError)):  # the poison is live
        agent.update(0)


@pytest.mark.parametrize(
    "backend, compiled",
    [
        ("best-response", False),
        ("best-response", True),
        ("distributed-ntznn", None),
        ("distributed-ntznn", False),
        ("distributed-znn", True),
    ],
)
def test_runtime_step_is_local(backend, compiled):
    """In the runtime, one round: arm 3's action is unchanged when its non-neighbours' data and
    r_d are NaN; with two rounds its neighbours relay the poison (so the test can fail)."""
    problem, qp = first_qp()
    arm = 2
    bad = poisoned(qp, arm, np.full(3, np.nan))
    columns = slice(int(qp.structure.offsets[arm]), int(qp.structure.offsets[arm + 1]))
    outs = {}
    for rounds in (1, 2):
        for name, snapshot in (("clean", qp), ("bad", bad)):
            extra = {} if compiled is None else {"compiled": compiled}
            b = create_backend(backend, channel={"rounds": rounds}, **extra)
            b.setup(Dimensions.of(qp, problem.period), qp)
            outs[rounds, name] = b.solve(snapshot).x[columns]
    np.testing.assert_array_equal(outs[1, "clean"], outs[1, "bad"])
    assert np.all(np.isfinite(outs[1, "bad"]))
    if backend == "best-response":
        assert not np.all(np.isfinite(outs[2, "bad"]))


def perturbed_solve(inst, q, qd, arm, backend, **settings) -> np.ndarray:
    """One step's x of a fresh ``backend`` on the QP built at ``t = 0.3`` s from ``(q, qd)`` with
    arm ``arm``'s joints moved by 0.02 rad and 0.03 rad/s (``arm = None``: unmoved)."""
    q, qd = q.copy(), qd.copy()
    if arm is not None:
        offsets = inst.builder.build(0.3, q, qd)[0].structure.offsets
        q[offsets[arm] : offsets[arm + 1]] += 0.02
        qd[offsets[arm] : offsets[arm + 1]] += 0.03
    qp, _ = inst.builder.build(0.3, q, qd)
    b = create_backend(backend, **settings)
    b.setup(Dimensions.of(qp, 0.001), qp)
    return b.solve(qp).x


@pytest.mark.parametrize("compiled", [False, True])
def test_jacobi_rounds_have_a_light_cone(compiled):
    """Locality at a fixed small number of Jacobi rounds R = 1, 2, 3, where it can fail: on the
    paper's chain of 8 arms, moving arm k's joints changes arm 3's x (bit for bit) only when k is
    within R hops of it; at the edge of that cone (k = 3 +- R) it does change (by more than 1e-6
    rad/s^2), so that neither a leak nor a message lost goes unseen. Solved to convergence (300
    rounds) locality cannot be tested: every arm's equilibrium is independent of the others (M
    cancels, docs/scheme.md), and a move of any other arm leaves arm 3's x unchanged to 1e-8."""
    problem = load_problem("pentagram", ["time.duration=0.2"])
    inst = instantiate(problem)
    rng = np.random.default_rng(3)
    q = inst.q0 + 0.01 * rng.standard_normal(inst.q0.size)
    qd = 0.05 * rng.standard_normal(inst.q0.size)
    offsets = inst.builder.build(0.3, q, qd)[0].structure.offsets
    arm, own = 2, slice(int(offsets[2]), int(offsets[3]))
    for rounds in (1, 2, 3):
        settings = {"channel": {"rounds": rounds}, "compiled": compiled}
        base = perturbed_solve(inst, q, qd, None, "best-response", **settings)[own]
        for k in range(8):
            if k == arm:
                continue
            change = np.abs(perturbed_solve(inst, q, qd, k, "best-response", **settings)[own] - base).max()
            if abs(k - arm) > rounds:
                assert change == 0.0, (rounds, k, change)
            elif abs(k - arm) == rounds:
                assert change > 1e-6, (rounds, k, change)
    settings = {"channel": {"rounds": 300}, "compiled": compiled}
    base = perturbed_solve(inst, q, qd, None, "best-response", **settings)[own]
    for k in (0, 1, 3, 7):
        change = np.abs(perturbed_solve(inst, q, qd, k, "best-response", **settings)[own] - base).max()
        assert change < 1e-8 * max(1.0, np.abs(base).max()), (k, change)


def test_best_response_reproduces_the_centralised_solution():
    """With enough Jacobi rounds (300 at rho((D + V)^-1 W) = 0.917 on the paper's chain: the
    warm-start error times 0.917^300 ~ 5e-12; Gauss-Seidel 150 at 0.841) every step's x equals the exact KKT solution of
    the same QP to 1e-9 (relative to max(1, ||x*||)), along a closed loop; Gauss-Seidel needs
    fewer rounds."""
    problem = load_problem("pentagram", ["time.duration=0.01"])
    exact = create_backend("exact")
    worst = []

    def check(qp):
        exact.setup(Dimensions.of(qp, problem.period), qp)
        x_star = exact.solve(qp).x
        worst.append((qp, x_star))

    for settings in ({"channel": {"rounds": 300}}, {"channel": {"rounds": 150}, "order": "gauss-seidel"}):
        worst.clear()
        backend = create_backend("best-response", **settings)
        run = rollout(problem, backend, on_qp=check)
        assert run.completed
        errors = [
            np.abs(run.qdd[k] - x_star).max() / max(1.0, np.abs(x_star).max()) for k, (_, x_star) in enumerate(worst)
        ]
        assert max(errors) < 1e-9, (settings, max(errors))


def test_one_round_per_step_the_graph_shapes_the_result():
    """Centralised, the graph cancels: exact gives the same joints for a chain and a complete
    graph. With one best-response round per step they differ measurably."""
    runs = {}
    for graph, pinned in (("chain", "[1,2,3,4,5,6,7,8]"), ("complete", "[1]")):
        problem = load_problem(
            "pentagram", ["time.duration=0.3", f'topology.graph="{graph}"', f"topology.pinned={pinned}"]
        )
        for backend in ("exact", "best-response"):
            runs[graph, backend] = rollout(problem, create_backend(backend))
    assert all(r.completed for r in runs.values())
    np.testing.assert_allclose(runs["chain", "exact"].q, runs["complete", "exact"].q, atol=1e-10)
    chain, full = runs["chain", "best-response"], runs["complete", "best-response"]
    e_chain, e_full = chain.tracking_error[150:].max(), full.tracking_error[150:].max()
    assert e_full > 3 * e_chain, (e_chain, e_full)
    assert np.abs(chain.q - full.q).max() > 1e-5


def test_communication_section_is_validated():
    from qpbench.core.errors import ProblemFileError

    ok = load_problem("pentagram", ["communication.delay=2", "communication.loss=0.1"])
    assert ok.resolved["communication"] == {"delay": 2, "loss": 0.1, "quantisation": 0.0, "rounds": 1, "seed": ok.seed}
    assert "communication" not in load_problem("pentagram").resolved  # old hashes unchanged
    for override, field in (
        ("communication.loss=1.5", "communication.loss"),
        ("communication.rounds=0", "communication.rounds"),
        ("communication.delay=-1", "communication.delay"),
        ("communication.bandwidth=3", "communication.bandwidth"),
    ):
        with pytest.raises(ProblemFileError, match=field.replace(".", r"\.")):
            load_problem("pentagram", [override])
    with pytest.raises(ValueError, match="channel.loss"):
        create_backend("best-response", channel={"loss": 2.0})


def test_channel_settings_reach_the_agents_and_are_recorded():
    """The problem's [communication] table, given at creation, under the solver's channel setting
    (resolved in its settings from its creation); delay and loss change the run, a loss run is
    reproducible from its seed, quantisation rounds messages; a backend created without the
    problem's [communication] fails its solves naming both channels."""
    base = ["time.duration=0.1", "topology.pinned=[1,2,3,4,5,6,7,8]"]
    problem = load_problem("pentagram", [*base, "communication.rounds=2", "communication.delay=1"])
    lossy = {"channel": {"loss": 0.2, "seed": 5}, "communication": problem.communication}
    backend = create_backend("best-response", **lossy)
    assert backend.settings["channel"] == {"delay": 1, "loss": 0.2, "quantisation": 0.0, "rounds": 2, "seed": 5}
    run = rollout(problem, backend)
    assert run.completed
    channel = backend.network.channel
    assert channel.posted == 2 * 14 * 101  # 2 rounds x 14 directed edges x 101 steps
    assert 0.15 < channel.lost / channel.posted < 0.25
    again = rollout(problem, create_backend("best-response", **lossy))
    np.testing.assert_array_equal(run.q, again.q)
    unaware = rollout(problem, create_backend("best-response", channel={"loss": 0.2, "seed": 5}), steps=2)
    assert not unaware.completed and "create it with communication=problem.communication" in unaware.reason
    other = rollout(
        problem, create_backend("best-response", channel={"loss": 0.2, "seed": 6}, communication=problem.communication)
    )
    assert np.abs(other.q - run.q).max() > 0
    plain = load_problem("pentagram", [*base, "communication.rounds=2"])
    no_delay = rollout(plain, create_backend("best-response", communication=plain.communication))
    assert no_delay.completed
    assert np.abs(no_delay.q - run.q).max() > 1e-9
    coarse = create_backend("best-response", channel={"quantisation": 0.01}, communication=plain.communication)
    rollout(plain, coarse, steps=3)
    payload = coarse.network.channel.inboxes[0].get(1, 3)
    np.testing.assert_allclose(payload / 0.01, np.round(payload / 0.01), atol=1e-9)


@pytest.mark.parametrize("model", ["ntznn", "znn"])
def test_distributed_neural_reproduces_the_centralised_model(model):
    """With 300 Jacobi rounds per step (0.917^300 ~ 1e-11 of the warm-start error) the
    block-Jacobi dynamics take the centralised model's steps: the same accelerations to 1e-9
    (relative to the largest) along 20 ms of the pentagram's closed loop."""
    problem = load_problem("pentagram", ["time.duration=0.02"])
    central = rollout(problem, create_backend(model))
    distributed = rollout(problem, create_backend(f"distributed-{model}", channel={"rounds": 300}))
    assert central.completed and distributed.completed
    scale = np.abs(central.qdd).max()
    assert np.abs(distributed.qdd - central.qdd).max() < 1e-9 * scale
    few = rollout(problem, create_backend(f"distributed-{model}", channel={"rounds": 2}))
    assert np.abs(few.qdd - central.qdd).max() > 1e-4 * scale  # (so the comparison can fail)


@pytest.mark.parametrize(
    "graph, pinned, model, rounds",
    [
        ("chain", "[1,6]", "ntznn", 1),
        ("chain", "[1,6]", "znn", 1),
        ("ring", "[1]", "ntznn", 3),
        ("star", "[1]", "znn", 3),
    ],
)
def test_neural_convergence_condition_matches_the_measured_rate(graph, pinned, model, rounds):
    """On a frozen QP, the measured per-step rate of the KKT error equals the predicted spectral
    radius (qpbench.analysis.graph_theory.neural_factor) to 1e-3, stable (< 1) or not."""
    from qpbench.analysis import graph_theory as theory

    problem, qp = first_qp([f'topology.graph="{graph}"', f"topology.pinned={pinned}"])
    gains = (70.0, 70.0) if model == "ntznn" else (70.0,)
    predicted = theory.neural_factor(problem_topology(problem), rounds, problem.period, model, gains)
    backend = create_backend(f"distributed-{model}", channel={"rounds": rounds})
    backend.setup(Dimensions.of(qp, problem.period), qp)
    norms = []
    for _ in range(300):
        backend.solve(qp)
        norms.append(np.sqrt(sum(float(a.e @ a.e) for a in backend.network.agents)))
    norms = np.array(norms)
    usable = np.flatnonzero(norms > 1e-7 * norms[0])  # above the rounding floor
    end = min(usable[-1], 299)
    start = end - 100
    measured = (norms[end] / norms[start]) ** (1 / (end - start))
    assert measured == pytest.approx(predicted, abs=1e-3)


def test_graph_factors():
    """rho((D + V)^-1 W) < 1 on every validated graph (random geometric graphs of several seeds);
    on a bipartite chain Gauss-Seidel in the red-black order is the square of Jacobi."""
    from qpbench.analysis import graph_theory as theory
    from qpbench.core.topology import Topology, chain, random_geometric

    for seed in range(5):
        W = random_geometric(12, 0.5, seed)
        v = np.zeros(12)
        v[0] = 1.0
        top = Topology(W, v)
        if top.unreachable_arms():
            continue
        lam = theory.graph_eigenvalues(top)
        assert -1 < lam[0] and lam[-1] < 1
        S = np.linalg.solve(np.diag(W.sum(1) + v), W)
        assert theory.jacobi_factor(top) == pytest.approx(np.max(np.abs(np.linalg.eigvals(S))), rel=1e-10)
    v = np.zeros(8)
    v[[0, 5]] = 1.0
    paper = Topology(chain(8), v)
    assert theory.gauss_seidel_factor(paper) == pytest.approx(theory.jacobi_factor(paper) ** 2, rel=1e-9)


def test_closed_loop_factor_predicts_divergence():
    """On the paper's chain the predicted closed-loop factor of best responses is above 1 with
    one round per step and below with two; the runs diverge and complete accordingly."""
    from qpbench.analysis import graph_theory as theory

    problem = load_problem("pentagram", ["time.duration=0.3"])
    g, top = problem.gains, problem_topology(problem)
    factors = {R: theory.closed_loop_factor(top, R, problem.period, g.damping, g.stiffness) for R in (1, 2)}
    assert factors[1] > 1 > factors[2]
    one = rollout(problem, create_backend("best-response", channel={"rounds": 1}))
    two = rollout(problem, create_backend("best-response", channel={"rounds": 2}))
    assert one.status == "diverged" and two.completed
    assert two.tracking_error[100:].max() < 1e-4


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("point-to-point", ["time.duration=0.3"]),
        ("three-axis-circle", ["time.duration=0.3"]),
        ("swarm", ["time.duration=0.2", "arms.count=16"]),
    ],
)
def test_closed_loop_on_the_tasks(name, overrides):
    """Best responses (4 rounds per step) and distributed-ntznn (16 rounds) in closed loop on the
    paper's tasks and the swarm family stay within 1 mm (point-to-point: within 1 mm of where
    the centralised run puts each arm) of the centralised exact run."""
    problem = load_problem(name, overrides)
    exact = rollout(problem, create_backend("exact"))
    assert exact.completed
    for backend in (
        create_backend("best-response", channel={"rounds": 4}),
        create_backend("distributed-ntznn", channel={"rounds": 16}),
    ):
        run = rollout(problem, backend)
        assert run.completed, (backend.name, run.reason)
        deviation = np.linalg.norm(run.translated - exact.translated, axis=2)
        assert deviation[len(deviation) // 2 :].max() < 1e-3, (backend.name, deviation.max())


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_run_report_has_the_distributed_table(tmp_path):
    """`qpbench run` with a distributed solver writes distributed.csv and its report section,
    with the effective channel (the problem's [communication] under the solver's setting)."""
    import pandas as pd

    from qpbench.cli import main

    code = main(
        [
            "run",
            "pentagram",
            "--solvers",
            "best-response",
            "--mode",
            "closed-loop",
            "--quiet",
            "--set",
            "time.duration=0.05",
            "--set",
            "communication.rounds=3",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    table = pd.read_csv(tmp_path / "distributed.csv")
    assert table.rounds.tolist() == [3]
    assert table.predicted_contraction.iloc[0] == pytest.approx(table.jacobi_factor.iloc[0] ** 3)
    assert "## Distributed solvers" in (tmp_path / "report.md").read_text()


@pytest.mark.parametrize(
    "overrides, rounds",
    [
        ([], 1),
        ([], 3),
        (['topology.graph="complete"', "topology.pinned=[1]"], 2),
        (['topology.graph="random-geometric"', "topology.radius=0.65"], 1),
    ],
)
def test_compiled_rounds_equal_the_agents(overrides, rounds):
    """The compiled Jacobi rounds give the object runtime's accelerations bit for bit along a
    closed loop (diverging or not)."""
    problem = load_problem("pentagram", ["time.duration=0.15", *overrides])
    fast = rollout(problem, create_backend("best-response", channel={"rounds": rounds}))
    slow = rollout(problem, create_backend("best-response", channel={"rounds": rounds}, compiled=False))
    assert fast.status == slow.status and len(fast.t) == len(slow.t)
    np.testing.assert_array_equal(fast.qdd, slow.qdd)


@pytest.mark.parametrize(
    "model, overrides, rounds, settings",
    [
        ("ntznn", [], 1, {}),
        ("znn", [], 3, {}),
        ("ntznn", [], 2, {"activation": "power-sigmoid"}),
        ("ntznn", ['topology.graph="complete"', "topology.pinned=[1]"], 2, {}),  # diverges after 5 steps
        (
            "znn",
            ['topology.graph="random-geometric"', "topology.radius=0.65"],
            1,
            {"noise": {"kind": "uniform", "amplitude": 1.0, "seed": 5}},
        ),
    ],
)
def test_compiled_neural_steps_equal_the_agents(model, overrides, rounds, settings):
    """With the perfect channel the compiled step of distributed-ntznn / -znn gives the object
    runtime's accelerations bit for bit along a closed loop, diverging or not (tolerance 0: the same per-arm
    kernels run on the same data in the same order), leaves every agent's state and error as the
    agents' own step does, and counts the same messages; any other channel runs the agents."""
    problem = load_problem("pentagram", ["time.duration=0.1", *overrides])
    name = f"distributed-{model}"
    fast_backend = create_backend(name, channel={"rounds": rounds}, **settings)
    slow_backend = create_backend(name, channel={"rounds": rounds}, compiled=False, **settings)
    fast, slow = rollout(problem, fast_backend), rollout(problem, slow_backend)
    assert fast_backend._fast and not slow_backend._fast
    assert fast.status == slow.status and len(fast.t) == len(slow.t) > 3
    np.testing.assert_array_equal(fast.qdd, slow.qdd)
    for a, b in zip(fast_backend.network.agents, slow_backend.network.agents):
        for field in ("x", "p", "integral", "w", "e"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert fast_backend.network.channel.posted == slow_backend.network.channel.posted
    lossy = create_backend(name, channel={"rounds": rounds, "loss": 0.2, "seed": 1}, **settings)
    delayed = create_backend(name, channel={"rounds": rounds, "delay": 1}, **settings)
    for backend in (lossy, delayed):
        rollout(problem, backend, steps=3)
        assert not backend._fast
