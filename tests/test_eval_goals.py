"""Goal images: the spacing rule on a hand-made path, the cache round trip, and the privileged
reference-line follower driving the park route to its final goal (the traversal that records them)."""

import numpy as np
import pytest

from feelwm_jax.eval.goals import ARRIVAL_M, GoalSet, load_or_record_goals, select_goal_frames
from feelwm_jax.sim.routes import load_route


def test_goal_frames_evenly_spaced_no_further_apart_than_the_spacing():
    xy = np.stack([np.linspace(0, 11, 111), np.zeros(111)], 1)  # 0.1 m per frame
    # 10 m at most 3 m apart: four gaps of 2.5 m (not 3, 3, 3 and a remainder of 1).
    np.testing.assert_array_equal(select_goal_frames(xy[:101], 3.0), [25, 50, 75, 100])
    # Exactly divisible: 9 m -> 3, 6 and the end; shorter than the spacing -> the end alone.
    np.testing.assert_array_equal(select_goal_frames(xy[:91], 3.0), [30, 60, 90])
    np.testing.assert_array_equal(select_goal_frames(xy[:21], 3.0), [20])
    # The old rule's long last gap (21.5 m at 5 m: 5, 5, 5, 6.5) is gone: every gap <= the spacing.
    long = np.stack([np.linspace(0, 21.5, 216), np.zeros(216)], 1)
    gaps = np.diff(np.concatenate([[0.0], long[select_goal_frames(long, 5.0), 0]]))
    assert len(gaps) == 5 and gaps.max() <= 5.0 and gaps.max() - gaps.min() < 0.15
    with pytest.raises(ValueError):
        select_goal_frames(xy, 0.0)


@pytest.fixture(scope="module")
def park_goals(tmp_path_factory):
    cache = tmp_path_factory.mktemp("goals")
    return cache, load_or_record_goals(cache, ["park"], spacing_m=3.0, speed=1.0, log=lambda m: None)["park"]


def test_reference_follower_completes_the_park_route(park_goals):
    _, g = park_goals
    route = load_route("park")
    # The last goal image is the view at the final goal, not one up to the success radius short of it.
    assert np.linalg.norm(g.traversal_xy[-1] - np.asarray(route.goals[-1])) < ARRIVAL_M
    np.testing.assert_array_equal(g.xy[-1], g.traversal_xy[-1])
    # It stays near the safe reference line all the way.
    ref = np.asarray(route.reference)
    seg = np.linspace(0, 1, 200)[:, None]
    dense = np.concatenate([a + seg * (b - a) for a, b in zip(ref[:-1], ref[1:], strict=True)])
    dev = np.min(np.linalg.norm(g.traversal_xy[:, None] - dense[None], axis=-1), axis=1)
    assert dev.max() < 1.0
    assert g.traversal_s < route.time_limit_s


def test_goal_frames_are_spaced_views_along_the_route(park_goals):
    cache, g = park_goals
    n = len(g.xy)
    assert n >= int(load_route("park").length // 3.0)
    gaps = np.diff(np.concatenate([[0.0], g.arc_m]))  # equal gaps of at most the spacing, the last included
    assert gaps.max() <= 3.0 + 0.1 and gaps.max() - gaps.min() < 0.2 and gaps.min() > 2.0
    assert g.rgb.shape == (n, 64, 64, 3) and g.rgb.dtype == np.uint8 and g.rgb.std() > 5
    assert np.all((g.depth > 0) & (g.depth <= 30.0))
    # Distinct views: consecutive goal frames differ.
    assert all(np.abs(g.rgb[i].astype(int) - g.rgb[i + 1]).mean() > 2 for i in range(n - 1))
    again = GoalSet.load(cache / "goals_park_3m.npz")
    np.testing.assert_array_equal(again.rgb, g.rgb)
    np.testing.assert_array_equal(again.xy, g.xy)
