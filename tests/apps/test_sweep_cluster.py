"""Sweeps and clusters: ``qpbench sweep --set``, the warning where seeds cannot change a cell,
the workers' versions checked at connection, and docs/clusters.md's commands on a local
scheduler and two workers."""

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.apps.sweep import (
    SweepError,
    check_worker_versions,
    installed_versions,
    load_sweep,
    load_sweep_dir,
    run_sweep,
    seed_draws,
)
from qpbench.cli import main
from qpbench.core.version import __version__
from qpbench.engine.solver_config import resolve_solvers
from qpbench.spec.problem import load_problem

DOC = Path(__file__).resolve().parents[2] / "docs" / "clusters.md"
TINY = 'name = "tiny"\nproblems = {problems}\nsolvers = ["exact"]\nseeds = [0, 1]\noverrides = ["time.duration=0.02"]\n'


def test_set_applies_to_every_cell_after_the_files_overrides(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(TINY.format(problems='["pentagram", "point-to-point"]'))
    sweep = load_sweep(path, ["time.duration=0.01", "metrics.transient=0"])
    assert all(c.overrides[-2:] == ("time.duration=0.01", "metrics.transient=0") for c in sweep.cells)
    assert len({c.key for c in sweep.cells}) == len(sweep.cells)  # the overrides are part of each cell's key
    assert load_sweep(path).cells[0].key != sweep.cells[0].key


def test_set_is_checked_before_anything_runs(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(TINY.format(problems='["pentagram"]'))
    assert main(["sweep", str(path), "--set", "time.durration=1", "--out", str(tmp_path / "o")]) == 2
    assert "did you mean 'time.duration'?" in capsys.readouterr().err


def test_seeds_that_cannot_change_a_cell_run_it_once(tmp_path):
    """pentagram draws nothing from its seed: its cell runs once (seed 0) and seed 1's records that
    result, said so in the warning, results.csv (same_as) and report.md; point-to-point's random
    start makes its two seeds two runs."""
    path = tmp_path / "s.toml"
    path.write_text(TINY.format(problems='["pentagram", "point-to-point"]'))
    sweep = load_sweep(path)
    warnings = sweep.warnings
    assert len(warnings) == 1 and "cannot change the cells of pentagram x exact" in warnings[0]
    assert "seed 0 runs once" in warnings[0]
    first, second = (c for c in sweep.cells if c.problem == "pentagram")
    assert first.same_as == "" and second.same_as == first.id
    assert all(not c.same_as for c in sweep.cells if c.problem == "point-to-point")
    ran = []
    results = run_sweep(sweep, tmp_path / "out", executor="inprocess", on_cell=ran.append)
    assert sorted(c.id for c in ran) == sorted(c.id for c in sweep.cells if c is not second)
    assert results["cell"].nunique() == 4
    rows = results.set_index("cell")
    assert rows.loc[second.id, "seed"] == 1 and rows.loc[second.id, "same_as"] == first.id
    assert rows.loc[second.id, "tracking_error_max"] == rows.loc[first.id, "tracking_error_max"]
    assert not (tmp_path / "out" / "cells" / f"{second.id}.csv").exists()  # it was never run
    report = (tmp_path / "out" / "report.md").read_text()
    assert f"- {second.id}: same as {first.id}" in report
    reloaded, _ = load_sweep_dir(tmp_path / "out")
    assert [c.same_as for c in reloaded.cells] == [c.same_as for c in sweep.cells]
    assert seed_draws(load_problem("point-to-point")) == ["initial.mode = random"]
    assert seed_draws(load_problem("pentagram")) == []
    noisy = load_problem("pentagram", ["noise.channel='acceleration'", "noise.kind='gaussian'", "noise.amplitude=0.1"])
    assert seed_draws(noisy) == ["noise.kind = gaussian"]
    own = load_problem(
        "pentagram", ["noise.channel='acceleration'", "noise.kind='gaussian'", "noise.amplitude=0.1", "noise.seed=9"]
    )
    assert seed_draws(own) == []  # the noise has a seed of its own


def test_planning_creates_and_versions_each_solver_once_however_many_cells(tmp_path, monkeypatch):
    """Planning created every backend of a cell's configuration (twice) and asked each its version
    (twice) per cell: 10^4 cells took more than 100 s before any ran. Now each solver is created
    and versioned once per problem it applies to: 10 times the cells, the same backends."""
    import qpbench.apps.sweep as sweep_module
    import qpbench.engine.solver_config as solver_config

    calls = {"created": 0, "versioned": 0}
    real_create, real_version = solver_config.create_backend, sweep_module.backend_version
    real_factory = solver_config.backend_factory

    def create(name, **settings):
        calls["created"] += 1
        return real_create(name, **settings)

    def factory(name):
        made = real_factory(name)

        def counted(**settings):
            calls["created"] += 1
            return made(**settings)

        return counted

    def version(backend, seconds=None):
        calls["versioned"] += 1
        return real_version(backend, seconds)

    monkeypatch.setattr(solver_config, "create_backend", create)
    monkeypatch.setattr(solver_config, "backend_factory", factory)
    monkeypatch.setattr(sweep_module, "backend_version", version)
    counts = []
    for seeds in (list(range(4)), list(range(40))):
        path = tmp_path / f"s{len(seeds)}.toml"
        path.write_text(
            f'name = "s{len(seeds)}"\nproblems = ["pentagram", "point-to-point"]\nsolvers = ["quick", "exact,osqp"]\n'
            f"seeds = {seeds}\n"
        )
        calls.update(created=0, versioned=0)
        sweep = load_sweep(path)
        assert len(sweep.cells) == 2 * 2 * len(seeds) and len({c.key for c in sweep.cells}) == len(sweep.cells)
        counts.append(dict(calls))
    assert counts[0] == counts[1], counts
    assert counts[0]["versioned"] > 0


class Workers:
    """A client whose workers report the versions given (``Client.run``'s answer)."""

    def __init__(self, versions):
        self.versions = versions

    def run(self, function, *args):
        return {address: found for address, found in self.versions.items()}


def test_a_worker_with_another_version_is_refused_naming_both():
    mine = installed_versions(["osqp"])
    check_worker_versions(Workers({"tcp://a:1": dict(mine)}), ["osqp"])  # the same: accepted
    other = {**mine, "qpbench": "0.0.1"}
    with pytest.raises(
        SweepError, match=rf"worker tcp://b:2 .*qpbench 0.0.1 on the worker, {re.escape(__version__)} here"
    ):
        check_worker_versions(Workers({"tcp://a:1": dict(mine), "tcp://b:2": other}), ["osqp"])
    missing = {**mine, "osqp": None}
    with pytest.raises(SweepError, match=rf"osqp not installed on the worker, {re.escape(mine['osqp'])} here"):
        check_worker_versions(Workers({"tcp://c:3": missing}), ["osqp"])


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # a scheduler, two workers and a sweep of four cells (about a minute)
def test_the_guides_commands_on_a_local_scheduler_and_two_workers(tmp_path):
    commands = re.search(r"## Try it on one machine.*?```bash\n(.*?)```", DOC.read_text(), re.S).group(1).splitlines()
    port, dash = _port(), _port()
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(TINY.format(problems='["pentagram", "point-to-point"]'))
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")

    def argv(line: str) -> list[str]:  # the guide's line, on free ports, with this interpreter's dask and qpbench
        line = line.rstrip(" &").replace("8786", str(port)).replace("8787", str(dash))
        line = line.replace("sweeps/paper-tasks.toml", str(sweep)).replace("time.duration=0.5", "time.duration=0.02")
        words = line.split()
        head = [sys.executable, "-m", "dask"] if words[0] == "dask" else [sys.executable, "-m", "qpbench.cli"]
        return head + words[1:]

    started = []
    try:
        for line in commands[:3]:
            started.append(subprocess.Popen(argv(line), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            time.sleep(2)
        result = subprocess.run(
            argv(commands[3]) + ["--out", str(tmp_path / "out"), "--connect-timeout", "60", "--quiet"],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        for process in started:
            process.terminate()
        for process in started:
            process.wait(timeout=30)
    # 0, or 3 when a cell failed: on this shared machine a fresh worker's first solve (numba's
    # compilation, if its cache is cold) can pass the 60 s step budget, which fails that cell with the reason
    assert result.returncode in (0, 3), result.stderr[-2000:]
    assert re.search(
        rf"connected to tcp://127.0.0.1:{port}: 2 worker\(s\); dashboard http://127.0.0.1:{dash}/status", result.stderr
    )
    assert "cannot change the cells of pentagram x exact" in result.stderr
    rows = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and all(",solved," in row or ",failed," in row for row in rows[1:])


def test_settings_groups_in_a_sweep(tmp_path, capsys):
    """`settings_groups` (the file) or `--settings-groups`: each cell replays its open loop and
    reports qpbenchmark's metrics per group, the same figures as `qpbench run` on that cell's
    problem; report.md has them across cells; the groups are part of each cell's key; an unknown
    group is an error naming the field."""
    path = tmp_path / "g.toml"
    path.write_text(
        'name = "g"\nproblems = ["three-axis-circle"]\nsolvers = ["exact,osqp"]\n'
        'overrides = ["time.duration=0.05", "metrics.transient=0"]\nsettings_groups = ["high-accuracy"]\n'
    )
    sweep = load_sweep(path)
    (cell,) = sweep.cells
    assert cell.groups == ("default", "high-accuracy")
    assert load_sweep(path, settings_groups="").cells[0].key != cell.key  # none: another cell
    results = run_sweep(sweep, tmp_path / "out", executor="inprocess")
    osqp = results.set_index("solver").loc["osqp"]
    spec = RunSpec(
        load_problem("three-axis-circle", ["time.duration=0.05", "metrics.transient=0", "seed=0"]),
        tuple(resolve_solvers("exact,osqp")),
        "both",
        theory=False,
        limit_costs=False,
        settings_groups=("default", "high-accuracy"),
    )
    rows = {(r["group"], r["solver"]): r for r in execute(spec).settings_groups}
    for group in ("default", "high-accuracy"):
        assert osqp[f"{group}_success_rate"] == rows[(group, "osqp (warm)")]["success_rate"]
        assert osqp[f"{group}_steps"] == rows[(group, "osqp (warm)")]["steps"] > 0
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## qpbenchmark's metrics per settings group" in report and "| high-accuracy | osqp |" in report
    assert main(["sweep", str(path), "--settings-groups", "default,hi", "--out", str(tmp_path / "o2")]) == 2
    assert "--settings-groups: unknown group 'hi'" in capsys.readouterr().err
