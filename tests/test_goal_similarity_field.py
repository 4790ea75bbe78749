"""experiments/goal_similarity_field.py: the host-side geometry (no rendering): the grid in the goal's frame and
the per-row basin summary."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import goal_similarity_field as gf


def test_the_grid_lies_in_the_goals_frame():
    p = gf.field_poses(np.array([1.0, 2.0]), np.pi / 2, [-2.0, 0.0], [-1.0, 0.0, 1.0], [0.0, 30.0])
    assert p.shape == (2, 3, 2, 3)
    np.testing.assert_allclose(p[1, 1, 0], [1.0, 2.0, np.pi / 2], atol=1e-12)  # the goal itself
    np.testing.assert_allclose(p[0, 1, 0, :2], [1.0, 0.0], atol=1e-12)  # 2 m behind a goal facing +y
    np.testing.assert_allclose(p[1, 2, 0, :2], [0.0, 2.0], atol=1e-12)  # 1 m to its left is -x
    np.testing.assert_allclose(p[1, 1, 1, 2], np.pi / 2 + np.radians(30.0))


def test_a_basin_peaks_on_the_line_and_falls_on_both_sides():
    lateral = [-2.0, -1.0, 0.0, 1.0, 2.0]
    best = np.array([[-3.0, -2.0, -1.0, -2.0, -3.0],  # a basin
                     [-0.5, -0.7, -0.6, -0.9, -0.8]])  # a plateau that peaks off the line
    rows = gf.basin_summary(best, [-2.0, 0.0], lateral)
    assert rows["-2m"] == {"peak_lateral_m": 0.0, "monotone": True}
    assert rows["+0m"] == {"peak_lateral_m": -2.0, "monotone": False}
