"""Bad input gets a clear error naming the file, the field or the option, never a traceback or a
silent wrong result (issue "Results you can trust", the bad-input cases). Each hostile case is a
test; the backends needed are plugins installed for the test (a module and its dist-info on
``sys.path``, as pip would install them)."""

from __future__ import annotations

import json
import math
import shutil
import textwrap

import numpy as np
import pytest

from qpbench.backends import create_backend
from qpbench.cli import main
from qpbench.core.errors import BackendSettingError, ProblemFileError, RecordFileError, UnknownBackendError
from qpbench.engine.solver_config import SolverConfigError, load_solver_config, resolve_solvers
from qpbench.spec.problem import load_problem

TINY = ["--set", "time.duration=0.05", "--quiet", "--no-cache"]


def install_plugin(root, monkeypatch, module: str, source: str, entry_points: dict[str, str]) -> None:
    """A plugin distribution ``module`` (its code and dist-info with ``qpbench.backends`` entry
    points) on ``sys.path``."""
    (root / f"{module}.py").write_text(textwrap.dedent(source))
    dist = root / f"{module}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    lines = "".join(f"{name} = {target}\n" for name, target in entry_points.items())
    (dist / "entry_points.txt").write_text(f"[qpbench.backends]\n{lines}")
    monkeypatch.syspath_prepend(str(root))


# -- backend settings: checked against the type of their default -------------------------------

SETTINGS_PLUGIN = """
    import numpy as np
    from qpbench.backends import Backend, Solution
    from qpbench.backends.exact import ExactCholesky

    class Typed(ExactCholesky):
        name = "typed"
        DEFAULTS = {"flag": False, "count": 3, "scale": 1.0, "mode": "fast", "table": {}, "seed": None}
"""


@pytest.fixture
def typed_plugin(tmp_path, monkeypatch):
    install_plugin(
        tmp_path, monkeypatch, "qpbench_typed_plugin", SETTINGS_PLUGIN, {"typed": "qpbench_typed_plugin:Typed"}
    )


@pytest.mark.parametrize(
    "settings,expected",
    [
        ({"flag": "no"}, "a boolean"),  # bool("no") is True: it used to run with the flag on
        ({"flag": 0}, "a boolean"),
        ({"count": 2.5}, "an integer"),
        ({"count": True}, "an integer"),
        ({"scale": "1.0"}, "a number"),
        ({"scale": False}, "a number"),
        ({"mode": 1}, "a string"),
        ({"table": [1, 2]}, "a table"),
    ],
)
def test_plugin_setting_of_the_wrong_type_is_named(typed_plugin, settings, expected):
    ((key, value),) = settings.items()
    with pytest.raises(BackendSettingError) as info:
        create_backend("typed", **settings)
    message = str(info.value)
    assert "backend 'typed'" in message and f"setting {key!r}" in message and repr(value) in message
    assert f"must be {expected}" in message


def test_plugin_settings_of_the_right_type_are_kept(typed_plugin):
    backend = create_backend("typed", flag=True, count=4, scale=2, mode="slow", table={"a": 1}, seed=7)
    assert backend.settings == {"flag": True, "count": 4, "scale": 2, "mode": "slow", "table": {"a": 1}, "seed": 7}


@pytest.mark.parametrize(
    "name,settings",
    [
        ("osqp", {"warm_start": "no"}),
        ("osqp", {"eps_abs": "1e-6"}),  # OSQP's own setting, against OSQP's default
        ("osqp", {"polishing": 1}),
        ("clarabel", {"max_iter": 2.5}),
        ("proxsuite", {"eps_abs": True}),
        ("qpsolvers:daqp", {"warm_start": "yes"}),
        ("ntznn", {"alpha": "70"}),
        ("ntznn", {"activation": 3}),
        ("cvxpy", {"solver_options": []}),
    ],
)
def test_builtin_backend_setting_of_the_wrong_type(name, settings):
    with pytest.raises(BackendSettingError, match=rf"backend '{name}': setting '{next(iter(settings))}'"):
        create_backend(name, **settings)


def test_warm_start_no_in_a_solver_file_names_the_file(tmp_path):
    path = tmp_path / "solvers.toml"
    path.write_text('[[solver]]\nbackend = "osqp"\nsettings = { warm_start = "no" }\n')
    with pytest.raises(SolverConfigError, match=rf"{path}: solver\[1\] \(osqp\): .*'warm_start' = 'no' .*a boolean"):
        load_solver_config(str(path))


# -- labels --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,message",
    [
        # 7 and "7" were two labels that became one in every table and figure file
        (
            '[[solver]]\nbackend = "exact"\nlabel = 7\n[[solver]]\nbackend = "exact-lu"\nlabel = "7"\n',
            r"solver\[1\]: field 'label' must be a non-empty string, got 7",
        ),
        ('[[solver]]\nbackend = "exact"\nlabel = ""\n', r"field 'label' must be a non-empty string"),
        (
            '[[solver]]\nbackend = "exact"\nlabel = "a"\n[[solver]]\nbackend = "exact-lu"\nlabel = "a"\n',
            r"solver\[2\]: label 'a' is used twice",
        ),
        ('[[solver]]\nbackend = "exact"\nsettings = "fast"\n', r"field 'settings' must be a table"),
        ('[[solver]]\nbackend = "ntznn"\n[solver.problems]\npentagram = 3\n', r"field 'problems' must be a table"),
    ],
)
def test_bad_labels_and_tables_name_the_file(tmp_path, text, message):
    path = tmp_path / "solvers.toml"
    path.write_text(text)
    with pytest.raises(SolverConfigError, match=message):
        load_solver_config(str(path))


def test_a_solver_named_twice_is_rejected(capsys):
    with pytest.raises(SolverConfigError, match=r"--solvers lists 'exact' more than once"):
        resolve_solvers("exact,osqp,exact")
    assert main(["run", "three-axis-circle", "--solvers", "exact,exact", *TINY]) == 2
    assert "lists 'exact' more than once" in capsys.readouterr().err


def test_unknown_solver_lists_the_known(capsys):
    assert main(["run", "three-axis-circle", "--solvers", "exact,gurobi", *TINY]) == 2
    err = capsys.readouterr().err
    assert "unknown solver 'gurobi'; available backends:" in err and "osqp" in err and "exact-lu" in err
    with pytest.raises(UnknownBackendError, match=r"qpsolvers has \[.*'daqp'.*\] installed"):
        create_backend("qpsolvers:gurobi")


# -- command-line numbers ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv,message",
    [
        (["run", "three-axis-circle", "--threads", "0"], "--threads: must be a positive integer (>= 1), got 0"),
        (["run", "three-axis-circle", "--threads", "-2"], "--threads: must be a positive integer (>= 1), got -2"),
        (["export", "three-axis-circle", "--out", "x", "--threads", "0"], "--threads: must be a positive integer"),
        (["run", "three-axis-circle", "--steps", "-3"], "--steps: must be a non-negative integer (>= 0), got -3"),
        (
            ["export", "three-axis-circle", "--out", "x", "--steps", "-1"],
            "--steps: must be a non-negative integer (>= 0), got -1",
        ),
        (["run", "three-axis-circle", "--steps", "ten"], "--steps: must be an integer, got 'ten'"),
    ],
)
def test_bad_counts_are_usage_errors(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "qpbench-results").exists()


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_run_prints_the_steps_it_ran(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "three-axis-circle", "--solvers", "exact", "--steps", "20", "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "closed loop 51 steps, open loop 21 steps" in printed  # not 20001, not 51 for the replay


# -- robot descriptions ------------------------------------------------------------------------

ROBOT_PROBLEM = """
name = "custom"
[time]
duration = 0.01
[path]
kind = "point"
point = [0.3, 0.0, 0.2]
[arms]
count = 1
robot = "two"
[initial]
mode = "given"
q = [[0.1, 0.2]]
[gains]
gamma = 1.0
varrho = 1.0
vs = 1.0
rho = 1.0
mu = 1.0
omega = 0.0
[robots.two]
convention = "standard"
{extra}
rows = [{{ a = {a}, alpha = 0.0 }}, {{ a = 0.2, alpha = 0.0 }}]
"""


@pytest.mark.parametrize(
    "a,extra,field",
    [
        ("0.3", 'home = "up"', "field 'home' must be a list of finite joint values"),
        ("0.3", "home = [0.0, nan]", "field 'home' must be a list of finite joint values"),
        ("nan", "", "rows[1].a must be a finite number (m or rad), got nan"),
        ("inf", "", "rows[1].a must be a finite number"),
        ('"x"', "", "rows[1].a must be a finite number"),
    ],
)
def test_bad_dh_values_name_the_file_and_field(tmp_path, a, extra, field):
    path = tmp_path / "custom.toml"
    path.write_text(ROBOT_PROBLEM.format(a=a, extra=extra))
    with pytest.raises(ProblemFileError) as info:
        load_problem(path)
    message = str(info.value)
    assert message.startswith(f"{path}: field 'robots.two'") and field in message


# -- exports: load_step and rebuild_step ----------------------------------------------------------


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    assert (
        main(
            ["export", "three-axis-circle", "--out", str(out), "--steps", "3", "--quiet", "--set", "time.duration=0.05"]
        )
        == 0
    )
    return out


def test_corrupt_step_file_is_named(export_dir, tmp_path):
    from qpbench.apps.export import load_step, step_file

    copy = tmp_path / "export"
    shutil.copytree(export_dir, copy)
    assert load_step(copy, 1).P.shape[0] > 0
    (copy / step_file(1)).write_bytes((copy / step_file(1)).read_bytes()[:100])  # truncated
    (copy / step_file(2)).write_text("not a QP")
    for k in (1, 2):
        with pytest.raises(RecordFileError, match=rf"{copy / step_file(k)}: unreadable QP file"):
            load_step(copy, k)
    with pytest.raises(RecordFileError, match=rf"{step_file(9)}: no such step file; .* holds steps 0\.\.3"):
        load_step(copy, 9)


@pytest.mark.parametrize("k", [-1, 4, 100])
def test_rebuild_step_outside_the_range_names_the_range(export_dir, k):
    from qpbench.apps.export import rebuild_step

    with pytest.raises(RecordFileError, match=rf"step {k} is not in this export, which holds steps 0\.\.3"):
        rebuild_step(export_dir, k)


def test_rebuild_step_in_range_still_works(export_dir):
    from qpbench.apps.export import load_step, rebuild_step

    np.testing.assert_array_equal(rebuild_step(export_dir, 3).q, load_step(export_dir, 3).q)


# -- qpbench report on corrupt run directories --------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["run", "three-axis-circle", "--solvers", "exact", "--out", str(out), "--steps", "10", *TINY]) == 0
    return out


@pytest.mark.parametrize(
    "name,content,message",
    [
        ("steps.parquet", b"PAR1 garbage", r"steps.parquet: unreadable"),
        ("summary.csv", b"\x00\xff\xfe\x00", r"summary.csv: (unreadable|lacks the column)"),
        ("summary.csv", b"a,b\n1,2\n", r"summary.csv: lacks the column\(s\) \['solver'"),
        ("run.json", b'{"problem": "three-axis-ci', r"run.json: cannot be read as JSON"),
        ("run.json", b'{"problem": "x"}', r"run.json: lacks the key\(s\) \['problem_hash'"),
        ("open_loop.parquet", b"", r"open_loop.parquet: unreadable"),
        ("open_loop.csv", b"solver\nexact\n", r"open_loop.csv: lacks the column\(s\)"),
    ],
)
def test_report_names_the_corrupt_file(run_dir, tmp_path, capsys, name, content, message):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / name).write_bytes(content)
    if name != "run.json":
        # run.json records each data file's digest: the changed file is named as not the run's
        assert main(["report", str(copy)]) == 2
        err = capsys.readouterr().err
        assert f"{copy / name}: this file differs from the one run" in err, err
    # without the digests (a run.json written before they existed), the reader names the damage
    _forget_digests(copy)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert str(copy) in err
    import re

    assert re.search(message, err), err


def _forget_digests(directory):
    try:
        meta = json.loads((directory / "run.json").read_text())
    except ValueError:
        return  # (the damaged file is run.json itself)
    meta.pop("files", None)
    (directory / "run.json").write_text(json.dumps(meta))


def test_report_names_records_that_do_not_fit(run_dir, tmp_path, capsys):
    """A run.json whose problem table is of another shape (here: no path kind) is named, not a
    KeyError traceback."""
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    meta = json.loads((copy / "run.json").read_text())
    del meta["resolved_problem"]["path"]
    (copy / "run.json").write_text(json.dumps(meta))
    assert main(["report", str(copy)]) == 2
    assert "the records do not fit together" in capsys.readouterr().err


def test_report_of_an_intact_directory_still_renders(run_dir, capsys):
    assert main(["report", str(run_dir)]) == 0


# -- plugins that fail to import ----------------------------------------------------------------


def test_entry_point_that_fails_to_import_names_the_distribution(tmp_path, monkeypatch, capsys):
    install_plugin(
        tmp_path,
        monkeypatch,
        "qpbench_broken_plugin",
        "import qpbench_no_such_dependency\n",
        {"broken": "qpbench_broken_plugin:Solver", "missing": "qpbench_broken_plugin_nowhere:Solver"},
    )
    with pytest.raises(UnknownBackendError) as info:
        create_backend("broken")
    message = str(info.value)
    assert "'qpbench_broken_plugin'" in message and "qpbench_broken_plugin:Solver" in message
    assert "ModuleNotFoundError" in message and "qpbench_no_such_dependency" in message
    assert main(["run", "three-axis-circle", "--solvers", "exact,missing", *TINY]) == 2
    err = capsys.readouterr().err
    assert "backend 'missing' (entry point missing = 'qpbench_broken_plugin_nowhere:Solver'" in err
    assert "distribution 'qpbench_broken_plugin'" in err
    assert main(["list"]) == 0  # listing reads the names only, and still works


# -- a transient not shorter than the run --------------------------------------------------------


def test_a_transient_longer_than_the_run_is_clipped_with_a_warning(run_dir):
    """three-axis-circle sets metrics.transient = 2 s; the run is shortened to 0.05 s. The
    after-transient metrics used to be NaN (blank in the report) with nothing said."""
    import pandas as pd

    summary = pd.read_csv(run_dir / "summary.csv", keep_default_na=False)
    row = summary.iloc[0]
    assert math.isfinite(float(row["tracking_error_max"])) and math.isfinite(float(row["tracking_error_rms"]))
    assert float(row["tracking_error_max"]) < 1e-3  # the exact backend tracks the circle
    assert "metrics.transient = 2 s is not shorter than the run (0.05 s)" in row["warnings"]
    assert "t >= 0.025 s" in row["warnings"]
    report = (run_dir / "report.md").read_text()
    assert "### Warnings" in report and "metrics.transient = 2 s is not shorter" in report


def test_the_clipped_window_is_the_second_half_of_the_run():
    from qpbench.analysis.metrics import summarize
    from qpbench.backends import create_backend
    from qpbench.engine.simulate import rollout

    problem = load_problem("three-axis-circle", ["time.duration=0.05"])
    run = rollout(problem, create_backend("exact"))
    clipped = summarize(run, 2.0, duration=problem.duration)
    explicit = summarize(run, 0.025, duration=problem.duration)
    assert clipped["tracking_error_max"] == explicit["tracking_error_max"] and explicit["warnings"] == ""
    assert clipped["tracking_error_max"] == run.tracking_error[run.t >= 0.025].max()


def test_a_warm_up_longer_than_the_run_is_clipped_with_a_warning(tmp_path):
    """metrics.warmup_steps = 10 on a 6-step run used to blank every solve time."""
    import pandas as pd

    out = tmp_path / "run"
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                "--set",
                "time.duration=0.005",
                "--out",
                str(out),
                "--quiet",
                "--no-cache",
            ]
        )
        == 0
    )
    for name in ("summary.csv", "open_loop.csv"):
        row = pd.read_csv(out / name, keep_default_na=False).iloc[0]
        assert math.isfinite(float(row["solve_time_median_us"])), name
        assert "metrics.warmup_steps = 10 would leave out all 6 solved step(s)" in row["warnings"], name
    report = (out / "report.md").read_text()
    assert report.count("metrics.warmup_steps = 10 would leave out all 6") == 2


@pytest.mark.parametrize(
    "labels,message",
    [
        (["osqp:1", "osqp-1"], "would write the same figure files"),
        (["Exact", "exact"], "would write the same figure files"),
        (["a/b"], "path separator"),
        (["osqp (warm)"], "ends like the open loop's warm/cold runs"),
    ],
)
def test_labels_that_would_share_figure_files_are_rejected(tmp_path, labels, message):
    path = tmp_path / "solvers.toml"
    path.write_text("".join(f'[[solver]]\nbackend = "exact"\nlabel = "{label}"\n' for label in labels))
    with pytest.raises(SolverConfigError, match=message):
        load_solver_config(str(path))


@pytest.mark.parametrize("period", ["1e-320", "1e-300"])
def test_a_vanishing_period_is_a_field_error(period):
    """duration / period overflowed to inf and round(inf) raised OverflowError."""
    with pytest.raises(ProblemFileError, match=r"field 'time.period': .* steps of the duration"):
        load_problem("pentagram", [f"time.period={period}"])


@pytest.mark.parametrize(
    "content,message",
    [
        (b"solver,model\nntznn,constant\n", r"robustness.csv: lacks the column\(s\) \['channel'"),
        (b"\xff\xfe\x00\x00garbage", r"robustness.csv: (unreadable|lacks the column)"),
    ],
)
def test_report_names_a_corrupt_robustness_table(run_dir, tmp_path, capsys, content, message):
    import re

    copy = tmp_path / "robustness"
    shutil.copytree(run_dir, copy)
    (copy / "robustness.csv").write_bytes(content)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert "robustness.csv: this file is not part of run" in err or "differs from the one run" in err, err
    _forget_digests(copy)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
