"""The first run (issue 19): the default comparison, the default output folder and the guard of the
committed reference reports, numba's cache in the user's cache folder, a CLI that parses without
heavy imports, and the library surface (Rollout.to_frame, qpbench.engine.replay.replay)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import qpbench
from qpbench.backends import create_backend
from qpbench.cli import ARROW_POOL, ARROW_POOL_VARIABLE, DEFAULT_SOLVERS, RESULTS, build_parser, main
from qpbench.core.cachedirs import cache_root, numba_cache_dir
from qpbench.core.heap import arrow_pool
from qpbench.core.records import steps_frame
from qpbench.engine.replay import ReferenceSequence, reference_sequence, replay
from qpbench.engine.rundir import OutputDirectory, OutputDirectoryError, reference_report
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverConfigError, load_solver_config
from qpbench.spec.problem import load_problem

REPO = Path(__file__).resolve().parents[2]
TINY = ["--set", "time.duration=0.05", "--set", "metrics.transient=0", "--quiet", "--no-cache"]
CLOSED = ["--solvers", "exact", "--mode", "closed-loop", *TINY]
HEAVY = ("matplotlib", "pyarrow", "pinocchio", "mujoco", "numba")


# --- 1. the default run compares ---------------------------------------------------------------


def test_run_without_solvers_uses_the_quick_configuration():
    assert build_parser().parse_args(["run", "pentagram"]).solvers == DEFAULT_SOLVERS == "quick"


def test_quick_keeps_the_members_that_apply_to_the_problem():
    common = ["exact-structured", "osqp", "clarabel", "proxsuite", "qpsolvers:daqp"]
    assert [e.label for e in load_solver_config("quick", load_problem("pentagram"))] == [*common, "ntznn"]
    limited = [e.label for e in load_solver_config("quick", load_problem("pentagram-limited"))]
    assert limited == [*common, "fb-znn"]
    # by name only (no problem to judge by), every entry
    assert [e.label for e in load_solver_config("quick", "pentagram")] == [*common, "ntznn", "fb-znn"]


def test_applies_is_checked(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[[solver]]\nbackend = "exact"\napplies = "bounds"\n')
    with pytest.raises(
        SolverConfigError, match=r"solver\[1\]: field 'applies' must be one of \['limits', 'no-limits'\]"
    ):
        load_solver_config(str(path))
    path.write_text('[[solver]]\nbackend = "fb-znn"\napplies = "limits"\n')
    with pytest.raises(SolverConfigError, match="no solver applies to pentagram"):
        load_solver_config(str(path), load_problem("pentagram"))


# --- 2. output never lands on the reference reports by accident --------------------------------


def test_the_default_output_is_qpbench_results(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "three-axis-circle", *CLOSED]) == 0
    assert (tmp_path / RESULTS / "three-axis-circle" / "report.md").is_file()
    assert not (tmp_path / "reports").exists()
    assert "qpbench-results/" in (REPO / ".gitignore").read_text().splitlines()


def _run_dir(out: Path) -> Path:
    assert main(["run", "three-axis-circle", "--out", str(out), *CLOSED]) == 0
    return out


def test_a_run_directory_is_not_a_reference_report(tmp_path):
    out = _run_dir(tmp_path / "run")
    assert reference_report(out) is None
    assert json.loads((out / "run.json").read_text())["memory"]["arrow_pool"] == arrow_pool()  # (recorded)
    assert reference_report(tmp_path / "absent") is None
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("x")
    assert reference_report(tmp_path / "notes") is None


def test_the_committed_reports_are_reference_reports():
    for name in ("pentagram", "pentagram-limited", "pentagram-robustness", "sweep-paper-tasks"):
        assert reference_report(REPO / "reports" / name) is not None, name


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_pruned_report_is_refused_without_force(tmp_path, capsys):
    from qpbench.report.reference import prune

    out = _run_dir(tmp_path / "run")
    prune(out)
    assert "qpbench.report.reference pruned it" in reference_report(out)
    capsys.readouterr()
    assert main(["run", "three-axis-circle", "--out", str(out), *CLOSED]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "committed reference report" in err and "--force" in err
    assert not (out / "steps.parquet").exists()  # untouched
    assert main(["run", "three-axis-circle", "--out", str(out), "--force", *CLOSED]) == 0
    assert (out / "steps.parquet").exists() and reference_report(out) is None


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_records_recorded_but_absent_mark_a_reference_report(tmp_path):
    out = _run_dir(tmp_path / "run")
    assert "steps.parquet" in json.loads((out / "run.json").read_text())["files"]
    (out / "steps.parquet").unlink()
    assert "steps.parquet" in reference_report(out)
    with pytest.raises(OutputDirectoryError, match="--force"):
        OutputDirectory(out, "run", "any-hash", problem_name="three-axis-circle")


def test_a_report_git_tracks_is_a_reference_report_wherever_it_is(tmp_path):
    checkout = tmp_path / "checkout"
    out = _run_dir(checkout / "elsewhere" / "run")
    git = ["git", "-C", str(checkout)]
    subprocess.run([*git, "init", "-q"], check=True)
    assert reference_report(out) is None  # in a repository, not tracked
    subprocess.run([*git, "add", "elsewhere/run/report.md"], check=True)
    assert "git tracks its report.md" in reference_report(out)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_sweep_into_a_reference_report_is_refused(tmp_path, capsys):
    out = _run_dir(tmp_path / "run")
    (out / "steps.parquet").unlink()
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "s"\nproblems = ["three-axis-circle"]\nsolvers = ["exact"]\n')
    assert main(["sweep", str(sweep), "--out", str(out), "--executor", "inprocess", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--force" in err and not (out / "cells").exists()


# --- 3. a clean install: numba's cache in the user's cache folder -----------------------------


def _python(code: str, env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=300)


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "QPBENCH_CACHE", "XDG_CACHE_HOME")}
    env.update(extra)
    return env


KERNEL = """
import os, sys
sys.path.insert(0, {src!r})
import qpbench  # sets NUMBA_CACHE_DIR before numba is imported
import numba
import kernels
assert kernels.twice(2.0) == 4.0
print(os.environ["NUMBA_CACHE_DIR"])
print(numba.config.CACHE_DIR)
"""


def _kernel_module(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    (src / "kernels.py").write_text(
        "from qpbench.core._jit import kernel\n\n\n@kernel\ndef twice(x):\n    return 2.0 * x\n"
    )
    return src


def test_numba_caches_in_qpbench_cache(tmp_path):
    src = _kernel_module(tmp_path)
    cache = tmp_path / "cache"
    done = _python(KERNEL.format(src=str(src)), _clean_env(QPBENCH_CACHE=str(cache)), tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(cache / "numba")] * 2
    assert list((cache / "numba").rglob("kernels.twice-*.nbi"))  # the kernel is cached there
    assert not list(src.rglob("*.nbi")) and not list(src.rglob("*.nbc"))  # and not beside its source


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_numba_caches_in_the_platform_cache_folder(tmp_path):
    if sys.platform in ("win32", "darwin"):
        pytest.skip("the XDG cache folder is the rule on Linux and other Unixes")
    src = _kernel_module(tmp_path)
    xdg = tmp_path / "xdg"
    done = _python(KERNEL.format(src=str(src)), _clean_env(XDG_CACHE_HOME=str(xdg)), tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[0] == str(xdg / "qpbench" / "numba")
    assert list((xdg / "qpbench" / "numba").rglob("kernels.twice-*.nbi"))
    home = _python("import qpbench, os; print(os.environ['NUMBA_CACHE_DIR'])", _clean_env(), tmp_path)
    assert home.stdout.strip() == str(Path.home() / ".cache" / "qpbench" / "numba")


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_numba_cache_dir_the_user_set_is_kept(tmp_path):
    src = _kernel_module(tmp_path)
    mine = tmp_path / "mine"
    done = _python(
        KERNEL.format(src=str(src)),
        _clean_env(NUMBA_CACHE_DIR=str(mine), QPBENCH_CACHE=str(tmp_path / "cache")),
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(mine)] * 2
    assert list(mine.rglob("kernels.twice-*.nbi")) and not (tmp_path / "cache").exists()


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_numba_imported_first_still_caches_in_the_user_folder(tmp_path):
    src = _kernel_module(tmp_path)
    cache = tmp_path / "cache"
    code = "import numba\n" + KERNEL.format(src=str(src))
    done = _python(code, _clean_env(QPBENCH_CACHE=str(cache)), tmp_path)
    assert done.returncode == 0, done.stderr
    assert list((cache / "numba").rglob("kernels.twice-*.nbi")) and not list(src.rglob("*.nbi"))


def test_cache_root_follows_qpbench_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("QPBENCH_CACHE", str(tmp_path))
    assert cache_root() == tmp_path and numba_cache_dir() == tmp_path / "numba"


# --- 4. a fast CLI ---------------------------------------------------------------------------

IMPORTS = """
import json, sys
from qpbench.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


@pytest.mark.parametrize(
    "argv",
    [["--help"], ["run", "--help"], ["list"], ["run"], ["run", "pentagram", "--threads", "0"], ["frobnicate"]],
    ids=["help", "run-help", "list", "missing-argument", "bad-threads", "unknown-command"],
)
def test_parsing_imports_nothing_heavy(argv, tmp_path):
    done = _python(IMPORTS.format(argv=argv, heavy=HEAVY), dict(os.environ), tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []


POOL = """
from qpbench.cli import main
main(["list"])
import pyarrow
print(pyarrow.default_memory_pool().backend_name)
"""


@pytest.mark.parametrize("chosen", [None, "mimalloc"])
def test_a_command_allocates_arrow_memory_from_malloc_unless_the_user_chose(tmp_path, chosen):
    """A qpbench command's Parquet reads and writes use the C library's pool (whose freed pages
    the run hands back between its phases); a pool the user chose with pyarrow's own variable is kept."""
    env = {k: v for k, v in os.environ.items() if k != ARROW_POOL_VARIABLE}
    if chosen is not None:
        env[ARROW_POOL_VARIABLE] = chosen
    done = _python(POOL, env, tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == (chosen or ARROW_POOL)


def test_list_reads_metadata_and_load_imports(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "quick " in out and "exact-structured" in out and "installed:" not in out
    assert main(["list", "--load"]) == 0
    assert "installed:" in capsys.readouterr().out  # the qpsolvers family, with the backends imported


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_progress_bars_only_when_asked_off_a_terminal(tmp_path, capsys):
    args = ["run", "three-axis-circle", "--solvers", "exact", "--set", "time.duration=0.05", "--no-cache"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert "open loop / exact" not in capsys.readouterr().err  # stderr is not a terminal here
    assert main([*args, "--out", str(tmp_path / "b"), "--progress"]) == 0
    err = capsys.readouterr().err
    for label in (
        "three-axis-circle / exact",
        "three-axis-circle / reference",
        "three-axis-circle / open loop / exact",
    ):
        assert label in err, label


# --- 5. the library surface --------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_rollout():
    problem = load_problem("three-axis-circle", ["time.duration=0.02"])
    return problem, rollout(problem, create_backend("exact"))


def test_rollout_to_frame_is_the_steps_table(short_rollout):
    problem, run = short_rollout
    frame = run.to_frame()
    assert isinstance(frame, pd.DataFrame)
    assert len(frame) == (problem.steps + 1) * problem.arms.count
    pd.testing.assert_frame_equal(frame, steps_frame(run))
    assert frame["tracking_error"].to_numpy() == pytest.approx(run.tracking_error.ravel())
    every = run.to_frame(every=4)
    assert sorted(every["step"].unique()) == sorted({*range(0, problem.steps + 1, 4), problem.steps})
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="every must be a positive integer"):
            run.to_frame(every=bad)


def test_replay_lives_under_the_engine():
    """The open-loop replay is the engine's (qpbench.engine.replay), not the top-level API."""
    assert "replay" not in dir(qpbench) and "replay" not in qpbench.__all__
    problem = load_problem("three-axis-circle")
    sequence = reference_sequence(problem, steps=3)
    assert isinstance(sequence, ReferenceSequence) and len(sequence) == 4
    result = replay(create_backend("exact-lu"), sequence)
    assert result.status == ["solved"] * 4
    assert np.nanmax(result.metrics["primal_error_rel"]) < 1e-9


# --- 6. the README's two commands, as .ci/run runs them -----------------------------------------


def test_the_readme_opens_with_the_two_commands_ci_runs():
    import re

    blocks = re.findall(r"```bash\n(.*?)\n```", (REPO / "README.md").read_text(), re.S)
    main_command, test_command = blocks[0], blocks[1]
    assert main_command == "python3 -m venv .venv && . .venv/bin/activate && pip install . && qpbench run pentagram"
    assert test_command == 'python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]" && pytest'
    commands = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if not line.startswith("#")]
    steps = [
        "python3 -m venv .venv && . .venv/bin/activate && pip install .",
        "qpbench run pentagram --set time.duration=0.5 || main=$?",
        'python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]"',
        "lint-imports || lint=$?",
        "pytest || newest=$?",
        'python3 -m venv .venv-lock && . .venv-lock/bin/activate && pip install -c constraints/tested.txt -e ".[test]"',
        "pytest || locked=$?",
    ]
    where = [commands.index(step) for step in steps]
    assert where == sorted(where)  # in the README's order, in one clone and one venv; then under the lock
