"""The compiled closed loop: same result as stepping it one control step at a time, replans on schedule,
the reference controllers act as specified, the true-view oracle scores true endpoint views, and its log
yields every episode metric. Tiny world model at random init on 2 worlds, plus one world each for the
reference-line follower, straight-to-goal and the oracle; and the oracle driving a short park section."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import encoders, model, plan
from feelwm_jax.config import get_preset
from feelwm_jax.eval.closed_loop import PLAN_INFO, ClosedLoop, LoopConfig, Method
from feelwm_jax.eval.metrics import aggregate, episode_metrics
from feelwm_jax.schema import FAILURES
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

B, STEPS = 5, 6
WORLDS = (2, 1, 1, 1)  # model, reference follower, straight to goal, true-view oracle


@pytest.fixture(scope="module")
def loop_run():
    mcfg = dataclasses.replace(get_preset("tiny").model, proprio_channels=21)
    params = model.init_params(jax.random.key(0), mcfg)
    enc = encoders.load("patch_dct", grid=2, dim=16)
    env = RoughTerrainEnv(EnvConfig(start="park", start_mode="route_start"), num_worlds=B)
    benv = BatchedEnv(env)
    pcfg = dataclasses.replace(plan.PlannerConfig(), num_candidates=8, iterations=1)
    route = env.world.routes["park"]
    goal_xy = jnp.asarray(np.array(route.goals, np.float32))[None].repeat(B, 0)
    n_goals = jnp.full(B, goal_xy.shape[1])
    stats = (np.zeros(21), np.ones(21))
    state = benv.reset_keys(jax.random.key(0))
    methods = [Method("wm", "model", mcfg, 1.0), Method("ref", "reference"), Method("straight", "straight"),
               Method("oracle", "oracle")]
    each = np.arange(B)  # one goal table per world (its start view as every goal)
    probe = ClosedLoop(benv, enc, methods, WORLDS, pcfg, LoopConfig(), jnp.zeros((B, goal_xy.shape[1], 4, 16)),
                       goal_xy, n_goals, stats, goal_route=each)
    ls0 = probe.init(state, jax.random.key(1))
    goal_tokens = jnp.repeat(ls0.tokens[:, -1:], goal_xy.shape[1], axis=1)  # the start view as every goal
    loop = ClosedLoop(benv, enc, methods, WORLDS, pcfg, LoopConfig(), goal_tokens, goal_xy, n_goals, stats,
                      video_worlds=(0, 3), goal_route=each)
    params = (params, None, None, None)
    ls, log = loop.make_run(STEPS)(params, ls0)
    return loop, params, ls0, ls, jax.device_get(log), route


@pytest.fixture(scope="module")
def step_fn(loop_run):
    return jax.jit(loop_run[0].step)


def test_compiled_loop_equals_stepping_its_parts(loop_run, step_fn):
    loop, params, ls0, ls, log, _ = loop_run
    step = step_fn
    s = ls0
    for i in range(STEPS):
        s, one = step(params, s)
        np.testing.assert_allclose(np.asarray(one["pose"]), log["pose"][i], atol=1e-6)
        np.testing.assert_allclose(np.asarray(one["action"]), log["action"][i], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.tokens), np.asarray(ls.tokens), atol=1e-6)
    assert int(ls.step) == STEPS


def test_actions_follow_the_plan_between_replans(loop_run):
    loop, _, _, ls, log, _ = loop_run
    m = slice(0, WORLDS[0])  # the model's worlds
    actions, rates = log["action"][:, m], log["plan_rates"][:, m]  # [STEPS, n, 4], [STEPS, n, H, 3]
    assert np.all(np.isfinite(actions)) and np.allclose(actions[..., 3], 0.1)
    # One plan for steps 0-3 (each executes its own plan step), a new one at step 4.
    for i in (1, 2, 3):
        np.testing.assert_array_equal(rates[i], rates[0])
    assert not np.allclose(rates[4], rates[0])
    for i in range(STEPS):
        expect = np.asarray(plan.to_actions(jnp.asarray(rates[i]), loop.pcfg))[:, i % 4]
        np.testing.assert_allclose(actions[i], expect, atol=1e-6)
    moved = np.linalg.norm(log["pose"][-1, m, :2] - log["pose"][0, m, :2], axis=-1)
    assert np.all(moved < 1.0)  # at most 1 m/s for 0.6 s


def test_world_restarted_mid_cycle_executes_a_fresh_plan(loop_run, step_fn):
    """A world whose episode ends between two replans starts the next episode on a plan of its own (from
    the action prior), executed from its first step; the other worlds keep theirs."""
    loop, params, _, ls, _, _ = loop_run
    k = int(ls.step) % loop.cfg.replan_every
    assert k != 0  # mid-cycle
    restarted, kept, oracle = 0, 1, WORLDS[0] + 2
    env = dataclasses.replace(ls.env, done=ls.env.done.at[jnp.asarray([restarted, oracle])].set(True))
    _, one = step_fn(params, ls._replace(env=env))
    rates, actions = np.asarray(one["plan_rates"]), np.asarray(one["action"])
    assert float(one["time"][restarted]) < 0.15  # the world did restart (one step into its new episode)
    for w in (restarted, oracle):
        assert not np.allclose(rates[w], np.asarray(ls.plan_rates[w])), w
        np.testing.assert_allclose(actions[w], np.asarray(plan.to_actions(jnp.asarray(rates[w]), loop.pcfg))[0],
                                   atol=1e-6)
    np.testing.assert_array_equal(rates[kept], np.asarray(ls.plan_rates[kept]))
    np.testing.assert_allclose(actions[kept], np.asarray(plan.to_actions(jnp.asarray(rates[kept]), loop.pcfg))[k],
                               atol=1e-6)


def _pursuit_action(line, pose, lookahead, speed, cfg):
    """Pure pursuit of the point ``lookahead`` m past the closest point of polyline ``line``, by hand."""
    from feelwm_jax.sim import control as ctl

    line = np.asarray(line, np.float64)
    seg = np.diff(line, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    t = np.clip(np.sum((pose[:2] - line[:-1]) * seg, 1) / seg_len**2, 0, 1)
    k = int(np.argmin(np.linalg.norm(line[:-1] + t[:, None] * seg - pose[:2], axis=1)))
    s = min(cum[k] + t[k] * seg_len[k] + lookahead, cum[-1])
    j = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
    target = line[j] + (s - cum[j]) / seg_len[j] * seg[j]
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    v, om = ctl.pursue_point(f32(pose[:2]), f32(pose[5]), f32(target), f32(speed), cfg.control)
    return np.asarray(ctl.twist_to_pose_change(v, om, f32(cfg.control_dt)))


def test_reference_controllers_pursue_their_lines(loop_run):
    from feelwm_jax.sim import control as ctl

    loop, _, _, _, log, route = loop_run
    cfg = loop.env.cfg
    ref_w, straight_w = WORLDS[0], WORLDS[0] + 1
    # From the pose before each step: the follower pursues the safe reference line at the baseline speed;
    # straight-to-goal heads for the current goal's position at the planner's top speed.
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    for i in range(1, STEPS):
        pose = log["pose"][i - 1, ref_w].astype(np.float64)
        expect = _pursuit_action(route.reference, pose, loop.cfg.lookahead, loop.baseline_speed, cfg)
        np.testing.assert_allclose(log["action"][i, ref_w], expect, atol=1e-4)
        pose = log["pose"][i - 1, straight_w]
        goal = np.asarray(loop.goal_xy)[straight_w, log["goal_index"][i - 1, straight_w]]
        v, om = ctl.pursue_point(f32(pose[:2]), f32(pose[5]), f32(goal), f32(loop.pcfg.rate_high[0]), cfg.control)
        np.testing.assert_allclose(log["action"][i, straight_w], np.asarray(ctl.twist_to_pose_change(v, om, f32(0.1))),
                                   atol=1e-4)
    assert loop.straight_speed == 1.0 and loop.baseline_speed == 0.6  # the Husky's reference speed
    for w in (ref_w, straight_w):
        assert log["pose"][-1, w, 0] > log["pose"][0, w, 0]
        assert np.all(log["action"][:, w, 0] > 0)
    # The oracle executes its own CEM plan (steps 0-3 from one plan), like the model worlds.
    o = WORLDS[0] + 2
    for i in (1, 2, 3):
        np.testing.assert_array_equal(log["plan_rates"][i, o], log["plan_rates"][0, o])
    np.testing.assert_allclose(log["action"][1, o],
                               np.asarray(plan.to_actions(jnp.asarray(log["plan_rates"][1, o]), loop.pcfg))[1],
                               atol=1e-6)
    # Camera frames of the requested worlds are logged.
    assert log["rgb"].shape == (STEPS, 2, *cfg.camera_size, 3) and log["rgb"].dtype == np.uint8


def test_log_gives_every_metric(loop_run):
    _, _, _, _, log, route = loop_run
    episodes = []
    for w in range(WORLDS[0]):
        failures = {k: (float(log["failure_time"][-1, w, i]) if log["failed"][-1, w, i] else None)
                    for i, k in enumerate(FAILURES)}
        m = episode_metrics(log["pose"][:, w], log["acc_z"][:, w].reshape(-1), route, failures, t0=0.1)
        assert 0.0 <= m["progress"] <= 100.0 and np.isfinite(m["roughness"]) and np.isfinite(m["yaw_vibration"])
        assert m["success"] is False or m["success"] == 0
        episodes.append(m)
    agg = aggregate(episodes)
    assert agg["n"] == WORLDS[0]
    for key in ("success", "progress", "roughness", "yaw_vibration", "rollover", "collision", "stall"):
        assert key in agg and agg[key]["low"] <= agg[key]["mean"] <= agg[key]["high"]


def test_log_carries_what_each_executed_plan_predicted(loop_run):
    """PLAN_INFO per step: the model's plans predict a similarity, a risk and a risk spread over candidates;
    the oracle has no risk; controllers have no plan; a plan's values hold until the next replan."""
    _, _, _, _, log, _ = loop_run
    sim, risk, spread = (log[k] for k in PLAN_INFO)  # [STEPS, B]
    m, oracle, controllers = slice(0, WORLDS[0]), B - 1, slice(WORLDS[0], WORLDS[0] + 2)
    assert np.all(np.abs(sim[:, m]) <= 1.0) and np.all((risk[:, m] > 0) & (risk[:, m] < 1))
    assert np.all(spread[:, m] >= 0) and np.all(spread[:, m] < 1)  # at random init about 0 (test_plan checks it)
    assert np.all(sim[:, oracle] != 0) and np.all(risk[:, oracle] == 0) and np.all(spread[:, oracle] == 0)
    assert all(np.all(log[k][:, controllers] == 0) for k in PLAN_INFO)
    for k in PLAN_INFO:  # one plan for steps 0-3, a new one at step 4
        np.testing.assert_array_equal(log[k][1:4], np.repeat(log[k][:1], 3, 0))
    assert not np.allclose(sim[4, m], sim[0, m])


def test_oracle_rollout_renders_the_true_endpoint_views(loop_run):
    """The oracle's candidate tokens are the encoder's tokens of the view rendered where the candidate's
    pose changes end: a zero-motion candidate sees what the robot sees now."""
    loop, _, ls0, _, _, _ = loop_run
    o = slice(WORLDS[0] + 2, WORLDS[0] + 3)
    pose = jnp.stack([ls0.env.obs["pose"][o, 0], ls0.env.obs["pose"][o, 1], ls0.env.obs["pose"][o, 5]], -1)
    still = jnp.zeros((1, loop.pcfg.num_candidates, loop.pcfg.horizon, 4)).at[..., 3].set(0.1)
    out = jax.jit(loop._oracle_rollout)(pose, still)
    assert out.risk is None and out.final_tokens.shape == (1, loop.pcfg.num_candidates, 4, 16)
    np.testing.assert_allclose(np.asarray(out.final_tokens[0, 0]), np.asarray(ls0.tokens[o][0, -1]), atol=1e-4)
    ahead = still.at[0, 1, :, 0].set(0.3)  # candidate 1 drives 2.4 m ahead: another view
    moved = jax.jit(loop._oracle_rollout)(pose, ahead).final_tokens
    assert float(jnp.abs(moved[0, 1] - moved[0, 0]).mean()) > 1e-3


def test_oracle_completes_a_short_park_section(tmp_path):
    from feelwm_jax.eval.episodes import run_route
    from feelwm_jax.eval.goals import load_or_record_goals
    from feelwm_jax.sim.routes import load_route, section

    route = section(load_route("park"), 1)
    goals = load_or_record_goals(tmp_path, [route], log=lambda m: None)[route.name]
    enc = encoders.load(encoders.DEFAULT_CPU, grid=4, dim=64)
    # The paper's planner (64 x 2). With the last goal image at the goal, 16 x 2 passed it at 1.06 m.
    res = run_route(route, [Method("True-view oracle", "oracle")], (None,), enc, (np.zeros(21), np.ones(21)), goals,
                    1, plan.PlannerConfig(), chunk_steps=40, log=lambda m: None)
    (trace,) = res.traces
    assert trace.end == "arrived" and trace.metrics["success"], (trace.end, trace.metrics)
    assert res.methods[0]["kind"] == "oracle" and res.methods[0]["lambda_fail"] is None


def test_warm_start_keeps_the_heading_plan_and_restarts_speed_from_the_prior():
    from feelwm_jax.eval.closed_loop import warm_start

    pcfg = plan.PlannerConfig()
    h = len(pcfg.step_durations_s)
    rates = jnp.broadcast_to(jnp.asarray([0.9, 0.01, 0.7]), (3, h, 3))
    age, new_ep = jnp.asarray([4, 4, 4]), jnp.asarray([False, False, True])
    inside = np.asarray(plan.shift_plan(rates[0], pcfg, 0.4) == rates[0])[:, 0]  # steps the old plan still covers
    assert inside.sum() >= h - 2
    default = np.asarray(warm_start(rates, age, new_ep, pcfg, LoopConfig().warm_start_keep, 0.1))
    np.testing.assert_allclose(default[:2, :, 0], pcfg.prior_mean[0])  # speed: the prior, whatever the plan
    np.testing.assert_allclose(default[:2, inside, 2], 0.7)  # heading plan kept where it reaches
    np.testing.assert_allclose(default[2], np.broadcast_to(pcfg.prior_mean, (h, 3)))  # a new episode: the prior
    full = np.asarray(warm_start(rates, age, new_ep, pcfg, 1.0, 0.1))
    np.testing.assert_allclose(full[:2, inside], np.broadcast_to([0.9, 0.01, 0.7], (2, int(inside.sum()), 3)))
    half = np.asarray(warm_start(rates, age, new_ep, pcfg, 0.5, 0.1))
    np.testing.assert_allclose(half[0, inside, 0], 0.5 * (0.9 + pcfg.prior_mean[0]), rtol=1e-6)
    with pytest.raises(ValueError, match="warm_start_keep"):
        LoopConfig(warm_start_keep=(0.0, 1.0, 1.5))
