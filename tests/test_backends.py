"""The backend interface: registry, settings validation, capabilities, conversion and guards."""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.backends import (
    FAILED,
    SOLVED,
    Dimensions,
    available_backends,
    create_backend,
    guarded_setup,
    guarded_solve,
)
from qpbench.core.errors import UnknownBackendError
from qpbench.core.qp import QPSnapshot
from qpbench.engine.solver_config import SolverConfigError, load_solver_config, resolve_solvers, shipped_configs

BUILTIN = [
    "exact",
    "exact-lu",
    "osqp",
    "clarabel",
    "proxsuite",
    "proxsuite-sparse",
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


@pytest.mark.parametrize("name", ["osqp", "clarabel", "proxsuite", "ntznn", "cvxpy", "exact"])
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


def test_native_solvers_reuse_their_setup_along_a_sequence():
    """OSQP and Clarabel are set up once and updated in place: no re-setup along 400 steps, even
    where a Jacobian entry is numerically zero (the pattern comes from the scheme's structure)."""
    seq = recorded_sequence("pentagram")
    for name in ("osqp", "clarabel"):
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
