"""The CPU default encoder's goal ranking on simulator frames, and the rendered routes it is measured on.

Nine worlds on the park route: three stretches of the reference line (starting 0, 6 and 24 m along it)
each driven from three lateral offsets (-1, 0, +1 m) by the reference follower for 8 s. The last stretch
reaches the route's final goal, so those drives end early and their frames must stop there. Near frames
count only from another drive than the goal's (``cross_drive``), as when the goal image was recorded on an
earlier visit.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import config, encoders
from feelwm_jax.bench import ranking, rendered_routes

DRIVE = rendered_routes.DriveConfig(routes=("park",), offsets=(-1.0, 0.0, 1.0), start_s=(0.0, 6.0, 24.0),
                                    seconds=8.0, chunk_seconds=4.0)


@pytest.fixture(scope="module")
def segments():
    return rendered_routes.drive_reference(DRIVE)


@pytest.fixture(scope="module")
def park(segments):
    """All frames of the park drives as one ranking route: (RGB-D [T, 64, 64, 4], poses [T, 3], drive [T])."""
    parts = rendered_routes.ranking_inputs(segments, cross_drive=True)
    return tuple(np.concatenate(x) for x in zip(*parts, strict=True))


def _default_encoder():
    """The CPU default at the cpu preset's size, through the registry (its trained weights ship in envs/)."""
    enc = encoders.load(encoders.DEFAULT_CPU, **encoders.options_for(config.cpu().model))
    encoders.check_matches(enc.spec, config.cpu().model)
    return enc


def test_rendered_routes_follow_the_line_and_stop_at_done(segments):
    steps = round(DRIVE.seconds / 0.1)
    assert [(s.route, s.start_s) for s in segments] == [("park", 0.0), ("park", 6.0), ("park", 24.0)]
    for seg in segments:
        t = len(seg.poses)
        assert seg.rgb.shape == (t, 64, 64, 3) and seg.rgb.dtype == np.uint8
        assert seg.depth.shape == (t, 64, 64) and seg.poses.shape == (t, 3) and seg.drive.shape == (t,)
        assert seg.offsets == DRIVE.offsets
        for w in np.unique(seg.drive):
            xy = seg.poses[seg.drive == w, :2]
            # No jump: a restarted episode (elsewhere on the map) would move the robot metres in one step.
            assert np.max(np.linalg.norm(np.diff(xy, axis=0), axis=1)) < 0.15
        assert np.all(seg.depth >= 0) and np.any(seg.depth > 5.0)
    assert [len(s.poses) for s in segments[:2]] == [3 * steps, 3 * steps]
    assert segments[0].ended == ("running",) * 3
    # 24 m along park's 27.4 m line, 8 s at 0.6 m/s reaches the final goal (1 m radius): frames stop there.
    last = segments[2]
    assert last.ended == ("arrived",) * 3, last.ended
    assert len(last.poses) < 3 * steps
    goal = np.array([29.0, 16.0])
    ends = [last.poses[last.drive == w][-1, :2] for w in np.unique(last.drive)]
    assert all(1.0 <= np.linalg.norm(e - goal) < 1.3 for e in ends), ends  # the step before arriving
    # Lateral starts 1 m left and right of the line, facing along it.
    first = segments[0]
    starts = np.stack([first.poses[first.drive == w][0] for w in np.unique(first.drive)])
    np.testing.assert_allclose(np.linalg.norm(starts[0, :2] - starts[2, :2]), 2.0, atol=0.1)


def test_default_encoder_ranks_near_rendered_frames_above_far_ones(park):
    images, poses, drive = park
    enc = _default_encoder()
    result = ranking.evaluate(enc.encode, enc.params, [park])
    assert result["goals"] >= 50 and result["pairs"] > 500_000, result
    # patch_conv measured 0.936 pair / 0.79 retrieval here (58 goals); patch_dct 0.846 / 0.73 in the world
    # of issue 7. In its place, input-blind tokens scored 0.50 and its tokens with the patch order
    # shuffled fail (below). Since the scenery, a frame's mean RGB-D alone ranks park's frames at 0.93:
    # along one route the colours change with position, so this along-route ranking no longer shows what
    # layout buys; the heading questions of tests/test_goal_signal.py (with their shuffled control) do.
    assert result["pair_accuracy"] > 0.80, result
    assert result["retrieval_accuracy"] > 0.5, result
    # Encoders that must fail the threshold: input-blind tokens (0.5 by construction) and the default's own
    # tokens with the patch order shuffled per frame (the same content, no layout).
    blind = ranking.evaluate(lambda p, x: jnp.ones((x.shape[0], 16, 64)), {}, [park])
    assert blind["pair_accuracy"] == 0.5 and blind["retrieval_accuracy"] == 0.0
    tokens = np.asarray(enc.encode(enc.params, images))
    rng = np.random.default_rng(0)
    shuffled = np.stack([t[rng.permutation(len(t))] for t in tokens])
    broken = ranking.ranking_accuracy(shuffled, poses, ranking.goal_indices(len(poses)), groups=drive)
    assert broken["pair_accuracy"] < 0.6 and broken["retrieval_accuracy"] < 0.5, broken  # measured 0.51, 0.12
