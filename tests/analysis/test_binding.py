"""Limits that bind, each type (qpbench.analysis.binding, qpbench.engine.limit_cost): the shipped
problems pentagram-fast, point-to-point-cell and pentagram-payload bind their limit types on at
least 5 % of the steps of their whole default closed loop with exact-structured while every
joint keeps its limits; the activity test finds a bound exactly where one is met; the problem
without a limit type really lacks it; the report's limits section has one row per limit type.

Tolerances: a bound is active within ``1e-6 max(1, |bound|)`` (rad/s^2, N m;
``qpbench.analysis.binding.TOLERANCE``). The joints keep their limits to 1e-9 (rad/s, rad/s^2)
and the torques to 1e-9 relative (N m): the conversions are exact for the integrator
(``qpbench.model.joint_limits``) and exact-structured meets its bounds to round-off.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
from shared import computation

from qpbench.analysis.binding import TOLERANCE, active_by_type, active_shares, rollout_activity
from qpbench.apps.orchestrate import run
from qpbench.backends import create_backend
from qpbench.core.dynamics import TeamDynamics
from qpbench.core.errors import ProblemFileError
from qpbench.core.paths import pentagram
from qpbench.engine.limit_cost import applied_types, limit_costs, without_limit
from qpbench.engine.simulate import rollout
from qpbench.model.arms import build_arms, problem_topology
from qpbench.model.instance import instantiate
from qpbench.model.limits import stacked_limits
from qpbench.report.run import render
from qpbench.spec.problem import load_problem

KEEP = 1e-9
#: the shipped problems and the limit types each must bind on >= 5 % of its steps
BINDING = {
    "pentagram-fast": ("velocity", "acceleration"),
    "point-to-point-cell": ("velocity",),
    "pentagram-payload": ("torque",),
    "pentagram-payload-mujoco": ("torque",),
}


def _full_run(name: str):
    problem = load_problem(name)
    run_ = rollout(problem, create_backend("exact-structured"))
    return run_, active_shares(rollout_activity(problem, run_))


@computation("fast_run")
def _fast_run():
    return _full_run("pentagram-fast")


@computation("cell_run")
def _cell_run():
    return _full_run("point-to-point-cell")


@computation("payload_run")
def _payload_run():
    return _full_run("pentagram-payload")


@pytest.fixture(scope="module")
def fast_run(shared_results):
    return shared_results.get("fast_run")


@pytest.fixture(scope="module")
def cell_run(shared_results):
    return shared_results.get("cell_run")


@pytest.fixture(scope="module")
def payload_run(shared_results):
    return shared_results.get("payload_run")


def _check_binds_and_keeps(name: str, run_, shares) -> None:
    problem = load_problem(name)
    assert run_.completed, f"{name}: {run_.status} at step {run_.failed_step}: {run_.reason}"
    assert len(run_.step) == problem.steps + 1
    for kind in BINDING[name]:
        assert shares[f"{kind}_active"] >= 0.05, f"{name}: {kind} binds on {shares[f'{kind}_active']:.3%} of the steps"
    arms = build_arms(problem)
    team = stacked_limits(problem.limits, [arm.robot.joint_limits() for arm in arms])
    applied = applied_types(problem)
    if "velocity" in applied:
        assert np.all(np.abs(run_.qd) <= team["velocity"] + KEEP)
    if "acceleration" in applied:
        assert np.all(np.abs(run_.qdd) <= team["acceleration"] + KEEP)
    if "position" in applied:
        assert np.all((run_.q >= team["position_lower"] - KEEP) & (run_.q <= team["position_upper"] + KEEP))
    if "torque" in applied:
        dynamics = TeamDynamics(arms)
        tau = np.array([dynamics.inverse_dynamics(run_.q[k], run_.qd[k], run_.qdd[k]) for k in range(len(run_.step))])
        assert np.all(np.abs(tau) <= team["torque"] * (1 + KEEP))
        # the limits bind where they should: the torques reach their limits, no further
        assert np.isclose(np.max(np.abs(tau) / team["torque"]), 1.0, atol=KEEP)


def test_pentagram_fast_binds_speed_and_acceleration(fast_run):
    run_, shares = fast_run
    _check_binds_and_keeps("pentagram-fast", run_, shares)
    assert math.isnan(shares["position_active"]) and math.isnan(shares["torque_active"])
    assert np.nanmax(run_.tracking_error[run_.t >= 0.5]) < 0.01  # the soft task still tracks (m)


def test_point_to_point_cell_binds_speed_and_arrives(cell_run):
    run_, shares = cell_run
    _check_binds_and_keeps("point-to-point-cell", run_, shares)
    assert np.all(run_.tracking_error[run_.t >= 5.5] < 0.01)  # every arm within 1 cm over the last 0.5 s
    assert np.max(np.abs(run_.qd)) == pytest.approx(0.294, abs=KEEP)  # the speed limit is reached


@pytest.mark.slow
def test_pentagram_payload_binds_the_torque_ratings(payload_run):
    run_, shares = payload_run
    _check_binds_and_keeps("pentagram-payload", run_, shares)


def test_pentagram_payload_binds_from_its_start():
    """The payload's first 500 steps (the default suite's share of the slow test above): the
    shoulders' 150 N m binds from the first step, every torque within its rating."""
    problem = load_problem("pentagram-payload")
    instance = instantiate(problem)
    run_ = rollout(problem, create_backend("exact-structured"), instance=instance, steps=500)
    activity = rollout_activity(problem, run_, instance)
    assert set(activity) == {"acceleration", "torque"}
    on = activity["torque"].reshape(len(run_.step), problem.arms.count, 6)
    assert on[0, :, 1].all()  # every shoulder on its rating at step 0 (q(0) needs 150.7 N m at rest)
    assert active_shares(activity)["torque_active"] >= 0.05
    dynamics = TeamDynamics(instance.arms)
    limit = np.tile([150.0, 150.0, 150.0, 28.0, 28.0, 28.0], problem.arms.count)
    tau = np.array([dynamics.inverse_dynamics(run_.q[k], run_.qd[k], run_.qdd[k]) for k in range(len(run_.step))])
    assert np.all(np.abs(tau) <= limit * (1 + KEEP))


def test_active_by_type_finds_each_bound_where_it_is_met():
    """Hand-made steps: a joint on its acceleration limit, on its speed bound, just inside both
    (by 1e-3, far beyond the tolerance), and a torque on its rating (qdd from forward dynamics)."""
    problem = load_problem("pentagram-fast", ["limits.overrides=[]"])  # the UR5's own limits, no payload
    instance = instantiate(problem)
    N = instance.q0.size
    q = np.tile(instance.q0, (4, 1))
    qd, qdd = np.zeros((4, N)), np.zeros((4, N))
    qdd[0, 0] = 15.0  # acceleration bound of arm 1's base
    qd[1, 7] = np.pi - 0.005  # arm 2's shoulder: the speed bound kv (v - qd) = 1000 * 0.005 = 5 rad/s^2
    qdd[1, 7] = 1000.0 * (np.pi - qd[1, 7])
    qdd[2, 0] = 15.0 - 1e-3
    qd[2, 7], qdd[2, 7] = np.pi - 0.005, 1000.0 * 0.005 - 1e-3
    dynamics = TeamDynamics(instance.arms)
    tau = dynamics.gravity(q[3])  # the torques that hold q(0); the shoulders' are about -32 N m
    scale = (abs(tau[13]) + 0.5) / 150.0  # torque limits scaled so that the shoulders' is 0.5 N m above
    tau[13] = -150.0 * scale  # arm 3's shoulder on its limit (a small acceleration)
    qdd[3] = dynamics.forward_dynamics(q[3], qd[3], tau)
    limits = dataclasses.replace(problem.limits, torque=True, torque_scale=scale)
    robot_limits = [arm.robot.joint_limits() for arm in instance.arms]
    consensus = problem_topology(problem).consensus
    activity = active_by_type(limits, robot_limits, consensus, instance.arms, q, qd, qdd)
    assert list(activity) == ["velocity", "acceleration", "torque"]
    assert np.argwhere(activity["acceleration"]).tolist() == [[0, 0]]
    assert np.argwhere(activity["velocity"]).tolist() == [[1, 7]]
    assert np.argwhere(activity["torque"][3]).tolist() == [[13]]
    # on the other steps, exactly where |tau| (RNEA) is at or beyond its scaled limit: arm 1's
    # shoulder where its base accelerates at 15 rad/s^2 (the inertial coupling M[1, 0] qdd_0)
    limit = scale * np.tile([150.0, 150.0, 150.0, 28.0, 28.0, 28.0], problem.arms.count)
    for k in range(3):
        rnea = np.abs(dynamics.inverse_dynamics(q[k], qd[k], qdd[k]))
        np.testing.assert_array_equal(activity["torque"][k], rnea >= limit - TOLERANCE * np.maximum(1.0, limit))
    shares = active_shares(activity)
    assert shares["acceleration_active"] == shares["velocity_active"] == 0.25
    assert math.isnan(shares["position_active"])
    with pytest.raises(ValueError, match="tolerance"):
        active_by_type(limits, robot_limits, consensus, instance.arms, q, qd, qdd, tolerance=-1.0)
    assert TOLERANCE == 1e-6


def test_without_limit_leaves_out_that_type_only():
    fast = load_problem("pentagram-fast")
    no_speed, left = without_limit(fast, "velocity")
    assert left == "acceleration" and no_speed.limits.apply == ("acceleration",)
    assert no_speed.limits.task == "soft" and no_speed.limits.weight == fast.limits.weight
    assert no_speed.hash != fast.hash
    payload = load_problem("pentagram-payload")
    no_torque, left = without_limit(payload, "torque")
    assert left == "acceleration" and not no_torque.limits.torque
    only_torque, left = without_limit(payload, "acceleration")
    assert left == "torque" and only_torque.limits.apply == () and only_torque.limits.torque
    single = load_problem("pentagram-fast", ['limits.apply=["velocity"]'])
    none, left = without_limit(single, "velocity")
    assert none.limits is None and left == "no limits (hard task)"
    with pytest.raises(ValueError, match="does not apply 'torque'"):
        without_limit(fast, "torque")
    # and the problem without velocity limits really runs faster than the limit
    run_ = rollout(no_speed, create_backend("exact-structured"), steps=300)
    assert np.max(np.abs(run_.qd[:, :3])) > 1.2 + 0.05


def test_limit_costs_against_the_runs_without_each_type():
    """The costs are the differences of real closed loops: each row's `with` values are those of
    the problem's own exact-structured run, its `without` values those of the problem without
    that type, rolled out again here."""
    problem = load_problem("pentagram-fast", ["time.duration=0.3"])
    costs = limit_costs(problem)
    assert costs["limit"].tolist() == ["velocity", "acceleration"]
    base = rollout(problem, create_backend("exact-structured"))
    shares = active_shares(rollout_activity(problem, base))
    for _, row in costs.iterrows():
        other, _ = without_limit(problem, row["limit"])
        again = rollout(other, create_backend("exact-structured"))
        assert row["status_without"] == "solved"
        assert row["steps_active"] == shares[f"{row['limit']}_active"] > 0.05
        assert row["task_residual_max"] == np.nanmax(base.task_residual)
        assert row["task_residual_max_without"] == np.nanmax(again.task_residual)
        assert row["residual_cost"] == row["task_residual_max"] - row["task_residual_max_without"]
        drift = np.max(np.abs(base.q[-1] - base.q_desired))
        drift_without = np.max(np.abs(again.q[-1] - again.q_desired))
        assert row["drift_cost"] == pytest.approx(drift - drift_without, rel=1e-12, abs=1e-15)
    assert limit_costs(load_problem("pentagram")).empty


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_has_a_row_per_limit_type(tmp_path):
    """A run of a limited problem records limit_costs.csv and the report's limits section lists
    position, velocity, acceleration and torque, each with its share of steps active and its
    costs; re-rendering from the files gives the same report."""
    out = tmp_path / "run"
    result = run(
        "pentagram-fast",
        "exact-structured",
        ["time.duration=0.1"],
        mode="closed-loop",
        out=out,
        cache=None,
    )
    assert result.ok
    costs = pd.read_csv(out / "limit_costs.csv")
    summary = pd.read_csv(out / "summary.csv")
    assert costs["limit"].tolist() == ["velocity", "acceleration"]
    assert summary.loc[0, "velocity_active"] == pytest.approx(costs.loc[0, "steps_active"], rel=1e-5)
    text = (out / "report.md").read_text()
    section = text[text.index("### Each limit type") :]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in section.splitlines() if line.startswith("| ")}
    assert {"position", "velocity", "acceleration", "torque"} <= set(rows)
    assert rows["position"].startswith("| position | no |") and rows["torque"].startswith("| torque | no |")
    share = f"{costs.loc[0, 'steps_active']:.3g}"
    assert rows["velocity"].startswith(f"| velocity | yes | {share} | acceleration |")
    assert f"{costs.loc[1, 'residual_cost']:.3g}" in rows["acceleration"]
    assert "velocity_active" in text and "acceleration_active" in text
    render(out)
    assert (out / "report.md").read_text() == text


def test_pentagram_speed_runs_the_same_curve_faster():
    slow, fast = pentagram(), pentagram(speed=2.5)
    for t in (0.0, 0.37, 1.9, 7.1):
        r, rd, rdd = slow.evaluate(2.5 * t)
        f, fd, fdd = fast.evaluate(t)
        np.testing.assert_allclose(f, r, atol=1e-14)
        np.testing.assert_allclose(fd, 2.5 * rd, atol=1e-14)
        np.testing.assert_allclose(fdd, 2.5**2 * rdd, atol=1e-13)
    assert load_problem("pentagram-payload").path.spec()["terms"][0]["omega"] == pytest.approx(2.5 * math.pi / 5)
    with pytest.raises(ProblemFileError, match="path.speed"):
        load_problem("pentagram", ["path.speed=-1.0"])
    with pytest.raises(ProblemFileError, match="path.speed"):
        load_problem("point-to-point", ["path.speed=2.0"])


def _check_motors_at_their_ratings(problem, run_, share: float) -> None:
    """The MuJoCo plant's applied torques (``Rollout.torque``, N m) reach the ratings of the robot
    file on at least ``share`` of the steps and never pass them; where the plant clipped a
    command (``Rollout.saturated``: ``|tau_c| > tau_max``), the computed torque
    ``tau_c = M(q) qdd + n(q, qd)`` passed the rating by round-off only (1e-9 relative)."""
    arms = build_arms(problem)
    limit = stacked_limits(problem.limits, [arm.robot.joint_limits() for arm in arms])["torque"]
    torque = run_.torque
    assert torque is not None and torque.shape == (len(run_.step), limit.size)
    assert np.all(np.abs(torque) <= limit * (1 + KEEP))
    at_rating = np.any(np.abs(torque) >= limit * (1 - TOLERANCE), axis=1)
    assert at_rating.mean() >= share, f"the motors are at their ratings on {at_rating.mean():.3%} of the steps"
    clipped = np.flatnonzero(run_.saturated.any(axis=1))
    dynamics = TeamDynamics(arms)
    for k in clipped[:: max(1, clipped.size // 50)]:
        tau_c = dynamics.inverse_dynamics(run_.q[k], run_.qd[k], run_.qdd[k])
        assert np.all(np.abs(tau_c) <= limit * (1 + KEEP)), f"step {k}: the plant clipped more than round-off"


def test_pentagram_payload_mujoco_drives_the_motors_into_their_ratings():
    """The first 500 steps of pentagram-payload-mujoco (the slow test below runs it whole): the
    torque rows bind from the first step in MuJoCo as on the kinematic plant, and the motors the
    plant drives work at their ratings."""
    problem = load_problem("pentagram-payload-mujoco")
    assert problem.simulation.plant == "mujoco"
    instance = instantiate(problem)
    run_ = rollout(problem, create_backend("exact-structured"), instance=instance, steps=500)
    assert run_.completed, run_.reason
    shares = active_shares(rollout_activity(problem, run_, instance))
    assert shares["torque_active"] >= 0.05
    _check_motors_at_their_ratings(problem, run_, 0.05)


@pytest.mark.slow
def test_pentagram_payload_mujoco_binds_the_torque_ratings_over_the_whole_run():
    run_, shares = _full_run("pentagram-payload-mujoco")
    _check_binds_and_keeps("pentagram-payload-mujoco", run_, shares)
    _check_motors_at_their_ratings(load_problem("pentagram-payload-mujoco"), run_, 0.05)
