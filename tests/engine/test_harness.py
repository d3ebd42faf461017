"""The comparison harness: open-loop ranking, noise robustness and the theorems in closed loop,
determinism, report rendering and re-rendering."""

import json

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis.theory import theory_row
from qpbench.backends import backend_capabilities, create_backend
from qpbench.cli import main
from qpbench.core.noise import Noise, NoiseSetting
from qpbench.engine.harness import open_loop, warm_cold_variants
from qpbench.engine.replay import reference_sequence
from qpbench.engine.simulate import NOT_APPLICABLE, rollout
from qpbench.engine.solver_config import SolverEntry, load_solver_config
from qpbench.model.instance import instantiate
from qpbench.report.run import open_loop_table
from qpbench.spec.problem import builtin_problem_names, load_problem


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_open_loop_ranks_consistently_with_the_conformance_suite():
    """On the pentagram replay the exact backends are at round-off, every static backend with
    high-accuracy settings is within the conformance tolerance (1e-6 relative) and so ranks above
    the dynamic ntznn (whose transient from a zero state is part of its record), and warm OSQP
    needs fewer iterations than cold OSQP on the very same QPs."""
    problem = load_problem("pentagram")
    entries = [
        e
        for e in load_solver_config("high-accuracy")
        if e.label in ("exact", "exact-lu", "osqp", "clarabel", "proxsuite", "qpsolvers:daqp", "ntznn")
    ]
    runs = open_loop(problem, entries, steps=600)
    table = open_loop_table(problem, runs).set_index("solver")
    assert set(table.index) >= {
        "exact",
        "exact-lu",
        "osqp (warm)",
        "osqp (cold)",
        "proxsuite (warm)",
        "proxsuite (cold)",
        "clarabel",
        "qpsolvers:daqp",
        "ntznn",
    }
    assert (table.loc[["exact", "exact-lu"], "primal_error_rel_max"] <= 1e-11).all()
    static = [s for s in table.index if s != "ntznn"]
    assert (table.loc[static, "primal_error_rel_max"] <= 1e-6).all()
    assert table.loc["ntznn", "primal_error_rel_max"] > table.loc[static, "primal_error_rel_max"].max()
    assert (table.loc[static, "success_rate"] == 1.0).all()
    # ntznn calls every step solved, but its start-up transient is off the exact solution: checked
    assert table.loc["ntznn", "reported_solved_rate"] == 1.0 > table.loc["ntznn", "success_rate"]
    assert table.loc["osqp (warm)", "iterations_mean"] < table.loc["osqp (cold)", "iterations_mean"]
    ranks = table["rank_runtime"].to_numpy()
    assert sorted(ranks) == sorted(table["solve_time_median_us"].rank(method="min").astype(int))


def test_warm_cold_variants_follow_capabilities():
    labels = lambda name: [label for label, _, _ in warm_cold_variants(SolverEntry(name, name, {}))]  # noqa: E731
    assert labels("osqp") == ["osqp (warm)", "osqp (cold)"]
    assert labels("clarabel") == ["clarabel"]  # no warm start to compare
    assert labels("ntznn") == ["ntznn"]
    # qpsolvers' DAQP and quadprog interfaces ignore initvals; its OSQP interface uses them
    assert labels("qpsolvers:daqp") == ["qpsolvers:daqp"] and labels("qpsolvers:quadprog") == ["qpsolvers:quadprog"]
    assert labels("qpsolvers:osqp") == ["qpsolvers:osqp (warm)", "qpsolvers:osqp (cold)"]


def test_reference_sequence_cache_is_keyed_by_hash_and_exact(tmp_path):
    problem = load_problem("three-axis-circle")
    fresh = reference_sequence(problem, 50, tmp_path)
    cached = reference_sequence(problem, 50, tmp_path)
    assert len(list((tmp_path / "sequences").glob("*.npz"))) == 1
    for a, b in zip(fresh.qps, cached.qps):
        np.testing.assert_array_equal(a.A, b.A)
        np.testing.assert_array_equal(a.b, b.b)
        np.testing.assert_array_equal(a.q, b.q)
    other = load_problem("three-axis-circle", ["gains.omega=0"])
    reference_sequence(other, 50, tmp_path)
    assert len(list((tmp_path / "sequences").glob("*.npz"))) == 2


@pytest.fixture(
    scope="module", params=[pytest.param(4.0, id="4s"), pytest.param(None, id="20s", marks=pytest.mark.slow)]
)
def noisy_pentagram(request):
    """ntznn and znn on the paper's noisy pentagram, and their noise-free twins: the first 4 s
    in the default run (past the 2 s the tracking claims start at; the theory's steady residuals
    are measured over the last second), the full 20 s under ``-m slow``."""
    problem = load_problem("pentagram-noisy", [] if request.param is None else [f"time.duration={request.param}"])
    instance = instantiate(problem)
    out = {}
    for name in ("ntznn", "znn"):
        out[name] = (
            rollout(
                problem,
                create_backend(name, **problem.noise.backend_settings(backend_capabilities(name))),
                instance=instance,
            ),
            rollout(problem, create_backend(name), instance=instance, noise=None),
        )
    return problem, instance, out


def test_ntznn_rejects_the_noisy_pentagrams_noise_and_znn_does_not(noisy_pentagram):
    problem, _, runs = noisy_pentagram
    ratio = {}
    for name, (noisy, clean) in runs.items():
        assert noisy.completed and clean.completed
        after = noisy.t >= 2.0
        ratio[name] = noisy.tracking_error[after].max() / clean.tracking_error[after].max()
    assert ratio["ntznn"] < 10, ratio
    assert ratio["znn"] > 10, ratio


def test_theory_against_measurement_within_10_percent(noisy_pentagram):
    """Linear noise: ntznn settles at iota/(alpha beta); constant noise: znn at p/gamma and ntznn
    back at its noise-free level; znn under linear noise follows iota (t - 1/gamma)/gamma."""
    problem, instance, runs = noisy_pentagram
    rows = [
        theory_row("ntznn", create_backend("ntznn").settings, "linear", 1.0, *runs["ntznn"]),
        theory_row("znn", create_backend("znn").settings, "linear", 1.0, *runs["znn"]),
    ]
    constant = NoiseSetting("dynamics", Noise("constant", 1.0))
    for name in ("ntznn", "znn"):
        noisy = rollout(problem, create_backend(name, noise=constant.model.spec()), instance=instance, noise=constant)
        rows.append(theory_row(name, create_backend(name).settings, "constant", 1.0, noisy, runs[name][1]))
    table = pd.DataFrame(rows)
    assert np.all(np.abs(table["ratio"] - 1.0) < 0.1), table
    assert table.loc[(table.solver == "ntznn") & (table.model == "linear"), "predicted"].item() == pytest.approx(
        1 / 4900
    )


def test_a_channel_a_backend_lacks_is_labelled(noisy_pentagram):
    problem, instance, _ = noisy_pentagram
    run = rollout(problem, create_backend("exact"), instance=instance)
    assert run.status == NOT_APPLICABLE and "dynamics noise channel" in run.reason


@pytest.mark.parametrize("channel", ["acceleration", "measurement"])
def test_every_backend_has_the_other_channels(channel):
    """Noise on the applied accelerations or on the measured joints reaches every backend and
    shows in the tracking error, growing with its amplitude."""
    problem = load_problem("three-axis-circle", ["time.duration=1.0", "metrics.transient=0.5"])
    errors = []
    for amplitude in (0.0, 1e-3, 1e-1):
        noise = NoiseSetting(channel, Noise("gaussian", amplitude, seed=3)) if amplitude else None
        run = rollout(problem, create_backend("exact"), noise=noise)
        assert run.completed
        errors.append(run.tracking_error[run.t >= 0.5].max())
    assert errors[0] < errors[1] < errors[2]


def _strip_timings(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` without what a clock measured: the wall times (``*time*``, not ``t``), the thread's
    CPU times (``*cpu*``: the steps' clocks and the timing summary's worst cases, with the step and
    iterations where they fell) and the 1 kHz miss rate computed from them."""
    clocked = [c for c in frame.columns if ("time" in c and c != "t") or "cpu" in c or c == "miss_rate_1khz"]
    return frame.drop(columns=clocked)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_same_problem_settings_and_seed_give_identical_results(tmp_path):
    """Bit for bit, apart from timings: the random initial configurations, a random noise model
    and every solver's output are reproducible from the recorded seed."""
    args = [
        "run",
        "point-to-point",
        "--solvers",
        "exact,osqp,ntznn",
        "--quiet",
        "--set",
        "time.duration=0.3",
        "--set",
        'noise.channel="acceleration"',
        "--set",
        'noise.kind="uniform"',
        "--set",
        "noise.amplitude=0.1",
    ]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    for name in ("steps.parquet", "open_loop.parquet"):
        a, b = (_strip_timings(pd.read_parquet(tmp_path / d / name)) for d in ("a", "b"))
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    for name in ("summary.csv", "open_loop.csv"):
        a, b = (_strip_timings(pd.read_csv(tmp_path / d / name)) for d in ("a", "b"))
        a = a.drop(columns=[c for c in a.columns if c.startswith("rank_runtime")])
        b = b.drop(columns=[c for c in b.columns if c.startswith("rank_runtime")])
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    meta = json.loads((tmp_path / "a" / "run.json").read_text())
    assert meta["seed"] == 7 and meta["resolved_problem"]["noise"]["seed"] == 7


DEFAULT_REPORTS = ("pentagram-torque",)


@pytest.mark.parametrize(
    "name",
    # the pentagram with bounds and torque rows by default (every section the equality-only
    # pentagram's report has, and the limits'; the pentagram's own report is drawn by the README's
    # main command, which CI runs); the others (the equality-only pentagram, the 1000-arm swarm
    # 15 s, the MuJoCo plant, the binding and noisy variants) with -m slow, so that the default
    # run stays under four minutes
    [n if n in DEFAULT_REPORTS else pytest.param(n, marks=pytest.mark.slow) for n in builtin_problem_names()],
)
def test_report_renders_completely_for_every_builtin_problem(tmp_path, name):
    """Every figure the report links exists and is a real picture; no table is empty."""
    out = tmp_path / name
    assert main(
        [
            "run",
            name,
            "--solvers",
            "exact,osqp,ntznn",
            "--quiet",
            "--set",
            "time.duration=0.25",
            "--set",
            "metrics.transient=0.1",
            "--out",
            str(out),
        ]
    ) in (0, 3)
    report = (out / "report.md").read_text()
    linked = [line.split("](figures/")[1].rstrip(")") for line in report.splitlines() if "](figures/" in line]
    assert len(linked) >= 5
    for fig in linked:
        assert (out / "figures" / fig).stat().st_size > 10_000, fig
    for block in report.split("\n\n"):
        rows = [line for line in block.splitlines() if line.startswith("|")]
        if rows:
            assert len(rows) >= 3, f"empty table in {name}: {block[:200]}"
    if name == "pentagram-noisy":
        assert "## Noise: theory against measurement" in report and "not-applicable" in report


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_rerenders_from_saved_records(tmp_path):
    out = tmp_path / "run"
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact,osqp",
                "--quiet",
                "--set",
                "time.duration=0.3",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    first = (out / "report.md").read_text()
    (out / "report.md").unlink()
    for fig in (out / "figures").iterdir():
        fig.unlink()
    assert main(["report", str(out)]) == 0
    assert (out / "report.md").read_text() == first
    assert (out / "figures" / "fig3_osqp.png").exists() and (out / "figures" / "accuracy_runtime.png").exists()


def test_report_of_a_directory_without_results_is_a_clear_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no run.json here" in capsys.readouterr().err


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_robustness_command(tmp_path):
    out = tmp_path / "rob"
    assert (
        main(
            [
                "robustness",
                "three-axis-circle",
                "--solvers",
                "exact,ntznn,znn",
                "--quiet",
                "--models",
                "constant,linear",
                "--channels",
                "dynamics,acceleration",
                "--amplitudes",
                "0.1,1",
                "--set",
                "time.duration=1.5",
                "--set",
                "metrics.transient=0.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    table = pd.read_csv(out / "robustness.csv")
    assert len(table) == 2 * 2 * 2 * 3
    labelled = table[(table.channel == "dynamics") & (table.solver == "exact")]
    assert (labelled["status"] == "not-applicable").all()
    assert (table[table.channel == "acceleration"]["status"] == "solved").all()
    theory = pd.read_csv(out / "theory.csv")
    assert set(theory["solver"]) == {"ntznn", "znn"} and len(theory) == 2 * 2 * 2
    assert (out / "figures" / "robustness_tracking.png").stat().st_size > 10_000
    assert "Not applicable" in (out / "report.md").read_text()


def test_robustness_report_rerenders(tmp_path):
    out = tmp_path / "rob"
    assert (
        main(
            [
                "robustness",
                "three-axis-circle",
                "--solvers",
                "exact,znn",
                "--quiet",
                "--models",
                "constant",
                "--channels",
                "dynamics",
                "--amplitudes",
                "1",
                "--set",
                "time.duration=0.5",
                "--set",
                "metrics.transient=0.2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    first = (out / "report.md").read_text()
    (out / "report.md").unlink()
    assert main(["report", str(out)]) == 0
    assert (out / "report.md").read_text() == first
