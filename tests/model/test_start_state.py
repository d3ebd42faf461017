"""The start state honours the joint limits: the inverse-kinematics start is solved within them,
and a start that passes a limit anyway is refused at load, naming the arm, joint, limit and value."""

import numpy as np
import pytest

import qpbench
from qpbench.cli import main
from qpbench.core.errors import ProblemFileError
from qpbench.model.arms import bounded_inverse_kinematics, build_arms
from qpbench.model.instance import instantiate

#: the 4-arm UR5 circle whose unbounded inverse kinematics puts every elbow at 1.92 rad
CIRCLE = [
    "arms.count=4",
    "topology.pinned=[1]",
    'path.kind="circle"',
    "path.centre=[0.5, -0.2, 0.5]",
    "path.radius=0.1",
    "path.omega=0.6283185307179586",
]


def _given(q_elbow_first: float) -> str:
    rows = [[0.0, -1.5, 1.5, -2.0, -1.5, 0.0] for _ in range(8)]
    rows[0][2] = q_elbow_first
    return "initial.q=" + str(rows)


def test_circle_with_elbow_limit_starts_inside_and_on_the_path():
    problem = qpbench.load_problem("pentagram-limited", [*CIRCLE, "limits.overrides=[{joint=3, position_upper=1.9}]"])
    unbounded = qpbench.load_problem("pentagram-limited", [*CIRCLE, "limits.overrides=[{joint=3, position_upper=2.0}]"])
    assert instantiate(unbounded).q0.reshape(4, 6)[:, 2].max() > 1.9  # the case: without the limit it passes 1.9
    inst = instantiate(problem)
    q0 = inst.q0.reshape(4, 6)
    assert q0[:, 2].max() <= 1.9  # exactly within (the bounded step never leaves the box)
    r0 = problem.path.position(0.0)
    for k, arm in enumerate(inst.arms):
        assert np.linalg.norm(arm.position(q0[k]) - arm.h - r0) < 1e-9  # on r_d(0), m


def test_bounded_inverse_kinematics_stays_in_the_box():
    problem = qpbench.load_problem("pentagram-limited", CIRCLE)
    arm = build_arms(problem)[0]
    target = problem.path.position(0.0) + arm.h
    lower, upper = np.full(6, -np.pi), np.full(6, np.pi)
    upper[2] = 1.7
    q = bounded_inverse_kinematics(arm, target, lower, upper, np.clip(arm.inverse_kinematics(target), lower, upper))
    assert (q <= upper).all() and (q >= lower).all()
    assert np.linalg.norm(arm.position(q) - target) < 1e-9


def test_no_feasible_start_is_refused_naming_arm_joint_limit():
    problem = qpbench.load_problem("pentagram-limited", [*CIRCLE, "limits.overrides=[{joint=3, position_upper=0.3}]"])
    with pytest.raises(ProblemFileError, match=r"arm 1 .*joint 3 = 1\.92\d* rad past position_upper = 0\.3 rad"):
        instantiate(problem)


def test_given_start_past_a_limit_is_refused():
    problem = qpbench.load_problem("pentagram-limited", [_given(2.5)])
    with pytest.raises(
        ProblemFileError, match=r"arm 1, joint 3 starts at 2\.5 rad, past its position_upper limit 2 rad"
    ):
        instantiate(problem)
    instantiate(qpbench.load_problem("pentagram-limited", [_given(1.99)]))  # within: loads


@pytest.mark.parametrize("mode", ["closed-loop", "open-loop"])
@pytest.mark.parametrize("realtime", [[], ['realtime.latency="fixed"', "realtime.delay_steps=2"]])
def test_cli_refuses_a_start_past_a_limit_with_exit_2(mode, realtime, capsys):
    args = ["run", "pentagram-limited", "--solvers", "exact-structured", "--mode", mode]
    for item in ["time.duration=0.01", _given(2.5), *realtime]:
        args += ["--set", item]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "arm 1, joint 3 starts at 2.5 rad" in err and "Traceback" not in err
