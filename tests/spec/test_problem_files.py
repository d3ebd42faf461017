"""Problem files: the built-in ones load; each kind of bad input is rejected with a message that
names the file and the field."""

import re
import textwrap

import pytest

from qpbench.core.errors import ProblemFileError, UnreachableTargetError
from qpbench.model.instance import instantiate
from qpbench.spec.problem import builtin_problem_names, load_problem

GOOD = textwrap.dedent("""
    name = "tiny"
    seed = 3
    [time]
    duration = 0.5
    period = 0.001
    [path]
    kind = "circle"
    centre = [0.1, -0.1, 0.08]
    radius = 0.1
    omega = 0.6283185307179586
    [arms]
    count = 3
    robot = "three-axis"
    spacing = 0.5
    offset = [0.05, 0.1, 0.0]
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


def write(tmp_path, text, name="p.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_builtin_problems_load():
    assert builtin_problem_names() == [
        "handover",
        "pentagram",
        "pentagram-fast",
        "pentagram-limited",
        "pentagram-mujoco",
        "pentagram-noisy",
        "pentagram-payload",
        "pentagram-payload-mujoco",
        "pentagram-torque",
        "point-to-point",
        "point-to-point-cell",
        "point-to-point-limited",
        "swarm",
        "three-axis-circle",
    ]
    for name in builtin_problem_names():
        problem = load_problem(name)
        assert problem.name == name and len(problem.hash) == 64


def test_a_good_file_loads_and_overrides_apply(tmp_path):
    path = write(tmp_path, GOOD)
    problem = load_problem(path)
    assert problem.resolved["arms"]["count"] == 3 and problem.steps == 500
    bigger = load_problem(path, ["arms.count=5", "gains.omega=0", "topology.pinned=[1, 3]"])
    assert bigger.resolved["arms"]["count"] == 5
    assert len(bigger.resolved["arms"]["bases"]) == 5
    assert bigger.gains.omega == 0.0 and bigger.resolved["topology"]["pinned"] == [1, 3]
    assert bigger.hash != problem.hash
    assert load_problem(path).hash == problem.hash  # the hash is a function of the content


def test_arms_count_override_scales_a_builtin_problem():
    problem = load_problem("pentagram", ["arms.count=16"])
    inst = instantiate(problem)
    assert len(inst.arms) == 16 and inst.builder.N == 96


BAD = [
    ("unknown top-level key", "colour = 'red'\n" + GOOD, "colour", "unknown key"),
    ("unknown gain", GOOD + "zeta = 1.0\n", "gains.zeta", "unknown key"),
    (
        "unknown key in a section",
        GOOD.replace("seed = 3", "seed = 3\n[metrics]\nwarmup = 1"),
        "metrics.warmup",
        "unknown key",
    ),
    (
        "wrong shape",
        GOOD.replace("centre = [0.1, -0.1, 0.08]", "centre = [0.1, -0.1]"),
        "path.centre",
        "must be a list of 3 finite numbers",
    ),
    ("negative gain", GOOD.replace("vs = 70.0", "vs = -1.0"), "gains.vs", "must be non-negative"),
    (
        "period not dividing the duration",
        GOOD.replace("period = 0.001", "period = 0.003"),
        "time.period",
        "does not divide the duration",
    ),
    ("non-positive period", GOOD.replace("period = 0.001", "period = 0.0"), "time.period", "must be positive"),
    ("missing gain", GOOD.replace("gamma = 0.5\n", ""), "gains.gamma", "is required"),
    (
        "singular topology",
        GOOD.replace('graph = "chain"', 'graph = "edges"\nedges = [[1, 2]]'),
        "topology",
        r"arm\(s\) \[3\] cannot hear the command centre",
    ),
    ("pinned arm out of range", GOOD.replace("pinned = [1]", "pinned = [4]"), "topology.pinned", "1..3"),
    ("unknown robot", GOOD.replace('robot = "three-axis"', 'robot = "r2d2"'), "arms.robot", "unknown robot 'r2d2'"),
    ("unknown path kind", GOOD.replace('kind = "circle"', 'kind = "spiral"'), "path.kind", "must be one of"),
    (
        "path field of another kind",
        GOOD.replace("radius = 0.1", "radius = 0.1\npoint = [0, 0, 0]"),
        "path.point",
        "is not a field of a 'circle' path",
    ),
    (
        "bad initial q",
        GOOD.replace("[topology]", "[initial]\nmode = 'given'\nq = [[0, 0, 0], [0, 0], [0, 0, 0]]\n[topology]"),
        r"initial.q\[2\]",
        "must be a list of 3 finite numbers",
    ),
    (
        "bad DH table",
        GOOD.replace('robot = "three-axis"', 'robot = "mine"') + "[robots.mine]\nconvention = 'sideways'\n",
        "robots.mine",
        "convention",
    ),
]


@pytest.mark.parametrize("label,text,field,message", BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_file_and_field(tmp_path, label, text, field, message):
    path = write(tmp_path, text)
    with pytest.raises(ProblemFileError) as info:
        load_problem(path)
    text = str(info.value)
    assert text.startswith(str(path)), text
    assert re.search(rf"field '{field}'", text), text
    assert re.search(message, text), text


def test_malformed_toml_names_the_file(tmp_path):
    path = write(tmp_path, GOOD + "[gains\n")
    with pytest.raises(ProblemFileError, match=rf"{re.escape(str(path))}: is not valid TOML"):
        load_problem(path)


def test_bad_override_names_the_field(tmp_path):
    path = write(tmp_path, GOOD)
    with pytest.raises(ProblemFileError, match=r"field 'gains.rho': must be non-negative"):
        load_problem(path, ["gains.rho=-3"])
    with pytest.raises(ProblemFileError, match="must have the form key=value"):
        load_problem(path, ["gains.rho"])


@pytest.mark.parametrize("override", ["=5", " =5", "gains.=1", ".rho=1", "gains..rho=1"])
def test_an_override_without_a_key_is_refused_as_one(tmp_path, override):
    """An empty key or an empty part of a dotted key is refused as a malformed override (the
    hostile sweep's ``--set =5`` said "unknown key" with no key named, or set a key '')."""
    path = write(tmp_path, GOOD)
    with pytest.raises(ProblemFileError, match=rf"override {re.escape(repr(override))} must have the form key=value"):
        load_problem(path, [override])


def test_unknown_problem_name_lists_the_builtin_ones():
    with pytest.raises(ProblemFileError, match=r"built-in problems are \['handover', 'pentagram'"):
        load_problem("pentagon")


def test_a_wrong_name_is_named_before_wrong_overrides():
    """Both arguments of the wrong type: the TypeError names the first, ``name_or_path``."""
    with pytest.raises(
        TypeError, match=r"argument 'name_or_path' must be a built-in problem name or a path, got int 123"
    ):
        load_problem(123, "x")
    with pytest.raises(TypeError, match="argument 'name_or_path'"):
        load_problem(None, [42])


def test_unreachable_initial_target_names_the_arm(tmp_path):
    # Move the path 1 m up: out of the three-axis arm's 0.30 m reach.
    path = write(tmp_path, GOOD.replace("centre = [0.1, -0.1, 0.08]", "centre = [0.1, -0.1, 1.08]"))
    problem = load_problem(path)
    with pytest.raises(UnreachableTargetError, match=r"arm 1: .* misses it by 0\.7"):
        instantiate(problem)
