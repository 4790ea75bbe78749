"""`feelwm sim` end to end on a tiny run, and its refusals."""

import json

import cv2
import numpy as np
import pytest

from feelwm_jax.cli import main


def test_sim_writes_video_map_and_summary(tmp_path, capsys):
    out = tmp_path / "sim"
    rc = main(["sim", "--route", "hill", "--worlds", "2", "--seconds", "1", "--out", str(out), "--video-worlds", "2"])
    assert rc == 0
    printed = capsys.readouterr()
    assert "failures in 2 worlds" in printed.out and "[sim]" in printed.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["worlds"] == 2 and set(summary["failures"]) == {"rollover", "collision", "stall", "diverged"}
    cap = cv2.VideoCapture(str(out / "sim.mp4"))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    assert ok and frames == 10  # 1 s at the 10 Hz camera
    assert frame.shape[1] == 2 * frame.shape[0]  # two worlds side by side
    assert frame.std() > 10  # a rendered scene, not a blank image
    img = cv2.imread(str(out / "map.png"))
    assert img is not None and img.shape[1] > 1000


def test_sim_refuses_unknown_route(tmp_path, capsys):
    rc = main(["sim", "--route", "moon", "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown route 'moon'" in err and "forest" in err and "hill" in err


def test_exploratory_actions_are_finite_and_within_limits():
    import jax

    from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
    from feelwm_jax.sim.explore import ExploreConfig, explore_action, init_policy_batch

    env = RoughTerrainEnv(EnvConfig(start="forest"), num_worlds=3)
    state = BatchedEnv(env).reset_keys(jax.random.key(0))
    state.info["time"] = state.info["time"] + 1.0  # mid-episode: a zero episode time starts a new segment
    pstate = init_policy_batch(jax.random.key(1), 3)
    act = jax.jit(jax.vmap(lambda p, s: explore_action(env, ExploreConfig(), p, s)))
    speeds = []
    for _ in range(30):
        a, pstate = act(pstate, state)
        a = np.asarray(a)
        assert np.all(np.isfinite(a)) and np.allclose(a[:, 3], 0.1)
        speeds.append(np.hypot(a[:, 0], a[:, 1]) / 0.1)
    speeds = np.array(speeds)
    assert speeds.max() <= 1.0 + 1e-5 and speeds.std() > 0.01  # varied, within the Husky's 1 m/s
    assert np.abs(np.diff(speeds, axis=0)).max() < 0.5  # smooth commands
    # "plan" segments cover the planner's sampling range: reversing, full speed, fast turns.
    plan_only = ExploreConfig(mode_probs=(0.0, 0.0, 0.0, 1.0), segment_seconds=(0.5, 1.0))
    act = jax.jit(jax.vmap(lambda p, s: explore_action(env, plan_only, p, s)))
    pstate = init_policy_batch(jax.random.key(2), 3)
    acts = []
    for _ in range(80):
        a, pstate = act(pstate, state)
        acts.append(np.asarray(a))
    acts = np.array(acts)  # [steps, worlds, 4]
    v, w = acts[..., 0] / 0.1, acts[..., 2] / 0.1
    assert v.min() < -0.05 and v.max() > 0.8 and np.abs(w).max() > 0.6 and np.abs(w).max() <= 1.0 + 1e-5
    assert np.abs(np.diff(v, axis=0)).max() < 0.5
    with pytest.raises(ValueError, match="mode_probs"):
        ExploreConfig(mode_probs=(0.5, 0.5, 0.0))


def test_line_offset_steers_follow_segments_to_the_side_it_draws():
    import jax

    from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
    from feelwm_jax.sim.explore import ExploreConfig, explore_action, init_policy_batch

    env = RoughTerrainEnv(EnvConfig(start="forest"), num_worlds=8)
    state = BatchedEnv(env).reset_keys(jax.random.key(0))
    state.info["time"] = state.info["time"] + 1.0
    follow = dict(mode_probs=(1.0, 0.0, 0.0, 0.0), heading_noise=0.0)
    on_line = ExploreConfig(**follow)
    beside = ExploreConfig(**follow, line_offset=3.0)
    pstate = init_policy_batch(jax.random.key(3), 8)
    a0, p0 = jax.jit(jax.vmap(lambda p, s: explore_action(env, on_line, p, s)))(pstate, state)
    a1, p1 = jax.jit(jax.vmap(lambda p, s: explore_action(env, beside, p, s)))(pstate, state)
    off = np.asarray(p1["offset"])
    assert np.all(np.asarray(p0["offset"]) == 0) and np.all(np.abs(off) <= 3.0) and off.std() > 0.5
    # A point 1.5-3 m to the left (offset > 0) of the line 1.5 m ahead turns the robot left, and to the right
    # the other way; the starts' 0.5 m / 0.35 rad noise cannot flip that.
    far = np.abs(off) > 1.5
    assert far.sum() >= 2
    turn = np.asarray(a1)[:, 2] - np.asarray(a0)[:, 2]
    assert np.all(np.sign(turn[far]) == np.sign(off[far]))
    with pytest.raises(ValueError, match="line_offset"):
        ExploreConfig(line_offset=-1.0)
