"""The tracebacks and hangs a hostile sweep found (issue 23): each input is refused with an error
naming the argument, file or field and what to do (on the command line: exit 2 and one line, no
traceback), or the misbehaviour is a recorded failure.

The misbehaving backends are the plugins of ``tests/fixtures/hostile_plugin`` (on ``PYTHONPATH`` for the
command-line tests) or small classes here for the in-process ones.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import mujoco
import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

import qpbench
from qpbench.apps.export import export_sequence, rebuild_step
from qpbench.backends import FAILED, Backend, create_backend
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.core.errors import ProblemFileError, RecordFileError
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem, problem_from_dict

HOSTILE = Path(__file__).resolve().parents[1] / "fixtures" / "hostile_plugin"
SHORT = ["--set", "time.duration=0.05", "--set", "metrics.transient=0"]


def cli(args, cwd, timeout=240):
    """``qpbench ARGS`` in a subprocess (its own command line, as a user runs it) that finds the
    hostile plugins."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOSTILE), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", "qpbench.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def one_line_error(capsys) -> str:
    """The command's stderr, checked to be one ``qpbench: error:`` line and no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith("qpbench: error: ") and err.count("\n") == 1, err
    return err


# --- 1. a problem file nested 20000 deep ----------------------------------------------------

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


# --- 2. URDF robots ---------------------------------------------------------------------------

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


# --- 3. rebuild_step with a bad states.npz ---------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export_sequence(load_problem("three-axis-circle", ["time.duration=0.01"]), out, steps=2)
    return out


def spoiled(exported, tmp_path, change) -> Path:
    """A copy of the export whose states.npz is changed by ``change(states)``."""
    copy = tmp_path / "export"
    shutil.copytree(exported, copy)
    with np.load(copy / "states.npz") as data:
        states = {key: data[key] for key in data.files}
    change(states)
    np.savez(copy / "states.npz", **states)
    return copy


def test_rebuild_step_of_a_good_export(exported):
    assert rebuild_step(exported, 1).step == 1


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s.update(q=np.zeros((3, 5))), r"array 'q' has shape \(3, 5\).*expected \(3, 12\)"),
        (lambda s: s.update(qd=s["qd"][:1]), r"array 'qd' has shape \(1, 12\)"),
        (lambda s: s.update(t=np.zeros((3, 2))), r"array 't' has shape \(3, 2\)"),
        (lambda s: s.update(step=np.array(["a", "b", "c"])), r"'step' must be a vector of integers"),
        (lambda s: s["q"].__setitem__((1, 0), np.nan), r"array 'q' holds NaN"),
        (lambda s: s.pop("qd"), r"lacks the array\(s\) \['qd'\]"),
    ],
    ids=["wide-q", "short-qd", "t-2d", "step-strings", "nan", "missing-key"],
)
def test_rebuild_step_names_a_bad_states_file(exported, tmp_path, change, message):
    copy = spoiled(exported, tmp_path, change)
    with pytest.raises(RecordFileError, match=message) as raised:
        rebuild_step(copy, 1)
    assert str(copy / "states.npz") in str(raised.value)


@pytest.mark.parametrize("k", [3, -1, 10**9])
def test_rebuild_step_out_of_range_names_the_file(exported, k):
    with pytest.raises(RecordFileError, match=rf"states.npz: step {k} is not in this export, which holds steps 0\.\.2"):
        rebuild_step(exported, k)


@pytest.mark.parametrize("k", ["1", 1.0, True, None])
def test_rebuild_step_of_a_step_that_is_no_integer(exported, k):
    with pytest.raises(TypeError, match="argument 'k' must be an integer"):
        rebuild_step(exported, k)


# --- 4. the library API -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def short():
    return load_problem("three-axis-circle", ["time.duration=0.01"])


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


# --- 5. conformance under the guard -------------------------------------------------------------


def test_conformance_refuses_more_steps_than_the_sequences_have(capsys):
    assert main(["conformance", "exact", "--steps", "100000000"]) == 2
    err = one_line_error(capsys)
    assert "--steps" in err and "5000" in err  # the limit: pentagram, 5 s at 1 ms
    assert main(["conformance", "exact", "--steps", "0"]) == 2
    assert "--steps" in one_line_error(capsys)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_conformance_isolated_survives_a_segfault_and_prints_its_summary(tmp_path):
    result = cli(["conformance", "hostile-segfault", "--steps", "5", "--isolate"], tmp_path)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stdout.splitlines()
    failed = [line for line in lines if "FAILED" in line]
    # along each sequence (step 3 is met) and the unmodified-input check (steps 0..4)
    assert len(failed) == 4 and all("died of SIGSEGV" in line for line in failed), result.stdout
    assert lines[-1] == "hostile-segfault: 5 of 9 checks pass, 4 fail (3 do not apply)"  # the bounded checks


@pytest.mark.slow
def test_conformance_isolated_kills_a_native_hang_at_the_step_budget(tmp_path):
    result = cli(["conformance", "hostile-native-hang", "--steps", "5", "--isolate", "--step-budget", "2"], tmp_path)
    assert result.returncode == 1, result.stderr
    failed = [line for line in result.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 4 and all("made no progress for 2 s" in line for line in failed), result.stdout
    assert result.stdout.splitlines()[-1] == "hostile-native-hang: 5 of 9 checks pass, 4 fail"


@pytest.mark.slow
def test_conformance_interrupts_a_python_hang_in_process(tmp_path):
    result = cli(["conformance", "hostile-sleep", "--steps", "5", "--step-budget", "1"], tmp_path)
    assert result.returncode == 1, result.stderr
    failed = [line for line in result.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 3 and all("over the per-step time budget of 1 s" in line for line in failed), result.stdout
    assert result.stdout.splitlines()[-1] == "hostile-sleep: 6 of 9 checks pass, 3 fail"


# --- 6. unreasonable counts in problem files ----------------------------------------------------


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


# --- 7. budgets over setup and the plant step; a thread left running ---------------------------


class SlowSetup(Backend):
    """Solves exactly, after a setup that sleeps for an hour."""

    name = "slow-setup"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.exact = create_backend("exact")

    def setup(self, dims, qp=None):
        time.sleep(3600)

    def solve(self, qp, prepared=None):
        return self.exact.solve(qp, self.exact.prepare(qp))


def test_a_setup_past_the_run_budget_is_interrupted(short):
    run = rollout(short, SlowSetup(budget=TimeBudget(None, 1.0)))
    assert run.status == FAILED and run.failed_step == 0
    assert "setup failed: the setup was interrupted: the run passed its time budget of 1 s" in run.reason
    result = replay(SlowSetup(budget=TimeBudget(None, 1.0)), reference_sequence(short, 2))
    assert result.status == [FAILED] * 3 and "the setup was interrupted" in result.reasons[0]


def test_the_mujoco_plant_step_is_held_to_the_step_budget(monkeypatch):
    problem = load_problem("three-axis-circle", ["time.duration=0.01", 'simulation.plant="mujoco"'])
    calls = []
    step = mujoco.mj_step

    def hangs_on_the_third_call(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            time.sleep(3600)
        return step(*args, **kwargs)

    monkeypatch.setattr(mujoco, "mj_step", hangs_on_the_third_call)
    run = rollout(problem, create_backend("exact", budget=TimeBudget(1.0, None)))
    assert run.status == FAILED and run.failed_step == 2
    assert "the plant step took" in run.reason and "per-step time budget of 1 s" in run.reason


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_thread_left_by_a_backend_does_not_keep_qpbench_alive(tmp_path):
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-thread,exact", "--mode", "closed-loop"]
    result = cli([*args, "--out", str(out), "--quiet", "--no-cache"], tmp_path, timeout=400)
    assert result.returncode == 0, result.stderr
    assert "non-daemon thread(s) left running" in result.stderr and "'hostile-pool'" in result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["hostile-thread", "status"] == "solved"
    assert (out / "report.md").is_file()


# --- 8. os._exit inside a solve ----------------------------------------------------------------


@pytest.mark.slow
def test_os_exit_in_a_solve_is_a_failed_rollout_under_isolation(tmp_path):
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-os-exit,exact", "--mode", "closed-loop"]
    result = cli([*args, "--isolate", "--out", str(out), "--quiet", "--no-cache"], tmp_path)
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["hostile-os-exit", "status"] == "failed"
    assert "exited with status 0 without a result after step 2" in summary.loc["hostile-os-exit", "reason"]
    assert summary.loc["exact", "status"] == "solved"


@pytest.mark.slow
def test_os_exit_without_isolation_leaves_no_half_written_output(tmp_path):
    """What the README documents: in-process, nothing can record an ``os._exit``; the run ends
    with the backend's status and ``--out`` is left as it was (here: absent)."""
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-os-exit", "--mode", "closed-loop"]
    result = cli([*args, "--out", str(out), "--quiet", "--no-cache"], tmp_path)
    assert result.returncode == 0
    assert not out.exists()
