"""The plants: robot inertials, the team's dynamics, the kinematic and MuJoCo plants.

Tolerances and why:

- DH/URDF to MJCF: end-effector positions from MuJoCo's kinematics and pinocchio's agree to
  1e-12 m, and MuJoCo's joint-space inertia matrix and bias forces agree with pinocchio's CRBA and
  RNEA to 1e-10 (both are exact rigid-body algorithms on the same parameters: only round-off,
  relative 1e-16 on entries of order 1, separates them).
- Perfect model, MuJoCo's semi-implicit Euler at one substep: MuJoCo's acceleration
  ``M^-1 (tau - n)`` with ``tau = M qdd + n`` is the commanded ``qdd`` to round-off (about 1e-14
  rad/s^2), so the closed loop reproduces the kinematic plant's joint trajectory to 1e-10 rad
  over the run (round-off, amplified by the closed loop's feedback, stays far below that).
- Perfect model, RK4 with several substeps: MuJoCo integrates the continuous response to the
  torque held over each period, while the kinematic plant's semi-implicit Euler moves each step
  by ``tau^2 qdd`` instead of ``tau^2 qdd / 2``: a first-order discretisation error, so the
  difference of the joint trajectories shrinks in proportion to ``tau`` (ratio 2 when ``tau``
  halves; asserted within [1.6, 2.4]), and both track the path to the same few micrometres.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from qpbench.analysis.metrics import summarize
from qpbench.backends import create_backend
from qpbench.core.dynamics import TeamDynamics
from qpbench.core.errors import ProblemFileError, RobotDescriptionError
from qpbench.core.kinematics import Arm, placement
from qpbench.core.robot import description_from_table, load_builtin_robot
from qpbench.engine.simulate import rollout
from qpbench.model.plants import MujocoSettings
from qpbench.model.plants.mjcf import team_mjcf
from qpbench.model.plants.mujoco_ import MujocoPlant
from qpbench.spec.problem import load_problem, problem_from_dict

SHORT = ["arms.count=2", "topology.pinned=[1]", "time.duration=0.5", "metrics.transient=0.0"]
MUJOCO = 'simulation.plant="mujoco"'

URDF = """<?xml version="1.0"?>
<robot name="tilted2">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="0.15 0 0" rpy="0 0 0"/><mass value="1.5"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.012" iyz="0" izz="0.012"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.1 0.01 0" rpy="0.1 0 0"/><mass value="0.8"/>
      <inertia ixx="0.001" ixy="0.0001" ixz="0" iyy="0.004" iyz="0" izz="0.004"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="12" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0.2 0 0"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-3" upper="3" effort="7" velocity="1"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="link2"/><child link="tip"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>
</robot>
"""


def _team(tmp_path):
    (tmp_path / "tilted2.urdf").write_text(URDF)
    urdf = description_from_table({"urdf": "tilted2.urdf", "ee_frame": "tip"}, "tilted2", "test", tmp_path)
    robots = [load_builtin_robot("ur5"), load_builtin_robot("three-axis"), urdf]
    bases = [([0, 0, 0], [0, 0, math.pi]), ([0.4, 1.0, 0.2], [0.1, -0.2, 0.3]), ([-1, 0.5, 0], [0, 0.4, 0])]
    return [Arm(i + 1, r, placement(*b), np.zeros(3)) for i, (r, b) in enumerate(zip(robots, bases))]


def test_inertials_and_torque_limits_are_parsed():
    ur5 = load_builtin_robot("ur5")
    model = ur5.build_model()
    masses = [model.inertias[j].mass for j in range(1, model.njoints)]
    np.testing.assert_allclose(masses, [3.7, 8.393, 2.33, 1.219, 1.219, 0.1879])  # Universal Robots' table
    np.testing.assert_allclose(model.inertias[2].lever, [0.2125 - 0.425, 0.0, 0.11336])  # DH frame 2, moved to joint 2
    np.testing.assert_array_equal(ur5.torque_limits(), [150, 150, 150, 28, 28, 28])
    three = load_builtin_robot("three-axis").build_model()
    assert sum(three.inertias[j].mass for j in range(1, three.njoints)) == pytest.approx(1.2)
    # the description round-trips through its table (manifests)
    again = description_from_table(ur5.to_table(), "ur5", "test")
    assert again == ur5


def test_urdf_takes_its_own_inertials_and_effort(tmp_path):
    arm = _team(tmp_path)[2]
    np.testing.assert_allclose(arm.robot.torque_limits(), [12.0, 7.0])
    assert arm.model.inertias[1].mass == pytest.approx(1.5)
    assert arm.model.inertias[2].mass == pytest.approx(0.8)


def test_bad_inertials_are_rejected():
    rows = [{"a": 0.1, "joint": "revolute", "mass": 1.0, "com": [0, 0, 0], "inertia": [1, 1, -1, 0, 0, 0]}]
    with pytest.raises(RobotDescriptionError, match="not positive definite"):
        description_from_table({"convention": "standard", "rows": rows}, "r", "f.toml")
    with pytest.raises(RobotDescriptionError, match="need the link's 'mass'"):
        description_from_table({"convention": "standard", "rows": [{"a": 0.1, "com": [0, 0, 0]}]}, "r", "f.toml")
    with pytest.raises(RobotDescriptionError, match="limits.torque' has 1 values but the arm has 6"):
        table = load_builtin_robot("ur5").to_table() | {"limits": {"torque": [1.0]}}
        description_from_table(table, "ur5", "f.toml")


def test_dynamics_crba_rnea_agree(tmp_path):
    arms = _team(tmp_path)
    dyn = TeamDynamics(arms)
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.normal(size=(3, dyn.N))
    M = dyn.mass_matrix(q)
    np.testing.assert_allclose(M, M.T, atol=0)
    assert np.linalg.eigvalsh(M).min() > 0
    assert np.all(M[:6, 6:] == 0)  # the arms do not interact
    tau = dyn.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(M @ qdd + dyn.nonlinear_effects(q, qd), tau, atol=1e-10)
    np.testing.assert_allclose(dyn.forward_dynamics(q, qd, tau), qdd, atol=1e-9)
    np.testing.assert_allclose(dyn.nonlinear_effects(q, 0 * qd), dyn.gravity(q), atol=1e-12)


def test_mjcf_agrees_with_pinocchio(tmp_path):
    """The generated MJCF's kinematics and dynamics against pinocchio's, on DH (standard and
    modified) and URDF arms at tilted bases."""
    arms = _team(tmp_path)
    model = mujoco.MjModel.from_xml_string(team_mjcf(arms, 0.001, MujocoSettings()))
    data = mujoco.MjData(model)
    dyn = TeamDynamics(arms)
    assert model.nq == model.nv == model.nu == dyn.N
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd = rng.uniform(-2, 2, size=(2, dyn.N))
        data.qpos[:], data.qvel[:] = q, qd
        mujoco.mj_forward(model, data)
        for i, arm in enumerate(arms):
            sl = slice(int(dyn.offsets[i]), int(dyn.offsets[i + 1]))
            np.testing.assert_allclose(data.site(f"arm{arm.index}_ee").xpos, arm.position(q[sl]), atol=1e-12)
        M = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, M)
        np.testing.assert_allclose(M, dyn.mass_matrix(q), atol=1e-10)
        np.testing.assert_allclose(data.qfrc_bias, dyn.nonlinear_effects(q, qd), atol=1e-10)
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], np.concatenate([a.robot.torque_limits() for a in arms]))


def test_kinematic_plant_is_the_semi_implicit_euler():
    """The default plant reproduces ``qd <- qd + tau qdd; q <- q + tau qd`` bit for bit."""
    problem = load_problem("pentagram", SHORT)
    run = rollout(problem, create_backend("exact"))
    assert run.plant == {"plant": "kinematic"} and run.torque is None
    tau = problem.period
    qd = run.qd[:-1] + tau * run.qdd[:-1]
    q = run.q[:-1] + tau * qd
    assert np.array_equal(qd, run.qd[1:]) and np.array_equal(q, run.q[1:])


def test_perfect_model_euler_matches_kinematic_plant():
    kinematic = rollout(load_problem("pentagram", SHORT), create_backend("exact"))
    euler = load_problem(
        "pentagram", SHORT + [MUJOCO, 'simulation.mujoco.integrator="Euler"', "simulation.mujoco.substeps=1"]
    )
    run = rollout(euler, create_backend("exact"))
    assert run.status == "solved" and run.plant["plant"] == "mujoco"
    assert np.abs(run.q - kinematic.q).max() < 1e-10
    assert np.abs(run.tracking_error - kinematic.tracking_error).max() < 1e-10
    assert not run.saturated.any()


def test_perfect_model_rk4_converges_to_kinematic_plant_at_first_order():
    """The difference is the kinematic plant's first-order discretisation error: it halves with tau."""
    base = ["arms.count=1", "topology.pinned=[1]", "time.duration=0.3"]
    gaps, tracking = [], []
    for period in (0.001, 0.0005):
        over = base + [f"time.period={period}"]
        kinematic = rollout(load_problem("pentagram", over), create_backend("exact"))
        run = rollout(
            load_problem("pentagram", over + [MUJOCO, "simulation.mujoco.substeps=4"]), create_backend("exact")
        )
        gaps.append(np.abs(run.q - kinematic.q).max())
        tracking.append((kinematic.tracking_error[-1].max(), run.tracking_error[-1].max()))
    assert 1.6 < gaps[0] / gaps[1] < 2.4, gaps
    for kin, mj in tracking:
        assert kin < 1e-4 and mj < 1e-4  # both on the path (m), 0.3 s into the task


def test_mismatch_degrades_tracking_and_is_recorded():
    perfect = rollout(load_problem("pentagram", SHORT + [MUJOCO]), create_backend("exact"))
    worst = perfect.tracking_error[perfect.t >= 0.25].max()
    for setting in ("payload=2.0", "mass_scale=1.3", "friction=0.5"):
        problem = load_problem("pentagram", SHORT + [MUJOCO, f"simulation.mujoco.{setting}"])
        run = rollout(problem, create_backend("exact"))
        key, value = setting.split("=")
        assert run.plant[key] == float(value)
        assert run.tracking_error[run.t >= 0.25].max() > 10 * worst, setting


def _weak_ur5_problem(extra):
    table = load_builtin_robot("ur5").to_table()
    table["limits"] = {"torque": [150.0, 20.0, 150.0, 28.0, 28.0, 28.0]}  # below the shoulder's gravity load
    raw = {
        "name": "weak",
        "time": {"duration": 0.2},
        "path": {"kind": "pentagram"},
        "robots": {"weak": {k: v for k, v in table.items() if k != "name"}},
        "arms": {"count": 1, "robot": "weak", "base_rpy": [0, 0, math.pi], "offset": [-0.05, 0.3, -0.2]},
        "gains": {"gamma": 0.5, "varrho": 100, "vs": 70, "rho": 70, "mu": 70, "omega": 0.2},
        "simulation": {"plant": "mujoco", "divergence_error": 10.0, "divergence_velocity": 1e4},
    }
    return problem_from_dict(raw, "test", extra)


def test_torque_saturation_is_recorded_per_step_and_joint():
    run = rollout(_weak_ur5_problem([]), create_backend("exact"))
    assert run.saturated.shape == run.q.shape
    assert run.saturated[:, 1].all() and not run.saturated[:, [0, 2, 3, 4, 5]].any()
    finite = np.isfinite(run.torque).all(axis=1)
    assert np.abs(run.torque[finite, 1]).max() <= 20.0
    row = summarize(run, 0.0)
    assert row["plant"] == "mujoco" and row["saturation_fraction"] == pytest.approx(1 / 6, rel=0.05)
    assert row["tracking_error_max"] > 5e-3  # the arm sags: a 20 N m shoulder cannot hold it
    free = rollout(_weak_ur5_problem(["simulation.mujoco.saturation=false"]), create_backend("exact"))
    assert not free.saturated.any() and summarize(free, 0.0)["tracking_error_max"] < 1e-3


def test_actuator_and_sensor_noise_are_seeded_channels():
    from qpbench.core.noise import Noise, NoiseSetting

    problem = load_problem("pentagram", SHORT + [MUJOCO])
    clean = rollout(problem, create_backend("exact"), noise=None)
    for channel, amplitude in (("actuator", 0.5), ("sensor", 1e-4)):
        setting = NoiseSetting(channel, Noise("gaussian", amplitude, 7))
        a = rollout(problem, create_backend("exact"), noise=setting)
        b = rollout(problem, create_backend("exact"), noise=setting)
        assert a.noise["channel"] == channel
        assert np.array_equal(a.q, b.q)  # seeded
        late = a.t >= 0.25
        assert a.tracking_error[late].max() > 2 * clean.tracking_error[late].max(), channel
    kinematic = rollout(
        load_problem("pentagram", SHORT),
        create_backend("exact"),
        noise=NoiseSetting("actuator", Noise("gaussian", 0.5, 7)),
    )
    assert kinematic.status == "not-applicable" and "mujoco plant" in kinematic.reason


@pytest.mark.parametrize(
    "overrides, field, message",
    [
        (['simulation.plant="bullet"'], "simulation.plant", "must be one of"),
        ([MUJOCO, "simulation.mujoco.substeps=0"], "simulation.mujoco.substeps", ">= 1"),
        ([MUJOCO, 'simulation.mujoco.integrator="leapfrog"'], "simulation.mujoco.integrator", "must be one of"),
        ([MUJOCO, "simulation.mujoco.mass_scale=0"], "simulation.mujoco.mass_scale", "positive"),
        ([MUJOCO, "simulation.mujoco.payload=-1"], "simulation.mujoco.payload", "non-negative"),
        ([MUJOCO, "simulation.mujoco.saturation=1"], "simulation.mujoco.saturation", "true or false"),
        ([MUJOCO, "simulation.mujoco.gravity=1"], "simulation.mujoco.gravity", "unknown key"),
        (["simulation.mujoco.payload=1.0"], "simulation.mujoco", 'simulation.plant is "kinematic"'),
        (
            ['noise.channel="actuator"', 'noise.kind="gaussian"', "noise.amplitude=1.0"],
            "noise.channel",
            "exists only in the MuJoCo plant",
        ),
    ],
)
def test_bad_plant_settings_name_the_field(overrides, field, message):
    with pytest.raises(ProblemFileError, match=message) as info:
        load_problem("pentagram", overrides)
    assert info.value.field == field


def test_massless_robot_is_rejected_by_the_mujoco_plant(tmp_path):
    robot = description_from_table({"convention": "standard", "rows": [{"a": 0.3}, {"a": 0.2}]}, "bare", "test")
    arm = Arm(1, robot, placement([0, 0, 0], [0, 0, 0]), np.zeros(3))
    with pytest.raises(RobotDescriptionError, match="needs every moving link's inertial parameters"):
        MujocoPlant([arm], 0.001, MujocoSettings(), 10)


def test_plant_study_writes_its_report(tmp_path):
    from qpbench.apps.studies.plants import SETTINGS, run_study, write_study
    from qpbench.engine.solver_config import resolve_solvers

    problem = load_problem(
        "pentagram-mujoco", ["arms.count=1", "topology.pinned=[1]", "time.duration=0.05", "metrics.transient=0.0"]
    )
    chosen = [SETTINGS[0], SETTINGS[1], ("weak motors", {"torque_scale": 0.1})]  # 15 N m shoulder < gravity
    table, traces = run_study(problem, resolve_solvers("exact"), chosen, every=5)
    assert list(table["setting"]) == [label for label, _ in chosen]
    assert list(table["plant"]) == ["kinematic", "mujoco", "mujoco"]
    assert table["saturation_fraction"].iloc[2] > 0  # weak motors saturate
    report = write_study(tmp_path, problem, table, traces, {"exact": {}}, 1, "test", chosen).read_text()
    assert "Which solvers keep tracking" in report and "weak motors" in report
    for name in ("xy_paths", "tracking_error", "joint_drift", "snapshots_3d"):
        assert (tmp_path / "figures" / f"{name}.png").is_file()


def test_commanded_acceleration_and_torque_rms_from_a_run():
    """``qdd_rms`` and ``torque_rms`` are the RMS over every (step, joint) pair of the commanded
    accelerations and the applied torques, computed here again from the rollout's arrays; a 2 kg
    payload the controller does not know makes the commanded accelerations grow by far more
    than the tracking error would suggest (here from 0.43 to 44 rad/s^2, asserted > 30x), and
    the kinematic plant has no torque RMS."""
    perfect = rollout(load_problem("pentagram", SHORT + [MUJOCO]), create_backend("exact"))
    payload = rollout(
        load_problem("pentagram", SHORT + [MUJOCO, "simulation.mujoco.payload=2.0"]), create_backend("exact")
    )
    rows = {}
    for name, run in (("perfect", perfect), ("payload", payload)):
        row = summarize(run, 0.0)
        assert row["qdd_rms"] == pytest.approx(math.sqrt(np.mean(run.qdd**2)), rel=1e-12)
        assert row["torque_rms"] == pytest.approx(math.sqrt(np.mean(run.torque**2)), rel=1e-12)
        # per joint: the per-arm norm's RMS over the square root of the joints per arm (6 for the UR5)
        assert row["qdd_rms"] == pytest.approx(row["qdd_norm_rms"] / math.sqrt(6), rel=1e-12)
        rows[name] = row
    assert rows["payload"]["qdd_rms"] > 30 * rows["perfect"]["qdd_rms"]
    assert rows["payload"]["torque_rms"] > rows["perfect"]["torque_rms"]
    kinematic = summarize(rollout(load_problem("pentagram", SHORT), create_backend("exact")), 0.0)
    assert math.isnan(kinematic["torque_rms"]) and kinematic["qdd_rms"] > 0


def test_plant_study_draws_nothing_for_what_it_does_not_measure(tmp_path, monkeypatch):
    """A run that stopped early has no joint drift: the table says so (NaN, rendered –), its
    trace carries none, the drift figure draws no bar for it (one bar per measured run) and
    marks it "n/m"; the 3-D drawing of the team has equal axes; the text calls the study an
    analogue of the paper's Fig. 5 and gives the commanded qdd RMS and the torque RMS."""
    import matplotlib.pyplot as plt

    from qpbench.apps.studies.plants import COLUMNS, run_study, write_study
    from qpbench.engine.solver_config import resolve_solvers

    problem = load_problem(
        "pentagram-mujoco", ["arms.count=1", "topology.pinned=[1]", "time.duration=0.05", "metrics.transient=0.0"]
    )
    # the 2 kg payload pulls the arm off the path by more than 5e-4 m within 0.05 s (the perfect
    # model stays within 1.4e-4 m): its runs stop early
    chosen = [("mujoco (perfect model)", {}), ("payload 2 kg", {"payload": 2.0})]
    strict = load_problem(
        "pentagram-mujoco",
        [
            "arms.count=1",
            "topology.pinned=[1]",
            "time.duration=0.05",
            "metrics.transient=0.0",
            "simulation.divergence_error=5e-4",
        ],
    )
    table, traces = run_study(strict, resolve_solvers("exact,znn"), chosen, every=5)
    stopped = table["status"] != "solved"
    assert list(stopped) == [False, False, True, True], table[["setting", "solver", "status"]]
    assert table.loc[stopped, "joint_drift_max"].isna().all() and table.loc[~stopped, "joint_drift_max"].gt(0).all()
    by = {(t.setting, t.solver): t for t in traces}
    assert np.isnan(by["payload 2 kg", "exact"].drift).all()
    assert np.isfinite(by["mujoco (perfect model)", "exact"].drift).all()

    figures = {}
    close = plt.close

    def keep(fig=None):
        figures[fig.axes[0].get_title() if fig is not None and fig.axes else None] = fig

    monkeypatch.setattr(plt, "close", keep)
    report = write_study(tmp_path, problem, table, traces, {"exact": {}, "znn": {}}, 1, "test", chosen).read_text()
    monkeypatch.setattr(plt, "close", close)
    drift = next(f for title, f in figures.items() if title and "joint drift at T" in title)
    bars = drift.axes[0].patches
    assert len(bars) == int((~stopped).sum()) == 2 and all(np.isfinite(b.get_height()) for b in bars)
    assert sorted(b.get_height() for b in bars) == pytest.approx(sorted(table.loc[~stopped, "joint_drift_max"]))
    assert [t.get_text() for t in drift.axes[0].texts].count("n/m") == int(stopped.sum())
    team = next(f for f in figures.values() if f is not None and f.axes and f.axes[0].name == "3d")
    team.canvas.draw()
    for ax in team.axes:
        spans = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
        scale = spans / np.array(ax.get_box_aspect())
        np.testing.assert_allclose(scale, scale[0], rtol=1e-9)
    for f in figures.values():
        close(f)
    assert "An analogue of the paper's Fig. 5, not a reproduction" in report and "CoppeliaSim" in report
    assert "qdd_rms" in COLUMNS and "torque_rms" in COLUMNS
    perfect = table[(table["setting"] == "mujoco (perfect model)") & (table["solver"] == "exact")].iloc[0]
    assert f"{perfect['qdd_rms']:.3g}" in report and "no run completed" in report


def test_bench_times_the_mujoco_plant():
    from qpbench.apps.bench.suite import plant_comparison

    row = plant_comparison(repeats=1, duration=0.02)
    assert row["arms"] == 8 and row["steps"] == 21
    assert 0 < row["plant_share_of_step"] and row["mj_step_median_us"] > 0 and row["computed_torque_median_us"] > 0


def test_robustness_sweeps_the_plant_channels():
    from qpbench.apps.robustness import sweep_noise
    from qpbench.engine.solver_config import resolve_solvers

    problem = load_problem(
        "pentagram-mujoco", ["arms.count=1", "topology.pinned=[1]", "time.duration=0.1", "metrics.transient=0.05"]
    )
    for channel, amplitude in (("actuator", 1.0), ("sensor", 1e-3)):  # N m; rad and rad/s
        table, _ = sweep_noise(problem, resolve_solvers("exact"), ["gaussian"], [channel], [0.0, amplitude])
        assert list(table["status"]) == ["solved"] * 2 and set(table["channel"]) == {channel}
        errors = table["tracking_error_max"].to_numpy()
        assert errors[1] > 3 * errors[0], channel
    kinematic = load_problem("pentagram", ["arms.count=1", "topology.pinned=[1]", "time.duration=0.1"])
    table, _ = sweep_noise(kinematic, resolve_solvers("exact"), ["gaussian"], ["actuator"], [1.0])
    assert list(table["status"]) == ["not-applicable"]


@pytest.mark.slow
def test_fig5_in_mujoco_tracks_like_the_kinematic_plant():
    """The whole 20 s, 8-arm task: with the perfect model the MuJoCo plant tracks the pentagram to
    micrometres after the transient and returns the joints to q_d, as the kinematic plant does."""
    from qpbench.analysis.metrics import summarize

    for name in ("pentagram", "pentagram-mujoco"):
        problem = load_problem(name)
        row = summarize(rollout(problem, create_backend("exact-structured")), 2.0)
        assert row["status"] == "solved" and row["tracking_error_max"] < 1e-5 and row["joint_drift_max"] < 1e-4, name
        if name == "pentagram-mujoco":
            assert row["saturation_fraction"] == 0 and 20 < row["torque_max"] < 150  # holds the arms, within limits
