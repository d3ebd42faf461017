"""The exported QP sequence: it reloads through qpsolvers unchanged, every step can be rebuilt
from the manifest, and OSQP, Clarabel and ProxSuite agree with the exact backend on it."""

import json
import warnings

import numpy as np
import pytest
import qpsolvers

from qpbench.apps.export import export_sequence, load_manifest, load_states, load_step, rebuild_step, step_file
from qpbench.backends import create_backend
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem

STEPS = 60


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("pentagram-export")
    problem = load_problem("pentagram")
    manifest = export_sequence(problem, out, steps=STEPS)
    return problem, out, manifest


def test_files_and_manifest(exported):
    problem, out, manifest = exported
    assert sorted(p.name for p in out.glob("step_*.npz")) == [step_file(k) for k in range(STEPS + 1)]
    on_disk = load_manifest(out)
    assert on_disk == json.loads(json.dumps(manifest))
    assert on_disk["problem_hash"] == problem.hash and on_disk["seed"] == problem.seed
    assert on_disk["steps"] == STEPS + 1 and on_disk["status"] == "solved"
    assert on_disk["problem"]["robots"]["ur5"]["convention"] == "standard"
    assert np.array(on_disk["topology"]["pinning"]).tolist() == [1, 0, 0, 0, 0, 1, 0, 0]
    states = load_states(out)
    assert states["q"].shape == (STEPS + 1, 48) and np.allclose(np.diff(states["t"]), problem.period)


def test_steps_reload_unchanged_through_qpsolvers(exported):
    problem, out, _ = exported
    originals = []
    rollout(problem, create_backend("exact"), steps=STEPS, on_qp=originals.append)
    for qp in originals[:: STEPS // 6]:
        loaded = load_step(out, qp.step)
        dense = qp.dense()
        for name in ("P", "q", "A", "b"):
            np.testing.assert_array_equal(getattr(loaded, name), getattr(dense, name))
        for name in ("G", "h", "lb", "ub"):
            assert getattr(loaded, name) is None
        # and the snapshot type converts to and from qpsolvers.Problem losslessly
        again = QPSnapshot.from_qpsolvers(loaded).to_qpsolvers()
        np.testing.assert_array_equal(again.A, loaded.A)


def test_any_step_is_rebuilt_from_the_manifest(exported):
    _, out, _ = exported
    for k in (0, 17, STEPS):
        rebuilt = rebuild_step(out, k).dense()
        saved = load_step(out, k)
        np.testing.assert_array_equal(rebuilt.A, saved.A)
        np.testing.assert_array_equal(rebuilt.b, saved.b)
        np.testing.assert_array_equal(rebuilt.q, saved.q)


# Tolerances in each solver's own terms, tight enough that the 1e-6 agreement below is a check
# of the solver and not of its stopping rule.
SOLVERS = {
    "osqp": dict(eps_abs=1e-10, eps_rel=1e-10, polish=True, max_iter=100000),
    "clarabel": dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10),
    "proxqp": dict(eps_abs=1e-10, eps_rel=0.0),
}


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_qp_solvers_agree_with_the_exact_backend(exported, solver):
    """On the exported QPs, ||x - x*||_inf <= 1e-6 (rad/s^2) for every step; x* is ~1-10 rad/s^2
    here, so this is also a 1e-6 relative agreement."""
    _, out, _ = exported
    exact = create_backend("exact")
    for k in range(0, STEPS + 1, 5):
        problem = load_step(out, k)
        reference = exact.solve(QPSnapshot.from_qpsolvers(problem)).x
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # qpsolvers' note that it converted P and A to CSC
            solution = qpsolvers.solve_problem(problem, solver, **SOLVERS[solver])
        assert solution.found, f"{solver} found no solution at step {k}"
        assert np.abs(solution.x - reference).max() <= 1e-6, (solver, k)


def test_sparse_export_round_trip(tmp_path):
    """A sparse team exports CSC arrays (no dense N x N matrix) that load back as the same QP:
    the matrices equal the rebuilt step's exactly, and the manifest names the format."""
    import scipy.sparse as sp

    from qpbench.apps.export import SPARSE_FORMAT

    problem = load_problem("swarm", ["arms.count=36"])
    manifest = export_sequence(problem, tmp_path, steps=2)
    assert SPARSE_FORMAT in manifest["qp_file_format"]
    with np.load(tmp_path / step_file(1)) as data:
        assert "P" not in data.files and "A_data" in data.files
    loaded = load_step(tmp_path, 1)
    rebuilt = rebuild_step(tmp_path, 1)
    assert sp.issparse(loaded.P) and sp.issparse(loaded.A)
    assert (loaded.A != rebuilt.A).nnz == 0 and (loaded.P != rebuilt.P).nnz == 0
    np.testing.assert_array_equal(loaded.q, rebuilt.q)
    np.testing.assert_array_equal(loaded.b, rebuilt.b)


def test_a_file_that_is_not_a_qp_is_named(tmp_path):
    from qpbench.apps.export import load_qp_file

    bad = tmp_path / "step_000000.npz"
    np.savez(bad, something=np.zeros(2))
    with pytest.raises(ValueError, match="step_000000.npz: not a QP file"):
        load_qp_file(bad)
    np.savez(bad, qpbench_format=np.array("other/9"))
    with pytest.raises(ValueError, match="unknown QP file format 'other/9'"):
        load_qp_file(bad)
