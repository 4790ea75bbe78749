"""experiments/goal_passes.py: closest approach to each goal and the side of the path it was passed on."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import goal_passes as gp

# A path east along y = 0 then north-east; goals on it at x = 2, 4 and the corner-after point (6, 2).
PATH = np.array([[0.0, 0.0], [4.0, 0.0], [6.0, 2.0]])
GOALS = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 2.0]])


def test_offset_is_positive_left_of_the_path_direction_and_exact_in_distance():
    off = gp.signed_offset(PATH, np.array([[1.0, 0.5], [3.0, -0.25], [5.0, 1.0 + 2**0.5]]))
    np.testing.assert_allclose(off, [0.5, -0.25, 1.0], atol=1e-9)  # the last: 1 m left of the 45 deg leg


def test_an_episode_north_of_the_path_passes_every_goal_on_its_left():
    xs = np.linspace(0.0, 6.0, 61)
    xy = np.stack([xs, np.where(xs < 4, 1.2, 1.2 + (xs - 4))], -1)  # 1.2 m north, then parallel to the leg
    closest, offset = gp.goal_passes(xy, GOALS, PATH)
    leg = 1.2 / 2**0.5  # beside the 45 deg leg the 1.2 m northward shift is 0.85 m across it
    np.testing.assert_allclose(closest, [1.2, 1.2, leg], atol=1e-6)
    np.testing.assert_allclose(offset, [1.2, leg, leg], atol=1e-6)  # at the corner the leg is nearer
    _, south = gp.goal_passes(xy * [1, -1], GOALS * [1, -1], PATH * [1, -1])
    assert np.all(south < 0)  # mirrored: the path turns right and the episode is right of it
    with pytest.raises(ValueError, match="no steps"):
        gp.goal_passes(np.zeros((0, 2)), GOALS, PATH)


def test_summary_counts_successes_and_left_misses_per_method(tmp_path):
    poses = np.zeros((3, 40, 6), np.float32)
    t = np.linspace(0.0, 1.0, 40)
    for i, (dy, end) in enumerate([(0.0, (6.0, 2.0)), (1.3, (5.0, 3.3)), (-1.5, (6.8, 0.6))]):
        poses[i, :, 0] = t * end[0]
        poses[i, :, 1] = dy + t * (end[1] - dy)
    traces = {"method": np.array(["A", "A", "B"]), "episode": np.array([0, 1, 0]),
              "length": np.array([40, 40, 40]), "poses": poses, "goal_index": np.zeros((3, 40), np.int32),
              "dt": np.float32(0.1)}
    goals = {"xy": GOALS, "traversal_xy": PATH}
    out = gp.summarize(traces, goals, radius=1.0)
    assert out["A"]["within_radius"] == 1 and out["A"]["misses_left"] == 1
    assert out["B"]["within_radius"] == 0 and out["B"]["misses_left"] == 0 and out["B"]["left_of_last"] == 0
    np.savez(tmp_path / "traces.npz", **traces)
    np.savez(tmp_path / "goals.npz", **goals)
    assert gp.main(["--traces", str(tmp_path / "traces.npz"), "--goals", str(tmp_path / "goals.npz"),
                    "--out", str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["methods"]["A"]["within_radius"] == 1


def test_approach_profile_bins_the_heading_error_by_the_distance_to_the_goal_followed():
    path = np.array([[0.0, 0.0], [20.0, 0.0]])
    goals = np.array([[5.0, 0.0], [10.0, 0.0]])
    x = np.arange(0.0, 9.75, 0.25)  # 39 steps along the path, following goal 0 before x = 5, then goal 1
    poses = np.zeros((2, 50, 6))
    poses[:, :39, 0] = x
    poses[0, :39, 5] = 0.2  # episode 0 heads 0.2 rad left of every bearing (each goal is straight ahead)
    poses[1, :39, 1] = -0.5  # episode 1 drives 0.5 m right of the path, heading along it: right of the bearing
    poses[:, 39:, 5] = 3.0  # steps past the episodes' ends must not count
    goal_index = np.where(poses[..., 0] < 5.0, 0, 1)
    one = gp.approach_profile(poses[:1], goal_index[:1], [39], goals, path, bin_m=1.0, max_m=6.0)
    assert sum(b["steps"] for b in one["bins"]) == 39  # every step is within 5 m of the goal it follows
    for b in one["bins"]:
        assert b["heading_minus_bearing_rad"] == pytest.approx(0.2) and b["offset_m"] == pytest.approx(0.0)
        assert b["heading_minus_path_rad"] == pytest.approx(0.2)
    beside = gp.approach_profile(poses[1:], goal_index[1:], [39], goals, path, bin_m=1.0, max_m=6.0)["bins"]
    err = [b["heading_minus_bearing_rad"] for b in beside]
    assert all(e < 0 for e in err) and err == sorted(err)  # the goals are to its left, the nearer the wider
    by_bin = {b["from_m"]: b["heading_minus_bearing_rad"] for b in beside}
    assert -np.arctan2(0.5, 4.0) < by_bin[4.0] < -np.arctan2(0.5, 5.0)  # 0.5 m aside, 4-5 m out
    assert all(b["offset_m"] == pytest.approx(-0.5) and b["heading_minus_path_rad"] == 0.0 for b in beside)
    per_goal = gp.approach_profile(poses[1:], goal_index[1:], [39], goals, path)["per_goal"]
    assert [(g["goal"], g["steps"]) for g in per_goal] == [(0, 20), (1, 19)]  # x < 5 follows goal 0
    assert all(g["offset_m"] == pytest.approx(-0.5) for g in per_goal)
    past = poses.copy()
    past[0, 39:45, 0] = 9.75 + 0.25 * np.arange(1, 7)  # drives on past the last goal: those steps are left out
    after = gp.approach_profile(past[:1], goal_index[:1], [45], goals, path, bin_m=1.0, max_m=6.0)
    assert sum(b["steps"] for b in after["bins"]) == 40  # the 39 before and x = 10 (the closest) itself


def test_time_per_goal_counts_only_live_steps_and_flags_long_follows():
    goal_index = np.zeros((3, 300), np.int32)
    goal_index[0, 100:] = 1  # 10 s on goal 0, then 20 s on goal 1
    goal_index[1, 50:] = 1  # 5 s on goal 0, then 5 s on goal 1 before its end at step 100
    goal_index[1, 100:] = 2  # past its end: must not count
    goal_index[2, :] = 2  # 30 s on goal 2
    rows = gp.time_per_goal(goal_index, [300, 100, 300], dt=0.1, n_goals=3)
    assert [r["mean_s"] for r in rows] == pytest.approx([5.0, 25 / 3, 10.0], abs=0.01)  # rounded to 0.01 s
    assert [r["median_s"] for r in rows] == pytest.approx([5.0, 5.0, 0.0])
    assert [r["episodes_over_15_s"] for r in rows] == [0, 1, 1]
