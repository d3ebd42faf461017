"""Hostile inputs: problem, robot, solver and plugin files, command-line arguments and library
arguments are refused with an error naming the file, field or argument."""

from __future__ import annotations

import importlib.resources
import math
import os
import re
import subprocess
import sys
import textwrap
from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
from hostile_support import SHORT, TINY, one_line_error

import qpbench
from qpbench.apps.export import export_sequence
from qpbench.backends import Backend, create_backend
from qpbench.cli import main
from qpbench.core.errors import BackendSettingError, ProblemFileError, UnknownBackendError
from qpbench.core.names import UnsafePathError, path_under
from qpbench.core.resources import MemoryBudgetError
from qpbench.engine.harness import open_loop
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverConfigError, load_solver_config, resolve_solvers
from qpbench.model.collision import neighbour_pairs
from qpbench.model.instance import instantiate
from qpbench.spec.problem import check_unique_overrides, load_problem, problem_from_dict


def test_a_plugin_constructor_that_raises_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import qpbench.backends as backends
    import qpbench.core.catalogue as catalogue

    registered = catalogue.available_backends()  # (the name is registered, as a plugin's would be)
    monkeypatch.setattr(catalogue, "available_backends", lambda: {**registered, "refuses": "tests:Refuses"})

    class Refuses(Backend):
        name = "refuses"

        def __init__(self, **settings):
            raise RuntimeError("constructor refuses")

        def solve(self, qp, prepared=None):
            return None

    real = backends.backend_class
    try:
        backends.backend_class = lambda name: Refuses if name == "refuses" else real(name)
        code = main(
            [
                "run",
                "three-axis-circle",
                *SHORT,
                "--solvers",
                "exact,refuses",
                "--mode",
                "closed-loop",
                "--out",
                str(tmp_path / "out"),
                "--quiet",
            ]
        )
    finally:
        backends.backend_class = real
    assert code == 2
    err = capsys.readouterr().err
    assert "backend 'refuses'" in err and "constructor raised RuntimeError: constructor refuses" in err


def test_list_names_a_backend_that_does_not_load(tmp_path):
    broken = tmp_path / "broken"
    dist = broken / "qpbench_broken-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: qpbench-broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[qpbench.backends]\nbroken-one = qpbench_no_such_module:Nothing\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(broken), env.get("PYTHONPATH", "")])
    result = subprocess.run(
        [sys.executable, "-m", "qpbench.cli", "list"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if "broken-one" in line)
    assert "does not load" in line and "qpbench-broken" in line
    assert "1 backend(s) do not load" in result.stderr
    assert "exact " in result.stdout  # the others are still listed


def _problem_file(tmp_path: Path, name: str) -> Path:
    text = (importlib.resources.files("qpbench.problems") / "three-axis-circle.toml").read_text()
    assert 'name = "three-axis-circle"' in text
    path = tmp_path / "climbs.toml"
    path.write_text(text.replace('name = "three-axis-circle"', f"name = {name!r}".replace("'", '"')))
    return path


@pytest.mark.parametrize("name", ["../../escaped-run", "/../../../x", "..", ".", "a/b", "two words", "x\\y"])
def test_a_problem_name_that_is_not_one_folder_name_is_refused(tmp_path, name):
    path = _problem_file(tmp_path, name)
    with pytest.raises(ProblemFileError, match=r"climbs\.toml: field 'name': .* is not a safe name"):
        load_problem(str(path))


def test_run_refuses_a_climbing_name_before_writing_anything(tmp_path, monkeypatch, capsys):
    """``name = "../../escaped-run"`` put the default output two folders above ``reports/``."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    path = _problem_file(tmp_path, "../../escaped-run")
    code = main(["run", str(path), "--set", "time.duration=0.02", "--solvers", "exact", "--quiet"])
    assert code == 2
    assert "field 'name'" in capsys.readouterr().err
    assert not (tmp_path / "escaped-run").exists() and not list(tmp_path.rglob("escaped-run"))


def test_paths_from_names_stay_inside_their_folder(tmp_path):
    assert path_under(tmp_path, "run-1") == (tmp_path / "run-1").resolve()
    for parts in (("..", "x"), ("/etc",), ("a", "..", "..", "x"), ("",)):
        with pytest.raises(UnsafePathError, match="outside"):
            path_under(tmp_path, *parts)
    (tmp_path / "link").symlink_to(tmp_path.parent)
    with pytest.raises(UnsafePathError):
        path_under(tmp_path, "link", "escaped")


DEEP = 20000


@pytest.mark.parametrize(
    "text",
    [
        'name = "deep"\nsteps = ' + "[" * DEEP + "]" * DEEP + "\n",  # arrays
        'name = "deep"\nx = ' + "{a = " * DEEP + "1" + "}" * DEEP + "\n",  # inline tables
        'name = "deep"\nx.' + ".".join(["a"] * DEEP) + " = 1\n",  # dotted keys (tomllib parses these)
    ],
    ids=["arrays", "inline-tables", "dotted-keys"],
)
def test_a_problem_file_nested_20000_deep_is_refused(tmp_path, capsys, text):
    path = tmp_path / "deep.toml"
    path.write_text(text)
    with pytest.raises(ProblemFileError, match="deeper than") as raised:
        load_problem(path)
    assert str(path) in str(raised.value)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "deeper than" in one_line_error(capsys)
    assert not (tmp_path / "out").exists()


def test_a_deep_key_in_a_file_with_multi_line_strings_is_refused_after_parsing(tmp_path):
    path = tmp_path / "deep.toml"  # (the quick check before parsing leaves such files to the parser)
    path.write_text('name = "deep"\ndescription = """two\nlines"""\nx.' + ".".join(["a"] * 40) + " = 1\n")
    with pytest.raises(ProblemFileError, match=r"field 'x': nests tables or lists deeper than 32 levels"):
        load_problem(path)


def test_a_resolved_table_nested_too_deep_is_refused():
    table: dict = {}
    node = table
    for _ in range(40):
        node["a"] = {}
        node = node["a"]
    with pytest.raises(ProblemFileError, match="deeper than 32 levels"):
        problem_from_dict({"name": "x", "extra": table}, "run.json")


GOOD = textwrap.dedent("""
    name = "tiny"
    [time]
    duration = 0.01
    [path]
    kind = "circle"
    centre = [0.1, -0.1, 0.08]
    radius = 0.1
    omega = 0.6283185307179586
    [arms]
    count = 2
    robot = "arm"
    [topology]
    graph = "chain"
    pinned = [1]
    [gains]
    gamma = 0.5
    varrho = 100.0
    vs = 70.0
    rho = 70.0
    mu = 70.0
    omega = 0.2
""")


ONE_JOINT = """<robot name="r">
  <link name="base"/>
  <link name="tool"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="tool"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="3"/>
  </joint>
</robot>
"""


ENTITIES = """<?xml version="1.0"?>
<!DOCTYPE robot [
<!ENTITY lol "lol">
<!ENTITY lol1 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol2 "&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
]>
<robot name="r">
  <link name="base"/>
  <link name="&lol3;"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="&lol3;"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="3"/>
  </joint>
</robot>
"""


EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY secret SYSTEM "file:///etc/hostname">]>
<robot name="&secret;"><link name="base"/></robot>
"""


def urdf_problem(tmp_path, urdf: str, ee_frame: str = "tool") -> Path:
    path = tmp_path / "p.toml"
    path.write_text(GOOD + f'[robots.arm]\nurdf = "{urdf}"\nee_frame = "{ee_frame}"\n')
    return path


def test_a_urdf_robot_loads(tmp_path):
    (tmp_path / "one.urdf").write_text(ONE_JOINT)
    problem = load_problem(urdf_problem(tmp_path, "one.urdf"))
    assert problem.arms.joints == (1, 1)


@pytest.mark.parametrize("text", [ENTITIES, EXTERNAL], ids=["billion-laughs", "external-entity"])
def test_a_urdf_with_entities_is_refused_and_none_is_expanded(tmp_path, capsys, text):
    (tmp_path / "bad.urdf").write_text(text)
    path = urdf_problem(tmp_path, "bad.urdf")
    with pytest.raises(ProblemFileError, match=r"field 'robots.arm'.*'urdf'.*declares the XML entity") as raised:
        load_problem(path)
    assert "bad.urdf" in str(raised.value)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "entity" in one_line_error(capsys)


def test_pinocchio_itself_expands_no_entity():
    """The refusal above is a first line; the parser behind it (urdfdom on TinyXML2) leaves
    entity references as they are written, so that nothing reaches it expanded either."""
    model = pin.buildModelFromXML(ENTITIES)
    names = [frame.name for frame in model.frames]
    assert "&lol3;" in names and not any("lollol" in name for name in names)


def test_a_file_that_is_not_a_urdf_names_the_field(tmp_path, capsys):
    path = urdf_problem(tmp_path, "/etc/passwd")
    with pytest.raises(ProblemFileError, match=r"field 'robots.arm'.*field 'urdf' = '/etc/passwd'.*not a URDF"):
        load_problem(path)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "/etc/passwd" in one_line_error(capsys)
    (tmp_path / "html.urdf").write_text("<html><body/></html>")
    with pytest.raises(ProblemFileError, match=r"root element is <html>, not <robot>"):
        load_problem(urdf_problem(tmp_path, "html.urdf"))


def test_a_urdf_with_no_joint_is_refused(tmp_path):
    (tmp_path / "zero.urdf").write_text('<robot name="r"><link name="tool"/></robot>')
    with pytest.raises(ProblemFileError, match=r"field 'robots.arm'.*no movable joint"):
        load_problem(urdf_problem(tmp_path, "zero.urdf"))


def test_a_robot_table_may_not_shadow_a_built_in_robot(tmp_path):
    builtin = load_problem("three-axis-circle")
    robot = builtin.resolved["robots"]["three-axis"]
    rows = [dict(row) for row in robot["rows"]]
    rows[0]["a"] += 0.5  # another robot under the built-in one's name
    table = f'[robots.three-axis]\nconvention = "{robot["convention"]}"\n' + "".join(
        "[[robots.three-axis.rows]]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in row.items())
        for row in rows
    )
    path = tmp_path / "p.toml"
    path.write_text(GOOD.replace('robot = "arm"', 'robot = "three-axis"') + table)
    with pytest.raises(ProblemFileError, match=r"field 'robots.three-axis'.*name of a built-in robot.*my-three-axis"):
        load_problem(path)
    path.write_text(GOOD + table.replace("three-axis", "arm"))  # under a name of its own it loads
    assert load_problem(path).robots["arm"].rows[0].a == rows[0]["a"]
    # the resolved table writes every robot used, the built-in ones too: it loads back, same hash
    assert problem_from_dict(builtin.resolved, "run.json").hash == builtin.hash


def test_the_library_names_a_wrong_argument(short):
    exact = create_backend("exact")
    with pytest.raises(TypeError, match=r"argument 'backend' must be a qpbench Backend.*create_backend\('exact'\)"):
        rollout(short, "exact")
    with pytest.raises(TypeError, match="argument 'problem'"):
        rollout("three-axis-circle", exact)
    with pytest.raises(ValueError, match=r"argument 'steps' must be a non-negative integer.*-5"):
        rollout(short, exact, steps=-5)
    with pytest.raises(ValueError, match="argument 'steps'"):
        rollout(short, exact, steps=2.5)
    with pytest.raises(TypeError, match=r"argument 'solvers'.*got int 123"):
        qpbench.run(short, 123)
    with pytest.raises(TypeError, match="argument 'problem'"):
        qpbench.run(3.5)
    with pytest.raises(TypeError, match=r"argument 'sequence' must hold QPSnapshot objects; item 0 is a int"):
        replay(exact, [1, 2, 3])
    with pytest.raises(ValueError, match="argument 'sequence' is empty"):
        replay(exact, [])
    with pytest.raises(TypeError, match="argument 'backend'"):
        replay("exact", reference_sequence(short, 2))
    with pytest.raises(TypeError, match=r"argument 'name' must be a registered backend name.*NoneType"):
        create_backend(None)
    with pytest.raises(TypeError, match=r"argument 'overrides' must be a list of 'key=value' strings.*\[42\]"):
        load_problem("pentagram", [42])
    with pytest.raises(TypeError, match="argument 'overrides'"):
        load_problem("pentagram", "arms.count=2")  # a string, not a list of them
    with pytest.raises(TypeError, match="argument 'name_or_path'"):
        load_problem(42)
    # and the right ones still work
    assert rollout(short, exact, steps=0).steps_planned == 0


@pytest.mark.parametrize(
    "overrides, field, limit",
    [
        (['simulation.plant="mujoco"', "simulation.mujoco.substeps=100000000"], "simulation.mujoco.substeps", 1000),
        (["communication.rounds=100000000"], "communication.rounds", 1000),
        (["communication.delay=100000000"], "communication.delay", 10000),  # the run's steps
    ],
)
def test_an_unreasonable_count_is_refused_with_its_limit(capsys, overrides, field, limit):
    with pytest.raises(ProblemFileError, match=rf"field '{field}': must be at most {limit} "):
        load_problem("three-axis-circle", overrides)
    assert main(["run", "three-axis-circle", *[a for o in overrides for a in ("--set", o)]]) == 2
    assert field in one_line_error(capsys)


def test_a_reasonable_count_is_accepted():
    problem = load_problem("three-axis-circle", ['simulation.plant="mujoco"', "simulation.mujoco.substeps=1000"])
    assert problem.simulation.mujoco.substeps == 1000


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


def test_run_names_overrides_given_as_one_string():
    """``qpbench.run(p, "exact", overrides="time.duration=0.05")``: the string was split into
    characters ("override 't' must have the form key=value"); a TypeError naming the argument."""
    with pytest.raises(TypeError, match="argument 'overrides' must be a list of 'key=value' strings"):
        qpbench.run("three-axis-circle", "exact", overrides="time.duration=0.05")


def test_export_sequence_names_a_wrong_argument(tmp_path):
    """``export_sequence(problem, 5)``: "expected str, bytes or os.PathLike object, not int"."""
    problem = qpbench.load_problem("three-axis-circle", ["time.duration=0.01"])
    with pytest.raises(TypeError, match="argument 'out_dir' must be a folder path, got int 5"):
        qpbench.export_sequence(problem, 5)
    with pytest.raises(TypeError, match="argument 'problem' must be a Problem"):
        qpbench.export_sequence("three-axis-circle", tmp_path / "exp")
    assert not (tmp_path / "exp").exists()


# Every input read as text checked for its encoding, every library argument for its type (issue 33)

LATIN1 = 'name = "caf\xe9"\n[time]\nduration = 0.01\n'.encode("latin-1")


@pytest.mark.parametrize("kind", ["problem", "solvers", "sweep"])
def test_a_file_that_is_not_utf8_is_refused_naming_it(tmp_path, capsys, kind):
    path = tmp_path / f"{kind}.toml"
    path.write_bytes(LATIN1)
    argv = {
        "problem": ["run", str(path), "--solvers", "exact"],
        "solvers": ["run", "three-axis-circle", "--solvers", str(path)],
        "sweep": ["sweep", str(path), "--out", str(tmp_path / "out")],
    }[kind]
    assert main([*argv, "--quiet"]) == 2
    err = one_line_error(capsys)
    assert str(path) in err and "UTF-8" in err, err


def test_the_library_refuses_a_non_utf8_problem_with_a_problem_file_error(tmp_path):
    path = tmp_path / "latin.toml"
    path.write_bytes(LATIN1)
    with pytest.raises(ProblemFileError, match=r"latin\.toml: is not UTF-8 text \(byte 0xe9 at offset 11\)"):
        load_problem(str(path))
    with pytest.raises(SolverConfigError, match=r"latin\.toml: is not UTF-8 text"):
        load_solver_config(str(path))


@pytest.mark.parametrize("steps, error", [("10", TypeError), (2.5, ValueError), (-1, ValueError), (True, TypeError)])
def test_reference_sequence_names_a_wrong_steps(short, steps, error):
    with pytest.raises(error, match=r"reference_sequence\(\): argument 'steps' must be a non-negative integer"):
        reference_sequence(short, steps=steps)


def test_the_library_names_wrong_argument_types_at_every_entry(short, tmp_path):
    with pytest.raises(TypeError, match=r"reference_sequence\(\): argument 'problem'"):
        reference_sequence("three-axis-circle", 2)
    with pytest.raises(TypeError, match=r"reference_sequence\(\): argument 'cache_dir'"):
        reference_sequence(short, 2, cache_dir=3)
    with pytest.raises(TypeError, match=r"rollout\(\): argument 'steps'.*str '10'"):
        rollout(short, create_backend("exact"), steps="10")
    with pytest.raises(TypeError, match=r"open_loop\(\): argument 'steps'"):
        open_loop(short, [], steps="10")
    with pytest.raises(TypeError, match=r"export_sequence\(\): argument 'steps'"):
        export_sequence(short, tmp_path / "e", steps="10")
    assert len(reference_sequence(short, 2)) == 3  # the right ones still work


# NaN and non-positive tolerances, duplicate overrides (issue 33)


@pytest.mark.parametrize(
    "backend, settings, says",
    [
        ("qpalm", {"eps_abs": math.nan}, "'eps_abs' = nan is NaN"),
        ("osqp", {"eps_abs": 0.0}, "'eps_abs' = 0.0 is a tolerance and must be positive"),
        ("piqp", {"eps_abs": -1e-3}, "must be positive"),
        ("clarabel", {"tol_feas": math.inf}, "is infinite"),
        ("osqp", {"eps_rel": -1.0}, "must be non-negative"),
        ("fb-znn", {"epsilon": math.nan}, "is NaN"),
    ],
)
def test_a_nan_or_non_positive_tolerance_is_refused_with_the_setting_named(backend, settings, says):
    with pytest.raises(BackendSettingError, match=re.escape(says)):
        create_backend(backend, **settings)


def test_a_zero_relative_tolerance_and_an_infinite_time_limit_stay_accepted():
    assert create_backend("osqp", eps_rel=0.0).settings["eps_rel"] == 0.0
    assert math.isinf(create_backend("clarabel", time_limit=math.inf).settings["time_limit"])


def test_conformance_refuses_a_nan_tolerance_setting_before_any_check(capsys):
    assert main(["conformance", "qpalm", "--steps", "5", "--settings", "eps_abs=nan"]) == 2
    assert "'eps_abs' = nan is NaN" in one_line_error(capsys)


def test_a_key_given_twice_with_set_is_refused(capsys):
    argv = ["run", "three-axis-circle", "--solvers", "exact", "--set", "limits.weight=1.0"]
    assert main([*argv, "--set", "limits.weight=2.0", "--quiet"]) == 2
    assert "field 'limits.weight': given 2 times" in one_line_error(capsys)
    with pytest.raises(ProblemFileError, match="given 3 times"):
        qpbench.run("three-axis-circle", "exact", overrides=["time.duration=0.01"] * 3)


def test_a_million_duplicate_overrides_are_refused_in_linear_time():
    with pytest.raises(ProblemFileError, match="given 1000000 times"):
        check_unique_overrides(["limits.weight=1.0"] * 1_000_000, "--set")
    check_unique_overrides([f"a{k}.b=1" for k in range(100_000)], "--set")  # distinct keys pass


# What grows with the arms is near-linear and estimated before it is allocated (issue 33)


def test_the_broad_phase_finds_the_pairs_every_pair_check_finds():
    rng = np.random.default_rng(7)
    for n in (2, 40, 300):
        bases, reach = rng.uniform(0.0, 3.0, (n, 3)), rng.uniform(0.2, 0.6, n)
        every = [
            (a, b)
            for a, b in combinations(range(n), 2)
            if np.linalg.norm(bases[a] - bases[b]) < reach[a] + reach[b] + 0.05
        ]
        assert neighbour_pairs(bases, reach, 0.05) == every
    line = np.column_stack([np.arange(10000) * 0.5, np.zeros(10000), np.zeros(10000)])
    assert neighbour_pairs(line, np.full(10000, 0.4), 0.05) == [(k, k + 1) for k in range(9999)]


def test_collision_rows_that_do_not_fit_are_refused_before_they_are_built(monkeypatch):
    problem = load_problem("handover", ["time.duration=0.01"])
    monkeypatch.setenv("QPBENCH_MEMORY_GIB", "1e-6")
    with pytest.raises(MemoryBudgetError, match=r"collision rows.*collision\.margin|collision\.margin.*collision rows"):
        instantiate(problem)


def test_a_solver_file_of_many_entries_is_checked_in_one_pass(tmp_path):
    """The figure-file clash check compared each label with every earlier one (quadratic: a file
    of 10^5 [[solver]] entries hung); a clash is still found, the last entry against the first."""
    count = 300
    lines = [f'[[solver]]\nbackend = "exact"\nlabel = "exact {k}"\n' for k in range(count)]
    path = tmp_path / "many.toml"
    path.write_text("".join(lines) + '[[solver]]\nbackend = "exact"\nlabel = "Exact_0"\n')
    with pytest.raises(SolverConfigError, match=r"solver\[301\]: label 'Exact_0' and label 'exact 0' would write"):
        load_solver_config(str(path))


def test_a_solver_file_looks_each_backend_up_once(tmp_path, monkeypatch):
    """Each entry's check created its backend through the entry points (a scan of every installed
    distribution, about 30 ms: 10 minutes for 20 000 entries). The scans are counted: a file of
    200 entries of two backends scans as often as one of 20, and every entry is still checked
    (a bad setting in the last entry is found)."""
    import qpbench.backends as backends

    scans = []
    real = backends.entry_points

    def counting(**kwargs):
        scans.append(kwargs)
        return real(**kwargs)

    monkeypatch.setattr(backends, "entry_points", counting)

    def entries(count: int) -> Path:
        path = tmp_path / f"many{count}.toml"
        body = "".join(
            f'[[solver]]\nbackend = "{("osqp", "exact")[k % 2]}"\nlabel = "s{k}"\n'
            + ("settings = { eps_abs = 1e-5 }\n" if k % 2 == 0 else "")
            for k in range(count)
        )
        path.write_text(body)
        return path

    counts = []
    for count in (20, 200):
        scans.clear()
        assert len(load_solver_config(str(entries(count)))) == count
        counts.append(len(scans))
    assert counts[0] == counts[1] <= 2, counts
    bad = entries(200)
    bad.write_text(bad.read_text() + '[[solver]]\nbackend = "osqp"\nlabel = "last"\nsettings = { eps_abs = "x" }\n')
    with pytest.raises(SolverConfigError, match=r"solver\[201\] \(last\).*eps_abs"):
        load_solver_config(str(bad))
