"""Paths: the paper's formulas, and analytic derivatives that match the positions."""

import math

import numpy as np
import pytest

from qpbench.core.paths import FixedPoint, SineTerm, SumOfSines, circle, path_from_spec, pentagram


def paper_pentagram(t):
    """Sec. V-B, as printed (docs/scheme.md, "The paper's tasks")."""
    return np.array(
        [
            3 * math.cos(math.pi * t / 5) / 20 + 3 * math.cos(3 * math.pi * t / 10) / 50 + 1 / 2,
            3 * math.sin(3 * math.pi * t / 10) / 50 - 3 * math.sin(math.pi * t / 5) / 20 - 1 / 5,
            1 / 2,
        ]
    )


def paper_circle(t):
    """Sec. V-C: [sin(pi t/5)/10 + 1/10; cos(pi t/5)/10 - 1/10; 2/25]."""
    return np.array([math.sin(math.pi * t / 5) / 10 + 1 / 10, math.cos(math.pi * t / 5) / 10 - 1 / 10, 2 / 25])


@pytest.mark.parametrize("t", np.linspace(0, 20, 41))
def test_pentagram_and_circle_match_the_paper(t):
    np.testing.assert_allclose(pentagram().position(t), paper_pentagram(t), atol=1e-15)
    np.testing.assert_allclose(circle((0.1, -0.1, 0.08), 0.1, math.pi / 5).position(t), paper_circle(t), atol=1e-15)


def test_pentagram_is_closed_over_its_period():
    np.testing.assert_allclose(pentagram().position(20.0), pentagram().position(0.0), atol=1e-14)


PATHS = [
    pentagram(),
    circle((0.1, -0.1, 0.08), 0.1, math.pi / 5, 0.3),
    SumOfSines((0.2, 0.1, 0.3), (SineTerm((0.05, -0.02, 0.01), 1.7, 0.4), SineTerm((0.0, 0.03, -0.02), 3.1, -1.0))),
]


@pytest.mark.parametrize("path", PATHS, ids=["pentagram", "circle", "sum-of-sines"])
def test_analytic_derivatives_match_central_differences(path):
    # Central differences have error h^2/6 |r'''|; with h = 1e-4 and |r'''| < 1 m/s^3 that is below
    # 1e-8, far under the 1e-6 tolerance, while a wrong factor or sign would be of order 1e-2.
    h = 1e-4
    for t in np.linspace(0.0, 20.0, 17):
        r, rd, rdd = path.evaluate(t)
        fd_v = (path.position(t + h) - path.position(t - h)) / (2 * h)
        fd_a = (path.evaluate(t + h)[1] - path.evaluate(t - h)[1]) / (2 * h)
        np.testing.assert_allclose(rd, fd_v, atol=1e-6)
        np.testing.assert_allclose(rdd, fd_a, atol=1e-6)


def test_fixed_point_has_zero_derivatives():
    r, rd, rdd = FixedPoint((0.1, 0.2, 0.3)).evaluate(3.0)
    assert r.tolist() == [0.1, 0.2, 0.3] and not rd.any() and not rdd.any()


def test_path_from_spec_round_trips():
    for path in PATHS:
        rebuilt = path_from_spec(path.spec())
        for t in (0.0, 1.3, 7.7):
            np.testing.assert_allclose(rebuilt.position(t), path.position(t), atol=1e-15)
