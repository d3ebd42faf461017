"""Sweeps: the cross product runs on every executor with the same results, resumes after being
killed half-way without losing or duplicating a cell, and records a failing cell."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import tomllib
from importlib.resources import files
from pathlib import Path

import pandas as pd
import pytest

from qpbench.analysis.timing import TIMING_COLUMNS
from qpbench.apps.sweep import SweepFileError, load_sweep, pending_cells, run_sweep
from qpbench.spec.problem import load_problem

SWEEP = textwrap.dedent("""
    name = "small"
    problems = ["pentagram", "point-to-point", "three-axis-circle"]
    solvers = ["exact,osqp", "ntznn"]
    seeds = [0, 1]
    overrides = ["time.duration=0.05", "metrics.transient=0"]
""")
TIMINGS = [
    "solve_time_median_us",
    "solve_time_p95_us",
    "solve_time_p99_us",
    "solve_time_max_us",
    "setup_time_us",
    "build_time_median_us",
    *TIMING_COLUMNS,  # the CPU clocks and the worst cases (qpbench.analysis.timing), measured too
]


def comparable(results: pd.DataFrame) -> pd.DataFrame:
    return (
        results.drop(columns=[c for c in TIMINGS if c in results.columns])
        .sort_values(["cell", "solver"])
        .reset_index(drop=True)
    )


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "small.toml"
    path.write_text(SWEEP)
    return path


@pytest.fixture(scope="module")
def inprocess(sweep_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("inprocess")
    return run_sweep(load_sweep(sweep_file), out, executor="inprocess"), out


def test_cross_product(sweep_file, inprocess):
    sweep = load_sweep(sweep_file)
    assert len(sweep.cells) == 3 * 2 * 2
    assert len({c.id for c in sweep.cells}) == 12
    results, out = inprocess
    assert results["cell"].nunique() == 12 and len(results) == 3 * 2 * (2 + 1)
    assert (results["status"] == "solved").all()
    assert (out / "report.md").read_text().count("| ") > 20
    assert (out / "figures" / "performance_profile.png").exists()
    # the seed reaches the random initial configurations of the point-to-point task
    p2p = results[(results["problem"] == "point-to-point") & (results["solver"] == "exact")]
    assert p2p["tracking_error_final"].nunique() == 2


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_dask_local_cluster_matches_inprocess(sweep_file, inprocess, tmp_path):
    results, _ = inprocess
    distributed = run_sweep(load_sweep(sweep_file), tmp_path / "dask", executor="dask", workers=2)
    pd.testing.assert_frame_equal(comparable(distributed), comparable(results), check_exact=True)


def test_local_processes_match_inprocess(sweep_file, inprocess, tmp_path):
    results, _ = inprocess
    pooled = run_sweep(load_sweep(sweep_file), tmp_path / "pool", executor="processes", workers=2)
    pd.testing.assert_frame_equal(comparable(pooled), comparable(results), check_exact=True)


def test_killed_sweep_resumes_where_it_stopped(tmp_path):
    """A sweep killed half-way keeps its finished cells; run again, it runs only the others and
    ends with every cell exactly once, equal to an uninterrupted run."""
    path = tmp_path / "slow.toml"
    path.write_text(SWEEP.replace("time.duration=0.05", "time.duration=0.4"))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "qpbench.cli",
            "sweep",
            str(path),
            "--out",
            str(out),
            "--executor",
            "inprocess",
            "--quiet",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "cells").glob("*.csv"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((out / "cells").glob("*.csv")))
    sweep = load_sweep(path)
    runs = sum(not c.same_as for c in sweep.cells)  # 8: the second seed of pentagram, three-axis-circle repeats
    assert runs == 8
    assert 3 <= done < runs, f"{done} cells done when killed"
    assert not (out / "results.csv").exists()
    assert len(pending_cells(sweep, out)) == runs - done
    ran = []
    resumed = run_sweep(sweep, out, executor="inprocess", on_cell=ran.append)
    assert len(ran) == runs - done
    assert resumed["cell"].nunique() == 12 and not resumed.duplicated(["cell", "solver"]).any()
    fresh = run_sweep(load_sweep(path), tmp_path / "fresh", executor="inprocess")
    pd.testing.assert_frame_equal(comparable(resumed), comparable(fresh), check_exact=True)


def test_a_failing_cell_is_recorded_not_fatal(tmp_path):
    """A problem whose path is out of the arms' reach fails in inverse kinematics: its cells are
    recorded with the reason, and every other cell still runs."""
    path = tmp_path / "bad.toml"
    path.write_text(
        SWEEP.replace('solvers = ["exact,osqp", "ntznn"]', 'solvers = ["exact"]').replace(
            '"three-axis-circle"]', f'"{tmp_path / "unreachable.toml"}"]'
        )
    )
    (tmp_path / "unreachable.toml").write_text(
        (files("qpbench.problems") / "three-axis-circle.toml")
        .read_text()
        .replace("centre = [0.1, -0.1, 0.08]", "centre = [0.1, -0.1, 1.08]")
        .replace('name = "three-axis-circle"', 'name = "unreachable"')
    )
    results = run_sweep(load_sweep(path), tmp_path / "out", executor="inprocess")
    failed = results[results["status"] == "cell-failed"]
    assert len(failed) == 2  # both seeds of the unreachable problem
    assert failed["reason"].str.contains("UnreachableTargetError: arm 1").all()
    assert (results[results["status"] != "cell-failed"]["status"] == "solved").all()
    # the problem draws nothing from its seed: seed 0's cell ran (and failed), seed 1's repeats it
    assert len(list((tmp_path / "out" / "cells").glob("*.failed.json"))) == 1
    assert failed["same_as"].fillna("").tolist() == ["", failed["cell"].iloc[0]]
    assert "## Failed cells" in (tmp_path / "out" / "report.md").read_text()


def test_bad_sweep_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nproblems = ["pentagram"]\nsolvers = ["gurobi"]\n')
    with pytest.raises(Exception, match="unknown solver 'gurobi'"):
        load_sweep(path)
    path.write_text('name = "x"\nproblems = ["pentagram"]\nsolvers = ["exact"]\nseeds = [-1]\n')
    with pytest.raises(SweepFileError, match="field 'seeds'"):
        load_sweep(path)


# --- Results you can trust: hostile backends (tests/fixtures/sweep_plugin) and hostile files ---------

HOSTILE = Path(__file__).resolve().parents[1] / "fixtures" / "sweep_plugin"
TINY = textwrap.dedent("""
    name = "hostile"
    problems = ["pentagram"]
    solvers = {solvers}
    seeds = {seeds}
    overrides = ["time.duration=0.05", "metrics.transient=0", "initial.mode='random'"]
""")  # a random start: each seed is a cell of its own (a seed that cannot change a cell runs once)


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """The hostile backends registered as a plugin: a copy of the package and its .dist-info
    (entry points from its pyproject.toml) on PYTHONPATH."""
    site = tmp_path_factory.mktemp("hostile-site")
    shutil.copytree(HOSTILE / "qpbench_sweep_hostile", site / "qpbench_sweep_hostile")
    project = tomllib.loads((HOSTILE / "pyproject.toml").read_text())["project"]
    dist = site / f"qpbench_sweep_hostile-{project['version']}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    points = project["entry-points"]["qpbench.backends"]
    (dist / "entry_points.txt").write_text("[qpbench.backends]\n" + "".join(f"{k} = {v}\n" for k, v in points.items()))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    return site, env


@pytest.fixture
def with_hostile(hostile, monkeypatch):
    """The hostile plugin visible to this process and to the processes it starts."""
    site, env = hostile
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", env["PYTHONPATH"])
    return site


def sweep_cli(args, env, cwd=None, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "qpbench.cli", "sweep", *map(str, args), "--quiet"],
        env=env,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def wait_until(condition, timeout=60.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def test_cell_id_hashes_what_determines_the_result_not_paths(tmp_path, monkeypatch):
    """An edited solver file gives new cells (its stale results are not reused); the same sweep
    loaded from another directory keeps its ids (its finished cells are found)."""
    home = tmp_path / "home"
    home.mkdir()
    (home / "cfg.toml").write_text('[[solver]]\nbackend = "osqp"\nsettings = { eps_abs = 1e-5 }\n')
    (home / "s.toml").write_text(TINY.format(solvers='["cfg.toml"]', seeds="[0]"))
    monkeypatch.chdir(tmp_path)
    first = [c.id for c in load_sweep("home/s.toml").cells]
    monkeypatch.chdir(home)
    assert [c.id for c in load_sweep("s.toml").cells] == first
    moved = tmp_path / "elsewhere"
    shutil.copytree(home, moved)
    assert [c.id for c in load_sweep(moved / "s.toml").cells] == first
    out = tmp_path / "out"
    ran = []
    loaded = load_sweep("s.toml")
    run_sweep(loaded, out, executor="inprocess", on_cell=ran.append)
    (home / "cfg.toml").write_text('[[solver]]\nbackend = "osqp"\nsettings = { eps_abs = 1e-9 }\n')
    edited = load_sweep("s.toml")
    assert [c.id for c in edited.cells] != first
    assert len(pending_cells(edited, out)) == 1
    again = run_sweep(edited, out, executor="inprocess", on_cell=ran.append)
    assert len(ran) == 2 and again["cell"].tolist() == [edited.cells[0].id]
    # a cell loaded before its file was edited is not run with the edited file
    (home / "cfg.toml").write_text('[[solver]]\nbackend = "osqp"\nsettings = { eps_abs = 1e-7 }\n')
    stale = run_sweep(loaded, tmp_path / "stale", executor="inprocess")
    assert stale["status"].tolist() == ["cell-failed"]
    assert "inputs changed since the sweep was loaded" in stale["reason"].iloc[0]


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_failed_and_diverged_solver_runs_count(hostile, tmp_path):
    """Failed and diverged solver runs inside cells give exit 3 and are counted and listed; every
    random draw's seed is recorded with the results, the versions of every solver and the machine
    once in sweep.json."""
    _, env = hostile
    path = tmp_path / "s.toml"
    path.write_text(
        TINY.format(solvers='["exact,sweep-fail,sweep-diverge"]', seeds="[0]")
        + '[[noise]]\nchannel = "acceleration"\nkind = "gaussian"\namplitude = 1e-4\nseed = 7\n'
    )
    proc = sweep_cli([path, "--out", tmp_path / "out", "--executor", "inprocess"], env)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 3, stderr
    assert "3 solver runs in the done cells: 1 solved, 1 failed, 1 diverged" in stdout
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## Failed or diverged solver runs" in report and "sweep-fail refuses step 2" in report
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert results.set_index("solver")["status"].to_dict() == {
        "exact": "solved",
        "sweep-fail": "failed",
        "sweep-diverge": "diverged",
    }
    assert (results["seed"] == 0).all() and (results["noise_seed"] == 7).all()
    manifest = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert set(manifest["solvers"]) == {"exact", "sweep-fail", "sweep-diverge"}
    assert manifest["distributions"] == {"qpbench": manifest["qpbench"], "qpbench-sweep-hostile": "0.1"}
    assert manifest["packages"]["qpbench-sweep-hostile"] == "0.1" and manifest["machine"]["cpu_count"] >= 1
    assert manifest["threads"] == 1 and isinstance(manifest["blas"], list)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_crashing_cells_fail_alone_with_local_processes(hostile, tmp_path):
    """A native abort and a SystemExit in a backend fail their cells only: the pool survives
    (no BrokenProcessPool), every other cell runs, and the exit status is 3."""
    _, env = hostile
    path = tmp_path / "s.toml"
    path.write_text(TINY.format(solvers='["sweep-abort", "exact", "sweep-exit"]', seeds="[0, 1]"))
    proc = sweep_cli([path, "--out", tmp_path / "out", "--executor", "processes", "--workers", "2"], env)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 3, stderr
    assert "Traceback" not in stderr, stderr
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert len(results) == 6
    aborted = results[results["solvers_spec"] == "sweep-abort"]
    assert (aborted["status"] == "cell-failed").all()
    assert aborted["reason"].str.contains("worker process killed by SIGABRT").all()
    exited = results[results["solvers_spec"] == "sweep-exit"]
    assert (~exited["status"].isin(["solved", "pending"])).all() and exited["reason"].str.contains("SystemExit").all()
    assert (results[results["solvers_spec"] == "exact"]["status"] == "solved").all()
    # the abort fails its cells; the SystemExit is caught by the guard around the solve, so its
    # cells finish with a failed solver run
    assert "6 cells: 4 done, 2 failed; 4 solver runs in the done cells: 2 solved, 2 failed" in stdout


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_killed_dask_worker_fails_its_cell(with_hostile, tmp_path):
    sweep_path = tmp_path / "s.toml"
    sweep_path.write_text(TINY.format(solvers='["sweep-abort", "exact"]', seeds="[0]"))
    results = run_sweep(load_sweep(sweep_path), tmp_path / "out", executor="dask", workers=1)
    status = results.set_index("solvers_spec")["status"]
    assert status["exact"] == "solved" and status["sweep-abort"] == "cell-failed"
    assert "KilledWorker" in results.set_index("solvers_spec").loc["sweep-abort", "reason"]


def _slow_sweep(tmp_path, cells: int, delay: float) -> Path:
    """``cells`` cells (seeds) of the tiny pentagram with ``sweep-slow`` sleeping ``delay`` s a step."""
    config = tmp_path / "slow.toml"
    config.write_text(f'[[solver]]\nbackend = "sweep-slow"\nsettings = {{ delay = {delay} }}\n')
    path = tmp_path / "sweep.toml"
    path.write_text(TINY.format(solvers=f'["{config}"]', seeds=list(range(cells))))
    return path


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_ctrl_c_keeps_finished_cells_and_stops_the_rest(hostile, tmp_path):
    """SIGINT to `qpbench sweep` (local processes): finished cells are kept, no cell starts after
    it, the workers are terminated, results.csv and report.md are written with the rest marked
    interrupted, and the exit status is 130."""
    _, env = hostile
    log = tmp_path / "started.log"
    env = dict(env, QPBENCH_SWEEP_HOSTILE_LOG=str(log))
    path = _slow_sweep(tmp_path, 6, 0.02)  # 51 steps: about 1 s a cell
    out = tmp_path / "out"
    proc = sweep_cli([path, "--out", out, "--executor", "processes", "--workers", "2"], env)
    assert wait_until(lambda: len(list((out / "cells").glob("*.csv"))) >= 1, 240), (
        proc.stderr.read() if proc.poll() else ""
    )
    workers = children(proc.pid)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    started = len(log.read_text().split())
    assert proc.returncode == 130, stderr
    assert "sweep interrupted" in stderr and "Traceback" not in stderr
    done = len(list((out / "cells").glob("*.csv")))
    assert 1 <= done < 6
    results = pd.read_csv(out / "results.csv")
    cells = results.groupby("cell")["status"].first()
    assert len(cells) == 6 and (cells == "interrupted").sum() == 6 - done
    assert "interrupted" in (out / "report.md").read_text()
    assert json.loads((out / "sweep.json").read_text())["state"] == "interrupted"
    assert workers and wait_until(lambda: not any(alive(p) for p in workers), 10)
    time.sleep(1.0)
    assert len(list((out / "cells").glob("*.csv"))) == done and len(log.read_text().split()) == started
    assert started <= done + 2  # at most the two cells running at the interrupt were started and not finished


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_killed_sweep_leaves_no_orphan_workers(hostile, tmp_path):
    """SIGKILL to `qpbench sweep` (local processes): its workers die with it."""
    _, env = hostile
    log = tmp_path / "started.log"
    env = dict(env, QPBENCH_SWEEP_HOSTILE_LOG=str(log))
    path = _slow_sweep(tmp_path, 4, 0.05)
    proc = sweep_cli([path, "--out", tmp_path / "out", "--executor", "processes", "--workers", "2"], env)
    assert wait_until(lambda: log.exists() and len(log.read_text().split()) >= 2, 240)
    workers = children(proc.pid)
    assert len(workers) == 2
    proc.kill()
    proc.wait()
    assert wait_until(lambda: not any(alive(p) for p in workers), 10), [p for p in workers if alive(p)]


def test_empty_or_corrupt_cell_files(tmp_path, capsys):
    """Under `sweep` an empty or corrupt cell file is reported by name and its cell run again;
    under `report` a corrupt cell file or sweep.json is an error naming the file."""
    from qpbench.apps.sweep import load_sweep_dir
    from qpbench.cli import main

    path = tmp_path / "s.toml"
    path.write_text(TINY.format(solvers='["exact"]', seeds="[0, 1, 2]"))
    out = tmp_path / "out"
    sweep = load_sweep(path)
    run_sweep(sweep, out, executor="inprocess")
    assert [c.id for c in load_sweep_dir(out)[0].cells] == [c.id for c in sweep.cells]
    empty, garbled, foreign = (out / "cells" / f"{c.id}.csv" for c in sweep.cells)
    empty.write_text("")
    garbled.write_bytes(b"\x00\xff\xfe not,a\ncell")
    foreign.write_text(empty.with_name("x").as_posix() + "\n")
    capsys.readouterr()
    ran = []
    results = run_sweep(load_sweep(path), out, executor="inprocess", on_cell=ran.append)
    warned = capsys.readouterr().err
    assert len(ran) == 3 and (results["status"] == "solved").all() and len(results) == 3
    for file in (empty, garbled, foreign):
        assert f"{file}: " in warned
    garbled.write_text("cell,solver,status\nsomething-else,exact,solved\n")
    assert main(["report", str(out)]) == 2
    assert f"{garbled}: does not hold the rows of cell" in capsys.readouterr().err
    (out / "sweep.json").write_text('{"name": "s", "cells": [')
    assert main(["report", str(out)]) == 2
    assert f"{out / 'sweep.json'}: is not a readable sweep manifest" in capsys.readouterr().err


def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    from qpbench.cli import main

    path = tmp_path / "s.toml"
    path.write_text(TINY.format(solvers='["exact"]', seeds="[0]"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.time()
    code = main(
        [
            "sweep",
            str(path),
            "--out",
            str(tmp_path / "out"),
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
            "--connect-timeout",
            "1",
            "--quiet",
        ]
    )
    assert code == 2 and time.time() - start < 60
    err = capsys.readouterr().err
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port} within 1 s" in err and "dask scheduler" in err
    assert (
        main(["sweep", str(path), "--workers", "0"]) == 2 and "--workers must be a positive" in capsys.readouterr().err
    )


def _double_or_abort(item):
    if item == "abort":
        os.abort()
    return 2 * item


def test_worker_pool_survives_a_crashing_item():
    """The pool behind `--executor processes`: an item whose worker aborts yields a WorkerCrash
    naming the signal; a fresh worker runs the others; no worker is left when it ends."""
    from qpbench.engine.workers import WorkerCrash, WorkerPool

    before = set(children(os.getpid()))
    results = dict(WorkerPool(_double_or_abort, 2).imap_unordered([1, "abort", 3, 4]))
    assert results["abort"] == WorkerCrash("worker process killed by SIGABRT")
    assert {k: v for k, v in results.items() if k != "abort"} == {1: 2, 3: 6, 4: 8}
    assert not {p for p in children(os.getpid()) if alive(p)} - before


def test_report_keeps_the_environment_the_sweep_recorded(tmp_path, capsys):
    """`qpbench report` on a sweep directory rewrites its tables from the cells but keeps the
    versions, BLAS and machine the sweep ran with (not the re-rendering process's)."""
    from qpbench.apps.rerender import directory_kind
    from qpbench.apps.sweep import ENVIRONMENT_FIELDS
    from qpbench.cli import main

    path = tmp_path / "s.toml"
    path.write_text(TINY.format(solvers='["exact"]', seeds="[0]"))
    out = tmp_path / "out"
    run_sweep(load_sweep(path), out, executor="inprocess")
    assert directory_kind(out) == "sweep" and directory_kind(tmp_path) == "run"
    manifest = json.loads((out / "sweep.json").read_text())
    recorded = {name: manifest[name] for name in ENVIRONMENT_FIELDS}
    manifest["machine"] = {"node": "the machine the sweep ran on", "cpu_count": 64}
    manifest["blas"] = [{"internal_api": "recorded", "num_threads": 1}]
    (out / "sweep.json").write_text(json.dumps(manifest))
    assert main(["report", str(out)]) == 0
    again = json.loads((out / "sweep.json").read_text())
    assert again["machine"] == manifest["machine"] and again["blas"] == manifest["blas"]
    assert again["packages"] == recorded["packages"] and again["cells"] == manifest["cells"]
    capsys.readouterr()
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: no such directory" in capsys.readouterr().err


CHANNEL_SOLVERS = textwrap.dedent("""
    [[solver]]
    backend = "best-response"
    label = "lossy"
    settings = {{ channel = {{ {channel} }} }}
""")


@pytest.mark.parametrize(
    ("overrides", "channel", "repeats"),
    [
        # measured latency: this machine's timings, no run bit-reproducible; each seed runs
        (['realtime.latency="measured"'], "rounds = 1", False),
        # the solver's loss draws from communication.seed, the problem's seed by default
        (["communication.rounds=1"], "loss = 0.1", False),
        # the solver's loss has a seed of its own: the problem's seed changes nothing
        (["communication.rounds=1"], "loss = 0.1, seed = 3", True),
        # no [communication]: the channel's seed is the default's (0), whatever the problem's
        ([], "loss = 0.1", True),
        (["communication.rounds=1"], "rounds = 2", True),
    ],
)
def test_seeds_run_where_a_cell_is_not_deterministic(tmp_path, overrides, channel, repeats):
    """A measured latency, or a solver's lossy channel drawing from the problem's seed, makes each
    seed a run of its own; where nothing draws from the seed, the second seed repeats the first."""
    (tmp_path / "lossy.toml").write_text(CHANNEL_SOLVERS.format(channel=channel))
    path = tmp_path / "s.toml"
    path.write_text(
        f'name = "s"\nproblems = ["pentagram"]\nsolvers = ["{tmp_path / "lossy.toml"}"]\nseeds = [0, 1]\n'
        f"overrides = {json.dumps(['time.duration=0.02', *overrides])}\n"
    )
    sweep = load_sweep(path)
    first, second = sweep.cells
    assert first.same_as == ""
    assert second.same_as == (first.id if repeats else "")
    assert len(sweep.warnings) == int(repeats)


def test_a_repeated_cell_reads_as_the_cell_it_repeats(tmp_path):
    """A seed that cannot change a cell (constant noise draws nothing) repeats its result: its rows
    in results.csv and report.md's "Every cell" are the cell's that ran, value for value and type
    for type (the noise column read back empty, not a string), but for its own cell, seed, problem
    hash and noise seed (those of its own resolved problem)."""
    overrides = ["time.duration=0.02", "noise.channel='acceleration'", "noise.kind='constant'", "noise.amplitude=0.001"]
    path = tmp_path / "s.toml"
    path.write_text(
        f'name = "s"\nproblems = ["pentagram"]\nsolvers = ["exact"]\nseeds = [0, 1]\noverrides = {overrides!r}\n'
    )
    sweep = load_sweep(path)
    first, second = sweep.cells
    assert second.same_as == first.id
    results = run_sweep(sweep, tmp_path / "out", executor="inprocess")
    ran, repeat = (results[results["cell"] == c.id].reset_index(drop=True) for c in (first, second))
    own = load_problem("pentagram", [*overrides, "seed=1"])
    assert repeat["problem_hash"].tolist() == [own.hash] != ran["problem_hash"].tolist()
    assert repeat["seed"].tolist() == [1] and repeat["noise_seed"].tolist() == [own.spec.noise.seed] == [1]
    assert ran["noise"].isna().all() and repeat["noise"].isna().all()
    same = [c for c in results.columns if c not in ("cell", "seed", "problem_hash", "noise_seed", "same_as")]
    pd.testing.assert_frame_equal(repeat[same], ran[same])
    table = (tmp_path / "out" / "report.md").read_text().split("## Every cell")[1].split("\n\n")[1].splitlines()
    header = [h.strip() for h in table[0].strip("|").split("|")]
    rows = [dict(zip(header, (v.strip() for v in line.strip("|").split("|")))) for line in table[2:]]
    assert [(r["seed"], r["noise_seed"]) for r in rows] == [("0", "0"), ("1", "1")]
    assert [{k: v for k, v in r.items() if k not in ("seed", "noise_seed")} for r in rows] == [
        {k: v for k, v in rows[0].items() if k not in ("seed", "noise_seed")}
    ] * 2
