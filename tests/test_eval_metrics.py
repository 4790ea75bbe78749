"""Closed-loop metrics on hand-made trajectories with known values, the intervals, and the goal-advance rule."""

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax.eval.metrics import advance_goal, aggregate, episode_metrics, t_interval, wilson_interval
from feelwm_jax.schema import FAILURES

DT = 0.1
# A straight 20 m reference along +x, goals at 10 m and 20 m.
ROUTE = SimpleNamespace(reference=((0.0, 0.0), (20.0, 0.0)), goals=((10.0, 0.0), (20.0, 0.0)), time_limit_s=30.0)


def drive(x_end, speed=1.0, y=0.0):
    """Poses [T, 6] driving along +x at ``speed`` from 0 to ``x_end``, then one pose there."""
    n = int(round(x_end / (speed * DT)))
    x = np.linspace(0.0, x_end, n + 1)
    p = np.zeros((n + 1, 6))
    p[:, 0], p[:, 1] = x, y
    return p


def flat_acc(T):
    return np.full(10 * T, 9.81)


def test_straight_drive_reaches_goal():
    poses = drive(20.0)
    m = episode_metrics(poses, flat_acc(len(poses)), ROUTE)
    assert m["success"] is True
    assert m["progress"] == pytest.approx(100.0)
    # first pose strictly within 1 m of (20, 0) is x = 19.1 m, at t = 19.1 s
    assert m["time_to_goal"] == pytest.approx(19.1)
    assert m["duration"] == pytest.approx(20.0)
    assert not m["failure"] and not any(m[f] for f in FAILURES)
    assert m["yaw_vibration"] == 0.0 and m["roughness"] == pytest.approx(0.0, abs=1e-12)


def test_overshoot_is_capped_and_offset_is_projected():
    # driving 2 m to the side of the line, past its end: projection still reaches the end, capped at 100
    poses = drive(25.0, y=2.0)
    m = episode_metrics(poses, flat_acc(len(poses)), ROUTE)
    assert m["progress"] == pytest.approx(100.0)
    assert m["success"] is False  # never within 1 m of the final goal


def test_progress_only_counts_poses_near_the_route():
    # Driving 2 m off the line counts; wandering 5 m off past the end does not reach the end.
    wander = drive(25.0, y=5.0)
    poses = np.concatenate([drive(8.0), wander])
    assert episode_metrics(poses, flat_acc(len(poses)), ROUTE)["progress"] == pytest.approx(40.0)
    far = drive(25.0, y=5.0)
    assert episode_metrics(far, flat_acc(len(far)), ROUTE)["progress"] == 0.0
    assert episode_metrics(far, flat_acc(len(far)), ROUTE, corridor_m=6.0)["progress"] == pytest.approx(100.0)


def test_closest_to_goal_and_cross_track_say_by_how_much_a_miss_missed():
    # 2 m beside the line all the way: closest approach 2 m, mean offset 2 m
    poses = drive(20.0, y=2.0)
    m = episode_metrics(poses, flat_acc(len(poses)), ROUTE)
    assert m["closest_to_goal"] == pytest.approx(2.0) and m["cross_track"] == pytest.approx(2.0)
    # on the line: 0 m off; the arrival pose is 0.9 m short of the goal (first pose strictly inside 1 m)
    m = episode_metrics(drive(20.0), flat_acc(201), ROUTE)
    assert m["closest_to_goal"] == pytest.approx(0.0, abs=1e-9) and m["cross_track"] == pytest.approx(0.0)
    # poses after a rollover do not count: it rolled at 12 s (x = 12 m), 8 m before the goal
    m = episode_metrics(drive(20.0), flat_acc(201), ROUTE, failures={"rollover": 12.0})
    assert m["closest_to_goal"] == pytest.approx(8.1) and m["success"] is False
    # and success is exactly "closest < radius" under the same rules
    for y in (0.5, 0.99, 1.0, 1.5):
        m = episode_metrics(drive(25.0, y=y), flat_acc(251), ROUTE)
        assert m["success"] == (m["closest_to_goal"] < 1.0)


def test_progress_on_a_bent_reference():
    # L-shaped reference 10 m + 10 m; stopping at the corner is 50 %, 5 m up the second leg 75 %
    route = SimpleNamespace(reference=((0, 0), (10, 0), (10, 10)), goals=((10, 10),), time_limit_s=100.0)
    leg2 = np.zeros((51, 6))
    leg2[:, 0], leg2[:, 1] = 10.0, np.linspace(0, 5, 51)
    poses = np.concatenate([drive(10.0), leg2])
    assert episode_metrics(poses, flat_acc(len(poses)), route)["progress"] == pytest.approx(75.0)
    assert episode_metrics(drive(10.0), flat_acc(101), route)["progress"] == pytest.approx(50.0)


def test_stopping_halfway():
    poses = drive(10.0)
    m = episode_metrics(poses, flat_acc(len(poses)), ROUTE)
    assert m["progress"] == pytest.approx(50.0, abs=1.0)
    assert m["success"] is False and m["time_to_goal"] is None


def test_furthest_progress_counts_after_backing_up():
    back = drive(15.0)[::-1][: 51]  # from 15 m back to 10 m
    poses = np.concatenate([drive(15.0), back])
    assert episode_metrics(poses, flat_acc(len(poses)), ROUTE)["progress"] == pytest.approx(75.0)


def test_failure_before_arriving_is_no_success():
    poses = drive(20.0)
    acc = flat_acc(len(poses))
    m = episode_metrics(poses, acc, ROUTE, failures={"rollover": 12.0, "stall": None})
    assert m["success"] is False and m["rollover"] and m["failure"] and not m["stall"]
    m = episode_metrics(poses, acc, ROUTE, failures=[("collision", 19.0)])
    assert m["success"] is False and m["collision"]
    # repeated events of one kind: the earliest counts, whatever the order
    m = episode_metrics(poses, acc, ROUTE, failures=[("collision", 12.0), ("collision", 25.0)])
    assert m["success"] is False and m["collision"]
    # a failure after arrival does not undo the success (the episode ended on arrival)
    m = episode_metrics(poses, acc, ROUTE, failures=[("diverged", 19.5)])
    assert m["success"] is True and m["diverged"]
    # the env's "-1 = did not happen" convention
    assert episode_metrics(poses, acc, ROUTE, failures={"rollover": -1.0})["success"] is True
    with pytest.raises(ValueError, match="unknown failure kind"):
        episode_metrics(poses, acc, ROUTE, failures={"flip": 1.0})
    # The legged robot's kinds: a fall counts there, and is unknown to the wheeled robot.
    from feelwm_jax.schema import ANYMAL

    m = episode_metrics(poses, acc, ROUTE, failures={"fall": 12.0}, failure_kinds=ANYMAL.failures)
    assert m["fall"] and m["failure"] and not m["rollover"] and m["success"] is False
    with pytest.raises(ValueError, match="unknown failure kind"):
        episode_metrics(poses, acc, ROUTE, failures={"fall": 12.0})
    agg = aggregate([m, episode_metrics(poses, acc, ROUTE, failure_kinds=ANYMAL.failures)])
    assert agg["fall"]["mean"] == 0.5 and agg["failure"]["mean"] == 0.5


def test_time_limit():
    slow = drive(20.0, speed=0.5)  # arrives within 1 m at t = 38.2 s, past the 30 s limit
    m = episode_metrics(slow, flat_acc(len(slow)), ROUTE)
    assert m["success"] is False and m["progress"] == pytest.approx(100.0)
    tight = SimpleNamespace(**{**vars(ROUTE), "time_limit_s": 19.0})
    assert episode_metrics(drive(20.0), flat_acc(201), tight)["success"] is False
    loose = SimpleNamespace(**{**vars(ROUTE), "time_limit_s": 19.1})
    assert episode_metrics(drive(20.0), flat_acc(201), loose)["success"] is True


def test_yaw_vibration_of_a_sinusoid():
    # yaw = A sin(w t), 5 whole periods of 2 s sampled at 10 Hz (the peaks are samples): the finite-difference
    # total variation is exactly 4 A per period, so mean |dyaw/dt| = 2 A w / pi exactly.
    A, w = 0.3, math.pi
    t = np.arange(101) * DT
    poses = np.zeros((101, 6))
    poses[:, 5] = A * np.sin(w * t)
    m = episode_metrics(poses, flat_acc(101), ROUTE)
    assert m["yaw_vibration"] == pytest.approx(2 * A * w / math.pi, rel=1e-9)
    # the (x, y, yaw) pose layout gives the same
    m3 = episode_metrics(poses[:, [0, 1, 5]], flat_acc(101), ROUTE)
    assert m3["yaw_vibration"] == pytest.approx(2 * A * w / math.pi, rel=1e-9)


def test_yaw_wraparound_is_no_spike():
    # turning steadily at 0.5 rad/s through +-pi several times, logged wrapped to (-pi, pi]
    rate = 0.5
    yaw = np.arange(301) * DT * rate + 2.5
    wrapped = np.angle(np.exp(1j * yaw))
    assert np.abs(np.diff(wrapped)).max() > 6.0  # the raw log does jump by ~2 pi
    poses = np.zeros((301, 6))
    poses[:, 5] = wrapped
    assert episode_metrics(poses, flat_acc(301), ROUTE)["yaw_vibration"] == pytest.approx(rate, rel=1e-9)


def test_roughness_of_a_sinusoid():
    A = 2.5
    t = np.arange(1000) / 100.0  # 10 s at 100 Hz, 5 Hz: whole periods
    acc = 9.81 + A * np.sin(2 * math.pi * 5.0 * t)
    m = episode_metrics(drive(10.0), acc, ROUTE)
    assert m["roughness"] == pytest.approx(A / math.sqrt(2), rel=1e-9)


def test_bad_pose_shape():
    with pytest.raises(ValueError, match="poses"):
        episode_metrics(np.zeros((5, 4)), flat_acc(5), ROUTE)


def test_wilson_textbook_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(42, 50) == pytest.approx((0.7149, 0.9166), abs=1e-4)


def test_t_interval_known_sample():
    # [1..5]: mean 3, s = sqrt(2.5), t_{0.975,4} = 2.776445 -> half width 1.963243
    m, lo, hi = t_interval([1, 2, 3, 4, 5])
    assert m == 3.0
    assert (lo, hi) == pytest.approx((3 - 1.963243, 3 + 1.963243), abs=1e-5)
    assert t_interval([4.0]) == (4.0, 4.0, 4.0)


def test_aggregate():
    eps = []
    for i in range(10):
        eps.append({"success": i < 5, "progress": float(i % 5 + 1), "roughness": 1.0, "yaw_vibration": 0.5,
                    "duration": 10.0, "time_to_goal": 9.0 if i < 5 else None,
                    **{f: (f == "rollover" and i >= 5) for f in FAILURES}, "failure": i >= 5})
    agg = aggregate(eps)
    assert agg["n"] == 10
    assert agg["success"]["mean"] == 0.5 and agg["success"]["method"] == "wilson"
    assert (agg["success"]["low"], agg["success"]["high"]) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert agg["rollover"]["mean"] == 0.5 and agg["collision"]["mean"] == 0.0
    assert agg["collision"]["high"] == pytest.approx(0.2775, abs=1e-4)
    # progress: [1..5] twice -> mean 3, s = sqrt(20/9), t_{0.975,9} = 2.262157
    half = 2.262157 * math.sqrt(20 / 9) / math.sqrt(10)
    assert agg["progress"]["method"] == "t"
    assert (agg["progress"]["mean"], agg["progress"]["low"], agg["progress"]["high"]) == pytest.approx(
        (3.0, 3 - half, 3 + half), abs=1e-5)
    assert agg["roughness"]["low"] == pytest.approx(1.0) and agg["roughness"]["high"] == pytest.approx(1.0)
    assert agg["time_to_goal"]["n"] == 5 and agg["time_to_goal"]["mean"] == 9.0


GOALS = np.array([[0.0, 0.0], [3.0, 0.0], [3.5, 0.0], [99.0, 99.0]])  # last row is padding (n_goals = 3)


def test_advance_goal_numpy():
    assert advance_goal(0, np.array([0.5, 0.0]), GOALS, 3, 1.0) == 1  # inside
    assert advance_goal(0, np.array([1.5, 0.0]), GOALS, 3, 1.0) == 0  # outside
    assert advance_goal(0, np.array([1.0, 0.0]), GOALS, 3, 1.0) == 0  # on the radius: strictly within only
    # one goal per call, even when already inside the next goal's radius too
    assert advance_goal(1, np.array([3.2, 0.0]), GOALS, 3, 1.0) == 2
    # the last goal stays (never into the padding)
    assert advance_goal(2, np.array([3.5, 0.0]), GOALS, 3, 1.0) == 2
    assert isinstance(advance_goal(0, np.array([0.5, 0.0]), GOALS, 3, 1.0), np.ndarray | np.integer)


def test_advance_goal_jax_matches_numpy():
    idx = np.array([0, 0, 1, 2, 1])
    pos = np.array([[0.5, 0.0], [1.5, 0.0], [3.2, 0.0], [3.5, 0.0], [9.0, 9.0]])
    f = jax.jit(jax.vmap(advance_goal, in_axes=(0, 0, None, None, None)))
    got = f(jnp.asarray(idx), jnp.asarray(pos), jnp.asarray(GOALS), 3, 1.0)
    want = [advance_goal(i, p, GOALS, 3, 1.0) for i, p in zip(idx, pos, strict=True)]
    assert isinstance(got, jax.Array)
    np.testing.assert_array_equal(np.asarray(got), [1, 0, 2, 2, 1])
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_a_goal_passed_to_one_side_advances():
    """The case that stranded a greedy true-view planner: it passed a goal 1.2 m to its side (outside the
    1 m radius). Once beyond the goal's cross-line (perpendicular to the route there) and within the pass
    corridor, the pointer moves on; before it, or far off to the side, it does not."""
    goals = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    beside_behind = np.array([4.6, 1.2])  # not yet past goal 1
    beside_past = np.array([5.3, 1.2])  # past it, 1.2 m to its left
    assert advance_goal(1, beside_behind, goals, 3, 1.0, 3.0) == 1
    assert advance_goal(1, beside_past, goals, 3, 1.0, 3.0) == 2
    assert advance_goal(1, beside_past, goals, 3, 1.0) == 1  # the radius-only rule strands it
    assert advance_goal(1, np.array([5.5, 4.0]), goals, 3, 1.0, 3.0) == 1  # past but 4 m off: not this goal
    # At a bend the cross-line follows the route's direction at the goal (from goal k-1 to goal k+1).
    bend = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]])
    assert advance_goal(1, np.array([5.6, 0.9]), bend, 3, 0.5, 3.0) == 2
    assert advance_goal(1, np.array([4.0, -0.9]), bend, 3, 0.5, 3.0) == 1
    f = jax.jit(lambda i, p: advance_goal(i, p, jnp.asarray(goals), 3, 1.0, 3.0))
    assert int(f(1, jnp.asarray(beside_past))) == 2 and int(f(1, jnp.asarray(beside_behind))) == 1
