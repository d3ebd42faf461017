"""The paper's figures redrawn (:mod:`qpbench.report.figures`): every 3-D panel has equal axes."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from qpbench.backends import create_backend
from qpbench.engine.simulate import rollout
from qpbench.report.figures import equal_axes_3d, point_to_point_figure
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
