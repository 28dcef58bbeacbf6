"""Reference trajectories: velocity and acceleration are the derivatives of the value."""

from __future__ import annotations

import numpy as np
import pytest

from taskprio.errors import TaskprioError
from taskprio.trajectories import Circle, Constant, FigureEight, Linear, Waypoints, cosine_blend

TRAJECTORIES = {
    "constant": Constant([0.1, 0.2, 0.3]),
    "linear": Linear([0, 0, 0], [1.0, -0.5, 0.2], 2.0, t0=0.5),
    "circle": Circle([0.3, 0.0, 0.5], 0.1, 3.0, normal=(0, 1, 1)),
    "figure_eight": FigureEight([0.3, 0.0, 0.5], 0.15, 4.0),
    "waypoints": Waypoints([[0, 0], [1, 0], [1, 1]], [0.0, 1.0, 3.0]),
}
H = 1e-5


@pytest.mark.parametrize("name", list(TRAJECTORIES))
@pytest.mark.parametrize("t", [0.3, 1.2, 2.7])
def test_derivatives_match_central_differences(name, t):
    traj = TRAJECTORIES[name]
    _, v, a = traj(t)
    xp, vp, _ = traj(t + H)
    xm, vm, _ = traj(t - H)
    np.testing.assert_allclose(v, (xp - xm) / (2 * H), atol=1e-8)
    np.testing.assert_allclose(a, (vp - vm) / (2 * H), atol=1e-6)


def test_shapes_pass_through_their_points():
    circle = Circle([0.0, 0.0, 0.0], 2.0, 1.0, normal=(0, 0, 1))
    radii = [np.linalg.norm(circle(t)[0]) for t in np.linspace(0, 1, 7)]
    np.testing.assert_allclose(radii, 2.0)
    eight = FigureEight([1.0, 2.0, 3.0], 0.5, 2.0)
    np.testing.assert_allclose(eight(0.0)[0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(eight(1.0)[0], [1.0, 2.0, 3.0], atol=1e-12)
    way = Waypoints([[0, 0], [1, 0], [1, 1]], [0.0, 1.0, 3.0])
    np.testing.assert_allclose(way(1.0)[0], [1, 0])
    np.testing.assert_allclose(way(5.0)[0], [1, 1])
    np.testing.assert_allclose(way(5.0)[1], [0, 0])
    assert cosine_blend(0.5, 1.0)[0] == pytest.approx(0.5)


def test_bad_trajectories():
    with pytest.raises(TaskprioError, match="times must be strictly increasing"):
        Waypoints([[0], [1]], [1.0, 1.0])
    with pytest.raises(TaskprioError, match="radius must be finite and > 0"):
        Circle([0, 0, 0], -1.0, 1.0)
    with pytest.raises(TaskprioError, match="normal must be a nonzero 3-vector"):
        FigureEight([0, 0, 0], 1.0, 1.0, normal=(0, 0, 0))
    with pytest.raises(TaskprioError, match="end must have length 2"):
        Linear([0, 0], [1, 2, 3], 1.0)
