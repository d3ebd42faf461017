"""The paper's figures redrawn (:mod:`qpbench.report.figures`): every 3-D panel has equal axes;
the per-solver figures laid out by fixed margins draw every label and tick label whole; a
runtime ECDF is drawn from a bounded number of its corners, within a stated distance of the
whole curve; a long series by its envelope, every extreme kept."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from qpbench.backends import create_backend
from qpbench.engine.simulate import rollout
from qpbench.report.figures import (
    MAX_POINTS,
    ecdf_steps,
    envelope,
    equal_axes_3d,
    performance_figure,
    point_to_point_figure,
    runtime_ecdf_figure,
    tracking_figure,
)
from qpbench.spec.problem import load_problem


def _scales(ax) -> np.ndarray:
    """Data units per unit of box length along x, y and z (all equal: equal axes)."""
    spans = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
    return spans / np.array(ax.get_box_aspect())


def test_fig1_3d_panel_has_equal_axes(tmp_path, monkeypatch):
    """Fig. 1(a) from a real point-to-point run: one metre is as long along x, y and z once drawn
    (the paths span far less in z than in x and y, so matplotlib's default box would not)."""
    problem = load_problem("point-to-point", ["arms.count=2", "topology.pinned=[1]", "time.duration=0.2"])
    run = rollout(problem, create_backend("exact"))
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", figures.append)
    point_to_point_figure(run, tmp_path / "fig1.png")
    monkeypatch.setattr(plt, "close", close)
    assert (tmp_path / "fig1.png").is_file()
    (fig,) = figures
    panels = [ax for ax in fig.axes if ax.name == "3d"]
    assert len(panels) == 1
    fig.canvas.draw()
    scale = _scales(panels[0])
    np.testing.assert_allclose(scale, scale[0], rtol=1e-9)
    close(fig)


def test_equal_axes_needs_a_3d_axes():
    fig, ax = plt.subplots()
    with pytest.raises(TypeError, match="equal_axes_3d: needs a 3-D axes"):
        equal_axes_3d(ax)
    plt.close(fig)


def _axis_boxes(ax, renderer) -> list[tuple[str, object]]:
    """The extent (px) of what each axis of ``ax`` draws: its label, the tick labels in view and
    its offset text (matplotlib's ``Axis.get_tightbbox``), named ``x`` or ``y``."""
    boxes = []
    for name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
        assert axis.label.get_text() and len(axis.get_ticklocs()) >= 2  # (nothing drawn would pass vacuously)
        boxes.append((name, axis.get_tightbbox(renderer)))
    return boxes


def _inside(inner, outer, tol: float = 0.5) -> bool:
    return (
        inner.x0 >= outer.x0 - tol
        and inner.y0 >= outer.y0 - tol
        and inner.x1 <= outer.x1 + tol
        and inner.y1 <= outer.y1 + tol
    )


@pytest.mark.parametrize(
    ("name", "duration"), [("pentagram-limited", 0.05), ("three-axis-circle", 0.05), ("point-to-point", 0.05)]
)
def test_fixed_margin_figures_draw_every_label_whole(name, duration, tmp_path, monkeypatch):
    """Fig. 3 and Fig. 4 (fixed margins, PANEL_LAYOUT) from a short run of shipped problems, whose
    X-Y path spans a few millimetres around -0.2 m: once drawn at the saved 110 dpi, every axis
    label, tick label and offset text lies inside the figure (none clipped) and off every other
    panel's frame (none drawn over a neighbour), and each panel's title clears its offset text.
    Tolerance half a pixel (the extents' rounding)."""
    problem = load_problem(name, [f"time.duration={duration}"])
    run = rollout(problem, create_backend("exact-structured"))  # (the limited problem's hard rows)
    assert run.completed
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", figures.append)
    tracking_figure(run, tmp_path / "fig3.png")
    performance_figure(run, tmp_path / "fig4.png")
    monkeypatch.setattr(plt, "close", close)
    for fig in figures:
        fig.set_dpi(110)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            for axis, box in _axis_boxes(ax, renderer):
                assert _inside(box, fig.bbox), (ax.get_title(), axis, box.bounds, fig.bbox.bounds)
                for other in fig.axes:
                    if other is not ax:
                        assert not box.overlaps(other.bbox), (ax.get_title(), axis, other.get_title())
            offset = ax.yaxis.get_offset_text()
            if offset.get_text():
                assert not offset.get_window_extent(renderer).overlaps(ax.title.get_window_extent(renderer))
        close(fig)


def _drawn_fraction(x: np.ndarray, fraction: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The height at ``at`` of the post-step curve through the corners ``(x, fraction)`` (0 left of
    the first corner)."""
    i = np.searchsorted(x, at, side="right") - 1
    return np.where(i >= 0, fraction[np.maximum(i, 0)], 0.0)


@pytest.mark.parametrize("n", [1, 7, 2000, 2001, 20001])
def test_an_ecdf_is_drawn_from_at_most_max_points_corners_within_k_over_n(n):
    """Solve times with ties, NaN, inf and zeros among them (a seeded draw): the curve keeps the
    smallest and the largest finite positive time, has at most MAX_POINTS + 2 corners, and at
    every time lies below the whole ECDF by less than k / n (k = ceil(n / MAX_POINTS)), never
    above it; a series of at most MAX_POINTS is drawn whole."""
    rng = np.random.default_rng(n)
    times = np.round(rng.lognormal(3.0, 0.8, n), 1)  # (rounded: ties)
    messy = np.concatenate([times, [np.nan, np.inf, 0.0, -1.0]])
    x, fraction = ecdf_steps(rng.permutation(messy))
    assert x.size <= MAX_POINTS + 2
    assert x[0] == times.min() and x[-1] == times.max() and fraction[-1] == 1.0
    assert np.all(np.diff(x) >= 0) and np.all(np.diff(fraction) > 0)
    probes = np.unique(np.concatenate([times, times * (1 + 1e-9), [times.min() / 2, times.max() * 2]]))
    whole = np.searchsorted(np.sort(times), probes, side="right") / n
    gap = whole - _drawn_fraction(x, fraction, probes)
    k = -(-n // MAX_POINTS)
    assert gap.min() >= 0.0 and gap.max() < k / n
    if n <= MAX_POINTS:  # every corner kept: the whole ECDF
        assert gap.max() == 0.0


def test_the_runtime_ecdf_figure_draws_each_solver_from_at_most_max_points_corners(tmp_path, monkeypatch):
    """A 20 001-step run's solve times: each line of the figure holds at most 2 (MAX_POINTS + 2)
    vertices (a post step doubles them), not 40 002; a solver without a finite time draws none."""
    rng = np.random.default_rng(0)
    times = {"a": rng.lognormal(3.0, 0.5, 20001), "b": rng.lognormal(4.0, 0.5, 20001), "none": np.full(5, np.nan)}
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", figures.append)
    runtime_ecdf_figure(times, tmp_path / "ecdf.png", "per-step solve time")
    monkeypatch.setattr(plt, "close", close)
    assert (tmp_path / "ecdf.png").is_file()
    (fig,) = figures
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    assert set(lines) == {"a", "b"}
    for label, line in lines.items():
        assert line.get_xdata().max() == times[label].max()
        assert len(line.get_path().vertices) <= 2 * (MAX_POINTS + 2)
    close(fig)


@pytest.mark.parametrize("n", [5, 2000, 2001, 20001])
def test_an_envelope_keeps_every_runs_extremes_within_max_points(n):
    """A seeded series with a one-step spike and a one-step dip at random steps, NaN and inf
    among its values: at most MAX_POINTS indices, increasing; the spike and the dip among them;
    over each run of k = ceil(2 n / MAX_POINTS) steps the kept points reach the run's finite
    minimum and maximum; no NaN or inf kept; a series of at most MAX_POINTS kept whole."""
    rng = np.random.default_rng(n)
    values = rng.integers(0, 4, n).astype(float)
    spike, dip, bad = rng.choice(n, 3, replace=False)
    values[spike], values[dip] = 50.0, -50.0
    if n > MAX_POINTS:
        values[bad] = np.nan if n % 2 else np.inf
    kept = envelope(values)
    if n <= MAX_POINTS:
        np.testing.assert_array_equal(kept, np.arange(n))
        return
    assert kept.size <= MAX_POINTS and np.all(np.diff(kept) > 0)
    assert {spike, dip} <= set(kept.tolist()) and bad not in kept
    k = -(-2 * n // MAX_POINTS)
    for start in range(0, n, k):
        run = values[start : start + k]
        finite = run[np.isfinite(run)]
        mine = values[kept[(kept >= start) & (kept < start + k)]]
        assert mine.min() == finite.min() and mine.max() == finite.max()


def test_an_envelope_of_no_finite_value_draws_nothing():
    """A long series without a finite value keeps no index (nothing to draw, no error)."""
    assert envelope(np.full(5000, np.nan)).size == 0
