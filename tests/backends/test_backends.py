"""The backend interface: registry, settings validation, capabilities, conversion and guards."""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import bounded_sequence, recorded_sequence
from qpbench.backends import (
    FAILED,
    INFEASIBLE,
    ITERATION_LIMIT,
    SOLVED,
    Dimensions,
    available_backends,
    create_backend,
    guarded_setup,
    guarded_solve,
)
from qpbench.core.errors import BackendSettingError, UnknownBackendError
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverConfigError, load_solver_config, resolve_solvers, shipped_configs
from qpbench.spec.problem import load_problem

BUILTIN = [
    "exact",
    "exact-lu",
    "osqp",
    "clarabel",
    "proxsuite",
    "proxsuite-sparse",
    "daqp",
    "piqp",
    "qpalm",
    "qpsolvers",
    "cvxpy",
    "ntznn",
    "znn",
    "gnn",
]


def test_builtin_backends_are_registered_as_entry_points():
    registered = available_backends()
    for name in BUILTIN:
        assert name in registered, name
        assert registered[name].startswith("qpbench.backends.")


def test_unknown_backend_lists_the_known():
    with pytest.raises(UnknownBackendError, match=r"unknown solver 'gurobi'; available backends: .*osqp"):
        create_backend("gurobi")
    with pytest.raises(UnknownBackendError, match=r"qpsolvers has \[.*'daqp'"):
        create_backend("qpsolvers:not-a-solver")


@pytest.mark.parametrize("name", ["osqp", "clarabel", "proxsuite", "daqp", "piqp", "qpalm", "ntznn", "cvxpy", "exact"])
def test_unknown_setting_lists_the_known(name):
    with pytest.raises(UnknownBackendError, match=rf"backend '{name}': unknown setting\(s\) \['bogus'\]"):
        create_backend(name, bogus=1)


def test_capabilities_are_declared():
    assert create_backend("clarabel").capabilities.warm_start is False
    assert create_backend("osqp").capabilities.warm_start is True
    assert create_backend("proxsuite").capabilities.warm_start is True
    assert create_backend("ntznn").capabilities.dynamic is True
    assert create_backend("exact").capabilities.inequalities is False
    assert create_backend("osqp").capabilities.inequalities is True


def box_qp():
    """min 1/2||x||^2 + q'x with q = (-2, 1, 0), x_0 + x_2 = 1 and -0.5 <= x <= 0.5."""
    return QPSnapshot(
        P=np.eye(3),
        q=np.array([-2.0, 1.0, 0.0]),
        A=np.array([[1.0, 0.0, 1.0]]),
        b=np.array([1.0]),
        lb=np.full(3, -0.5),
        ub=np.full(3, 0.5),
    )


HIGH = {e.label: e for e in load_solver_config("high-accuracy")}


@pytest.mark.parametrize(
    "name",
    [
        "osqp",
        "clarabel",
        "proxsuite",
        "proxsuite-sparse",
        "daqp",
        "daqp-cold",
        "piqp",
        "qpalm",
        "qpalm-cold",
        "qpsolvers:quadprog",
        "qpsolvers:daqp",
        "qpsolvers:piqp",
        "cvxpy",
    ],
)
def test_inequality_capable_backends_solve_a_box_qp(name):
    """The solution is x = (0.5, -0.5, 0.5): x_0 at its upper bound, x_1 at its lower bound.
    KKT: x + q + A'y + z_box = 0 with z_box = (z0, -z1, 0), y = -0.5 from the third row.
    (High-accuracy settings, so that 1e-4 checks the layout of bounds and duals, not tolerances.)"""
    backend = HIGH[name].create()
    qp = box_qp()
    assert guarded_setup(backend, Dimensions.of(qp), qp) is None
    sol = guarded_solve(backend, qp)
    assert sol.status == SOLVED, sol.reason
    np.testing.assert_allclose(sol.x, [0.5, -0.5, 0.5], atol=1e-4)
    if sol.y_box is not None:
        stationarity = qp.P @ sol.x + qp.q + qp.A.T @ sol.y_eq + sol.y_box
        np.testing.assert_allclose(stationarity, 0.0, atol=1e-4)
        assert sol.y_box[0] > 0 > sol.y_box[1]


def test_setup_and_conversion_are_timed_apart_from_the_solve():
    seq = recorded_sequence("pentagram")
    backend = create_backend("osqp")
    backend.setup(Dimensions.of(seq.qps[0], seq.period), seq.qps[0])
    sol = guarded_solve(backend, seq.qps[1])
    assert sol.status == SOLVED and sol.solve_time_ns > 0 and sol.convert_time_ns > 0


def test_no_read_of_the_cpu_clock_lands_in_the_wall_spans(monkeypatch):
    """The solve's wall span (``solve_time_ns``) and the conversion's hold nothing of the harness's
    own clocks: with a fake wall clock that only the CPU clock's read advances (by 10^6 ns, as a
    slow system call), a solve and a conversion that take no time are timed at 0 ns, while the
    CPU spans see the reads (``time.thread_time_ns`` costs 1.8 us on some virtual machines, a
    quarter of a structured exact solve)."""
    import qpbench.backends.base as base_module

    clock = {"wall": 0, "cpu": 0}

    def thread_time_ns():
        clock["wall"] += 10**6
        clock["cpu"] += 1
        return clock["cpu"]

    fake = type(
        "FakeTime",
        (),
        {"perf_counter_ns": staticmethod(lambda: clock["wall"]), "thread_time_ns": staticmethod(thread_time_ns)},
    )
    backend = create_backend("exact")
    qp = QPSnapshot(P=np.eye(3), q=np.array([-2.0, 1.0, 0.0]), A=np.array([[1.0, 0.0, 1.0]]), b=np.array([1.0]))
    assert guarded_setup(backend, Dimensions.of(qp), qp) is None
    monkeypatch.setattr(base_module, "time", fake)
    sol = guarded_solve(backend, qp)
    assert sol.status == SOLVED
    assert sol.solve_time_ns == 0 and sol.convert_time_ns == 0
    assert sol.solve_cpu_ns == 1 and sol.convert_cpu_ns == 1


def test_native_solvers_reuse_their_setup_along_a_sequence():
    """OSQP, Clarabel, DAQP, PIQP and QPALM are set up once and updated in place: no re-setup along
    400 steps, even where a Jacobian entry is numerically zero (the pattern comes from the scheme's
    structure)."""
    seq = recorded_sequence("pentagram")
    for name in ("osqp", "clarabel", "daqp", "piqp", "qpalm"):
        backend = create_backend(name)
        backend.setup(Dimensions.of(seq.qps[0], seq.period), seq.qps[0])
        for qp in seq.qps:
            assert guarded_solve(backend, qp).status == SOLVED
        assert backend.resetups == 0


def test_a_failing_setup_is_recorded_not_raised():
    class BrokenSetup(type(create_backend("exact"))):
        name = "broken-setup"

        def setup(self, dims, qp=None):
            raise RuntimeError("no licence")

    error = guarded_setup(BrokenSetup(), Dimensions(3, 1), None)
    assert error == "setup failed: RuntimeError: no licence"


def test_malformed_qps_never_reach_the_backend():
    class Recorder(type(create_backend("exact"))):
        name = "recorder"
        calls = 0

        def solve(self, qp, prepared=None):
            Recorder.calls += 1
            return super().solve(qp, prepared)

    qp = box_qp()
    qp.q = np.array([np.nan, 0.0, 0.0])
    sol = guarded_solve(Recorder(), qp)
    assert sol.status == FAILED and "q has NaN or inf" in sol.reason and Recorder.calls == 0


def test_solver_configuration_files():
    assert shipped_configs() == [
        "default",
        "distributed",
        "high-accuracy",
        "large-teams",
        "low-accuracy",
        "paper",
        "quick",
    ]
    for name in shipped_configs():
        labels = [e.label for e in load_solver_config(name)]
        assert len(labels) == len(set(labels))
    paper = {e.label: e for e in load_solver_config("paper", "point-to-point")}
    assert paper["ntznn"].settings["alpha"] == 25.0
    assert {e.label: e for e in load_solver_config("paper", "pentagram")}["ntznn"].settings["alpha"] == 70.0
    high = {e.label: e for e in load_solver_config("high-accuracy")}
    assert high["osqp"].settings["eps_abs"] == 1e-9 and high["osqp-cold"].settings["warm_start"] is False
    assert [e.label for e in resolve_solvers("exact,osqp")] == ["exact", "osqp"]


@pytest.mark.parametrize(
    "text,message",
    [
        ('[[solver]]\nbackend = "gurobi"\n', r"solver\[1\]: field 'backend': unknown backend 'gurobi'; available"),
        (
            '[[solver]]\nbackend = "osqp"\nsettings = { eps = 1 }\n',
            r"solver\[1\] \(osqp\): .*unknown setting\(s\) \['eps'\]",
        ),
        ('[[solver]]\nbackend = "osqp"\n[[solver]]\nbackend = "osqp"\n', "label 'osqp' is used twice"),
        ('[[solver]]\nbackend = "osqp"\ncolour = 1\n', r"unknown key\(s\) \['colour'\]"),
        ('title = "x"\n', r"unknown key\(s\) \['title'\]"),
    ],
)
def test_bad_solver_configuration_names_file_and_field(tmp_path, text, message):
    path = tmp_path / "solvers.toml"
    path.write_text(text)
    with pytest.raises(SolverConfigError, match=message) as info:
        load_solver_config(str(path))
    assert str(info.value).startswith(str(path))


NATIVE = ("daqp", "piqp", "qpalm")


def test_native_backends_declare_their_iteration_setting_and_capabilities():
    assert {name: create_backend(name).iteration_setting for name in NATIVE} == {
        "daqp": "iter_limit",
        "piqp": "max_iter",
        "qpalm": "max_iter",
    }
    assert create_backend("daqp").capabilities.warm_start is True
    assert create_backend("qpalm").capabilities.warm_start is True
    assert create_backend("piqp").capabilities.warm_start is False  # interior point: no warm start
    assert all(create_backend(name).capabilities.inequalities for name in NATIVE)
    assert create_backend("piqp").settings["num_threads"] == 1
    with pytest.raises(BackendSettingError, match=r"backend 'piqp': setting 'format' = 'csr' must be one of auto"):
        create_backend("piqp", format="csr")


@pytest.mark.parametrize("name", NATIVE)
def test_a_solve_stopped_by_its_iteration_budget_returns_its_iterate(name):
    """One iteration is not enough on the bounded window (several bounds enter the active set at
    once from a cold start): the solve stops at its budget and returns its iterate, with status
    iteration-limit, which the guard checks like a solution (Solution.has_iterate)."""
    seq = bounded_sequence("pentagram-limited")
    backend = create_backend(name, **{create_backend(name).iteration_setting: 1})
    qp = seq.qps[40]
    assert guarded_setup(backend, Dimensions.of(qp), qp) is None
    sol = guarded_solve(backend, qp)
    assert sol.status == ITERATION_LIMIT, (sol.status, sol.reason)
    assert sol.has_iterate and sol.x.shape == (qp.n,) and sol.iterations <= 2
    assert "iter" in sol.reason.lower()


@pytest.mark.parametrize("name", NATIVE)
def test_an_infeasible_qp_is_reported_infeasible(name):
    """Two contradictory equalities: each solver's infeasibility status maps to qpbench's."""
    qp = QPSnapshot(P=np.eye(3), q=np.ones(3), A=np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]), b=np.array([0.0, 1.0]))
    backend = create_backend(name)
    guarded_setup(backend, Dimensions.of(qp), qp)
    sol = guarded_solve(backend, qp)
    assert sol.status in (INFEASIBLE, FAILED) and sol.x is None
    if name != "daqp":  # DAQP finds the equalities' rank deficiency in its setup (a failure, not a certificate)
        assert sol.status == INFEASIBLE, sol.reason


@pytest.mark.parametrize("name", ["daqp", "qpalm"])
def test_warm_start_pays_on_a_bounded_sequence(name):
    """On the bounded window the warm start (DAQP's working set, QPALM's primal and dual) needs
    fewer iterations than the cold start on the very same QPs, and both agree with the reference."""
    seq = bounded_sequence("pentagram-limited")
    settings = {e.label: e.settings for e in load_solver_config("high-accuracy")}[name]
    iterations = {}
    for warm in (True, False):
        backend = create_backend(name, **{**settings, "warm_start": warm})
        backend.setup(Dimensions.of(seq.qps[0]), seq.qps[0])
        counts = []
        for k, qp in enumerate(seq.qps):
            sol = guarded_solve(backend, qp)
            assert sol.ok, sol.reason
            assert np.max(np.abs(sol.x - seq.x[k])) <= 1e-6 * max(1.0, np.max(np.abs(seq.x[k])))
            counts.append(sol.iterations)
        iterations[warm] = np.mean(counts)
    assert iterations[True] < iterations[False], iterations


@pytest.mark.parametrize("name", ["osqp", "clarabel", "proxsuite", "proxsuite-sparse", *NATIVE])
def test_a_snapshot_without_a_declared_pattern_is_checked_and_set_up_again(name):
    """Without the builder's declaration (a snapshot with no structure) the backends check each
    step's matrices against their pattern: a new nonzero outside it sets the solver up again (the
    dense ones refill their buffers) and the answer is still the KKT solution."""
    qp = box_qp()
    other = QPSnapshot(P=qp.P, q=qp.q, A=np.array([[1.0, 1.0, 1.0]]), b=qp.b, lb=qp.lb, ub=qp.ub)
    backend = HIGH[name].create()
    assert guarded_setup(backend, Dimensions.of(qp), qp) is None
    for snapshot, expected in ((qp, [0.5, -0.5, 0.5]), (other, [0.5, 0.0, 0.5])):
        sol = guarded_solve(backend, snapshot)
        assert sol.status == SOLVED, sol.reason
        np.testing.assert_allclose(sol.x, expected, atol=1e-6)
    if name not in ("daqp", "proxsuite", "piqp"):  # (dense solvers: new values, nothing to set up)
        assert backend.resetups == 1


@pytest.mark.parametrize("name", ["osqp", "clarabel", "proxsuite-sparse", "piqp", "qpalm"])
def test_dense_and_sparse_snapshots_give_the_same_solves(name):
    """The pentagram-torque steps built dense and sparse (CSC): the same answers to the solver's
    tolerance (1e-9 in its own terms; 1e-7 relative leaves the first-order methods their margin)."""
    runs = {}
    for fmt in ("dense", "sparse"):
        problem = load_problem("pentagram-torque", [f'simulation.matrix_format="{fmt}"'])
        qps: list[QPSnapshot] = []
        rollout(problem, create_backend("exact-structured"), steps=30, on_qp=qps.append)
        # (ProxQP's default infeasibility tolerance, 1e-4, certifies some of these QPs infeasible: test_torque.py)
        extra = {"eps_primal_inf": 1e-12} if name.startswith("proxsuite") else {}
        backend = create_backend(HIGH[name].backend, **HIGH[name].settings, **extra)
        backend.setup(Dimensions.of(qps[0]), qps[0])
        sols = [guarded_solve(backend, qp) for qp in qps]
        assert all(s.ok for s in sols), {s.reason for s in sols}
        assert getattr(backend, "resetups", 0) == 0
        runs[fmt] = np.array([s.x for s in sols])
    scale = max(1.0, np.max(np.abs(runs["dense"])))
    assert np.max(np.abs(runs["sparse"] - runs["dense"])) <= 1e-7 * scale
