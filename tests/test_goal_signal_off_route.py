"""experiments/goal_signal_off_route.py: the host-side geometry (no rendering): sampled states, swept headings,
distance to the goal line and the per-bin summary."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import goal_signal_off_route as gs


def _traces():
    poses = np.zeros((2, 10, 6), np.float32)
    poses[0, :, 0] = np.arange(10)  # world 0 drives along x, yaw 0.3
    poses[0, :, 5] = 0.3
    poses[1, :, 1] = np.arange(10)
    return {"method": np.array(["C5 (full) lambda=1", "Reference follower"]), "episode": np.array([0, 0]),
            "length": np.array([7, 10]), "poses": poses, "goal_index": np.tile(np.arange(10) // 5, (2, 1)),
            "dt": np.float32(0.1)}


def test_states_are_sampled_from_the_named_method_within_each_episode():
    poses, goals, eps = gs.sample_states(_traces(), "C5", every_s=0.2)
    np.testing.assert_allclose(poses[:, 0], [0, 2, 4, 6])  # every 2nd step, only the 7 live ones
    np.testing.assert_allclose(poses[:, 2], 0.3)  # yaw is the trace's 6th channel
    np.testing.assert_array_equal(goals, [0, 0, 0, 1])
    assert set(eps.tolist()) == {0}
    with pytest.raises(SystemExit, match="no method containing"):
        gs.sample_states(_traces(), "oracle", 0.2)


def test_headings_are_swept_around_the_direction_to_the_goal():
    swept, to_goal = gs.sweep_poses(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 2.0]]), np.array([-90.0, 0.0]))
    np.testing.assert_allclose(to_goal, [np.pi / 2])
    np.testing.assert_allclose(swept[0, :, 2], [0.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(swept[0, :, :2], 0.0)


def test_line_distance_and_bins():
    goals = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    off = gs.line_distance(np.array([[5.0, 2.0], [12.0, 5.0], [-3.0, 4.0]]), goals)
    np.testing.assert_allclose(off, [2.0, 2.0, 5.0])
    errors, index, offs = np.array([10.0, -20.0, 40.0]), np.array([0, 1, 1]), np.array([0.2, 1.0, 4.0])
    out = gs.summarize(errors, index, offs)
    assert out["all"]["n"] == 3 and out["all"]["signed_error_deg"] == pytest.approx(10.0)
    assert out["all"]["within_15deg"] == pytest.approx(1 / 3, abs=1e-3)
    assert out["1"]["abs_error_deg"] == pytest.approx(30.0)
    assert set(out["1"]["by_off_line_m"]) == {"0.5-1.5", "3-inf"}
    assert out["1"]["by_off_line_m"]["3-inf"]["signed_error_deg"] == pytest.approx(40.0)
