"""The paper's figures, redrawn from a rollout's records (PNG, matplotlib's Agg backend).

- :func:`point_to_point_figure`: Fig. 1, (a) end-effector paths and the preset point, (b)
  distance to the point, (c) joint accelerations.
- :func:`tracking_figure`: Fig. 3, (a) X-Y paths ``A_i`` against ``r_d``, (b) tracking errors,
  (c) end-effector speed, (d) joint angles, (e) joint velocities, (f) joint accelerations.
- :func:`performance_figure`: Fig. 4, (a) ``||qd_i||``, (b) ``||qdd_i||``, (c) joint drift
  ``|q_i(T) - q_d|`` per arm and joint.

Every 3-D panel has equal axes (:func:`equal_axes_3d`): one metre is as long along x, y and z.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from qpbench.analysis.metrics import arm_norms, joint_drift  # noqa: E402
from qpbench.core.atomic import write_with  # noqa: E402
from qpbench.core.records import Rollout  # noqa: E402

#: The points of a figure's line, about: a series of ``n`` is drawn every ``max(1, n // MAX_POINTS)``-th
#: point (:func:`_stride`: fewer than ``2 MAX_POINTS``), an ECDF by at most ``MAX_POINTS + 2`` of its
#: order statistics (:func:`ecdf_steps`).
MAX_POINTS = 2000
#: Arms drawn per panel at most: a larger team is drawn by this many arms evenly spread over it
#: (the first and the last among them), and the panel's title says how many of how many.
MAX_ARMS_DRAWN = 64


def _stride(n: int) -> int:
    return max(1, n // MAX_POINTS)


def shown_arms(s: int) -> np.ndarray:
    """The arms (0-based) a figure draws of a team of ``s``: all of them up to
    :data:`MAX_ARMS_DRAWN`, else that many evenly spread (``round(linspace(0, s - 1, k))``)."""
    if s <= MAX_ARMS_DRAWN:
        return np.arange(s)
    return np.unique(np.round(np.linspace(0, s - 1, MAX_ARMS_DRAWN)).astype(int))


def _shown_note(s: int) -> str:
    """`` (k of s arms shown)`` when a figure draws a sample of the team, else nothing."""
    k = shown_arms(s).size
    return "" if k == s else f" ({k} of {s} arms shown)"


def _colours(s: int):
    cmap = plt.get_cmap("tab10" if s <= 10 else "viridis")
    return [cmap(i % 10) if s <= 10 else cmap(i / max(1, s - 1)) for i in range(s)]


def _arm_colours(s: int) -> list[tuple[int, tuple]]:
    """``(arm, colour)`` for each arm drawn (:func:`shown_arms`), coloured along the team."""
    shown = shown_arms(s)
    if shown.size == s:
        return list(enumerate(_colours(s)))
    cmap = plt.get_cmap("viridis")
    return [(int(i), cmap(i / max(1, s - 1))) for i in shown]


#: The margins and gaps of the per-solver figures (Fig. 3, Fig. 4: fixed sizes, fonts and panels),
#: in figure fractions: set once rather than by ``tight_layout``, which measures every text and
#: draws the figure once more (a third of a figure's time, drawn six times a run). They hold what
#: :data:`SHORT_TICKS` lets a linear axis write: tick labels of at most seven characters
#: (``−0.0375``, 68 px at 110 dpi), with the axis label beside them (``left`` is 108 px of the
#: 14-inch figure; ``wspace`` leaves 117 px between panels).
PANEL_LAYOUT = {"left": 0.07, "right": 0.985, "bottom": 0.075, "top": 0.9, "wspace": 0.3, "hspace": 0.36}

#: matplotlib's ScalarFormatter settings under which the per-solver figures are built: an offset
#: as soon as it saves two digits (``offset_threshold``: -0.2 + 1e-3 x [0, -0.25, ..., -1.75]
#: rather than -0.20000, -0.20025, ...) and a power-of-ten factor outside 1e-3 <= |tick| < 1e4
#: (``limits``), so a tick label keeps to seven characters whatever the data's span and centre
#: and fits :data:`PANEL_LAYOUT`'s fixed margins.
SHORT_TICKS = {"axes.formatter.offset_threshold": 2, "axes.formatter.limits": (-3, 4)}


def save_figure(fig, target: Path, layout: dict | None = None) -> None:
    """Write ``fig`` to ``target`` as a PNG (110 dpi) atomically, and close it: laid out by
    ``layout`` (``subplots_adjust``'s fractions) when given, else tight (``tight_layout``)."""
    if layout is None:
        fig.tight_layout()
    else:
        fig.subplots_adjust(**layout)
    write_with(target, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def equal_axes_3d(ax) -> None:
    """Give a 3-D axes (``projection="3d"``) equal axes: one data unit (m) is drawn as long along
    x, y and z, ``range_x / box_x = range_y / box_y = range_z / box_z``, by widening the data
    limits around the data (matplotlib's ``set_aspect("equal", adjustable="datalim")``) while
    the box keeps its shape. A TypeError names an axes that is not 3-D."""
    if getattr(ax, "name", None) != "3d":
        raise TypeError(f"equal_axes_3d: needs a 3-D axes (projection='3d'), got {type(ax).__name__}")
    ax.set_aspect("equal", adjustable="datalim")


def _joint_panel(ax, rollout: Rollout, data: np.ndarray, ylabel: str, title: str) -> None:
    k = _stride(len(rollout.t))
    for i, colour in _arm_colours(rollout.arms):
        ax.plot(rollout.t[::k], data[::k, rollout.arm_slice(i)], color=colour, lw=0.7)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title + _shown_note(rollout.arms), fontsize=10)


def _per_arm_panel(ax, rollout: Rollout, data: np.ndarray, ylabel: str, title: str, log: bool = False) -> None:
    k = _stride(len(rollout.t))
    for i, colour in _arm_colours(rollout.arms):
        values = data[::k, i]
        if log:
            values = np.maximum(values, 1e-16)
        ax.plot(rollout.t[::k], values, color=colour, lw=0.8, label=f"arm {i + 1}")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title + _shown_note(rollout.arms), fontsize=10)


def point_to_point_figure(rollout: Rollout, target: Path) -> None:
    """Fig. 1 of the paper for one rollout."""
    fig = plt.figure(figsize=(14, 4.2))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    k = _stride(len(rollout.t))
    for i, colour in _arm_colours(rollout.arms):
        path = rollout.translated[::k, i]
        ax.plot(path[:, 0], path[:, 1], path[:, 2], color=colour, lw=1.0)
        ax.scatter(*rollout.translated[0, i], color=colour, marker="o", s=18)
    ax.scatter(*rollout.desired[0], color="k", marker="*", s=120, label="preset point")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("(a) translated end-effector paths A_i", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    equal_axes_3d(ax)
    _per_arm_panel(
        fig.add_subplot(1, 3, 2), rollout, rollout.tracking_error, "distance (m)", "(b) distance to the preset point"
    )
    fig.axes[-1].legend(fontsize=7, ncol=2)
    _joint_panel(fig.add_subplot(1, 3, 3), rollout, rollout.qdd, "qdd (rad/s²)", "(c) joint accelerations")
    fig.suptitle(f"{rollout.problem}: {rollout.solver}", fontsize=11)
    save_figure(fig, target)


def tracking_figure(rollout: Rollout, target: Path) -> None:
    """Fig. 3 of the paper for one rollout."""
    with plt.rc_context(SHORT_TICKS):
        fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    ax = axes[0, 0]
    k = _stride(len(rollout.t))
    for i, colour in _arm_colours(rollout.arms):
        ax.plot(
            rollout.translated[::k, i, 0], rollout.translated[::k, i, 1], color=colour, lw=1.6, label=f"arm {i + 1}"
        )
    ax.plot(
        rollout.desired[::k, 0],
        rollout.desired[::k, 1],
        "k+",
        ms=4,
        markevery=max(1, len(rollout.t[::k]) // 60),
        label="r_d",
    )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("(a) X-Y paths A_i = f_i - h_i" + _shown_note(rollout.arms), fontsize=10)
    ax.legend(fontsize=6, ncol=3)
    _per_arm_panel(
        axes[0, 1], rollout, rollout.tracking_error, "error (m)", "(b) tracking error ||A_i - r_d||", log=True
    )
    _per_arm_panel(
        axes[0, 2],
        rollout,
        np.linalg.norm(rollout.ee_velocity, axis=2),
        "speed (m/s)",
        "(c) end-effector speed ||J_i qd_i||",
    )
    _joint_panel(axes[1, 0], rollout, rollout.q, "q (rad)", "(d) joint angles")
    _joint_panel(axes[1, 1], rollout, rollout.qd, "qd (rad/s)", "(e) joint velocities")
    _joint_panel(axes[1, 2], rollout, rollout.qdd, "qdd (rad/s²)", "(f) joint accelerations")
    fig.suptitle(f"{rollout.problem}: {rollout.solver}", fontsize=11)
    save_figure(fig, target, PANEL_LAYOUT)


def performance_figure(rollout: Rollout, target: Path) -> None:
    """Fig. 4 of the paper for one rollout."""
    with plt.rc_context(SHORT_TICKS):
        fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    _per_arm_panel(axes[0], rollout, arm_norms(rollout, rollout.qd), "||qd_i|| (rad/s)", "(a) ||qd_i||")
    _per_arm_panel(axes[1], rollout, arm_norms(rollout, rollout.qdd), "||qdd_i|| (rad/s²)", "(b) ||qdd_i||")
    ax = axes[2]
    drift = joint_drift(rollout)
    nmax = max(rollout.joints_per_arm)
    width = 0.8 / nmax
    shown = shown_arms(rollout.arms)
    for j in range(nmax):
        values = [drift[rollout.arm_slice(i)][j] if j < rollout.joints_per_arm[i] else np.nan for i in shown]
        ax.bar(
            np.arange(1, shown.size + 1) + (j - (nmax - 1) / 2) * width,
            np.maximum(values, 1e-16),
            width=width,
            label=f"joint {j + 1}",
        )
    ax.set_yscale("log")
    if shown.size < rollout.arms:  # a sample: each bar named by its arm's number
        ticks = np.arange(0, shown.size, max(1, shown.size // 8))
        ax.set_xticks(ticks + 1, [str(int(shown[t]) + 1) for t in ticks])
    ax.set_xlabel("arm")
    ax.set_ylabel("|q_i(T) - q_d| (rad)")
    title = "(c) joint drift" if rollout.completed else "(c) joint drift (run stopped early: none)"
    title += _shown_note(rollout.arms)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6, ncol=2)
    fig.suptitle(f"{rollout.problem}: {rollout.solver}", fontsize=11)
    save_figure(fig, target, {**PANEL_LAYOUT, "bottom": 0.13, "top": 0.84})


def envelope(values, limit: int = MAX_POINTS) -> np.ndarray:
    """The indices, in order, of the points of the series ``values`` a figure draws: all of them
    up to ``limit`` (``limit >= 2``), else in each run of ``k = ceil(2 n / limit)`` consecutive
    points the smallest and the largest finite value (NaN and inf left out), at most ``limit``
    indices. Unlike a stride it keeps every extreme: a one-step spike, an activation of a single
    step, is drawn wherever it falls, and the line between a run's two kept points spans the run's
    whole range (its envelope)."""
    values = np.asarray(values, dtype=float)
    n = values.size
    if n <= limit:
        return np.arange(n)
    k = -(-2 * n // limit)
    runs = np.full(-(-n // k) * k, np.nan)  # (the last run padded with NaN)
    runs[:n] = np.where(np.isfinite(values), values, np.nan)
    runs = runs.reshape(-1, k)
    finite = ~np.all(np.isnan(runs), axis=1)
    runs[~finite] = 0.0  # (a run without a finite value: nanargmin would raise; none of it is kept)
    base = np.arange(runs.shape[0]) * k
    kept = [(base + np.nanargmin(runs, axis=1))[finite], (base + np.nanargmax(runs, axis=1))[finite]]
    return np.unique(np.concatenate(kept))


def ecdf_steps(values, limit: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The corners ``(x, F)`` of the empirical CDF of the finite, positive ``values``, drawn as
    post steps, at most ``limit + 2`` of them (``limit >= 1``): the order statistics ``x_(r)`` of
    the ranks ``r = 1, k, 2k, ..., n`` (``k = ceil(n / limit)``; the smallest and the largest
    value always among them) with ``F = r / n``.

    Between two kept ranks the true ``F(x) = #{values <= x} / n`` rises by less than ``k / n``,
    so the drawn curve is below the true one by less than ``k / n < 1 / limit + 1 / n`` and never
    above it: at ``limit = 2000`` less than 0.05 % of the steps plus one, under a pixel of the
    figure's axis, whatever the run's length (a 20 001-step run: 1820 corners, not 20 001)."""
    values = np.sort(np.asarray(values, dtype=float))
    values = values[np.isfinite(values) & (values > 0)]
    n = values.size
    if n == 0:
        return values, values
    k = -(-n // limit)
    ranks = np.unique(np.concatenate(([1], np.arange(k, n + 1, k), [n])))
    return values[ranks - 1], ranks / n


def runtime_ecdf_figure(
    times: dict[str, np.ndarray], target: Path, title: str, deadline_us: float | None = None
) -> None:
    """Empirical CDF of per-step solve times (microseconds, log axis), one line per solver
    (:func:`ecdf_steps`: at most ``MAX_POINTS + 2`` corners a line); with ``deadline_us``, the
    real-time deadline as a vertical line."""
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    if deadline_us is not None:
        ax.axvline(deadline_us, color="black", ls="--", lw=1, label=f"deadline {deadline_us:g} µs")
    for (label, values), colour in zip(sorted(times.items()), _colours(len(times))):
        x, fraction = ecdf_steps(values)
        if not x.size:
            continue
        ax.step(x, fraction, where="post", label=label, color=colour, lw=1.2)
    _fraction_axes(ax, "solve time per step (µs)", "fraction of steps", title)
    save_figure(fig, target)


def _fraction_axes(ax, xlabel: str, ylabel: str, title: str) -> None:
    """A log x axis against a fraction in [0, 1], as ECDFs and performance profiles use."""
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower right")


def accuracy_runtime_figure(points: list[tuple[str, float, float]], target: Path, title: str) -> None:
    """Median solve time (µs) against median relative primal error, one point per solver."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for (label, time_us, error), colour in zip(points, _colours(len(points))):
        if not (np.isfinite(time_us) and np.isfinite(error)):
            continue
        ax.scatter(time_us, max(error, 1e-17), color=colour, s=36, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("median solve time per step (µs)")
    ax.set_ylabel("median relative primal error ||x - x*|| / max(1, ||x*||)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="best")
    save_figure(fig, target)


def performance_profile_figure(profile: dict[str, tuple[np.ndarray, np.ndarray]], target: Path, title: str) -> None:
    """Dolan-More performance profiles: fraction of problems solved within a factor tau of the
    best solver, against tau (log axis)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for (label, (taus, rho)), colour in zip(sorted(profile.items()), _colours(len(profile))):
        ax.step(taus, rho, where="post", label=label, color=colour, lw=1.3)
    _fraction_axes(
        ax, "performance ratio tau (time / best time on the problem)", "fraction of problems within tau", title
    )
    save_figure(fig, target)


def robustness_figure(frame, metric: str, ylabel: str, target: Path, title: str) -> None:
    """Robustness curves: ``metric`` against noise amplitude, one line per solver, one panel per
    noise model and channel."""
    groups = list(frame.groupby(["model", "channel"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.2), squeeze=False)
    everyone = sorted(frame["solver"].unique())
    colour_of = dict(zip(everyone, _colours(len(everyone))))  # one colour per solver in every panel
    for ax, ((model, channel), sub) in zip(axes[0], groups):
        for solver in sorted(sub["solver"].unique()):
            colour = colour_of[solver]
            line = sub[sub["solver"] == solver].sort_values("amplitude")
            ax.plot(
                line["amplitude"],
                np.maximum(line[metric].to_numpy(dtype=float), 1e-16),
                "o-",
                color=colour,
                label=solver,
                lw=1.2,
                ms=4,
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{model} noise amplitude")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{model} noise, {channel} channel", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    save_figure(fig, target)
