"""CEM planner on an analytic toy world model with known answers, and on the real model."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import candidates, config, model, plan, planner_model, similarity

# Toy world: the pose (x, y, psi) integrates the body-frame pose changes; every patch token is an
# RBF code of the (x, y) position, so cosine similarity to the goal's tokens peaks at the goal.
CENTERS = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 4, 11), jnp.linspace(-2.5, 2.5, 11)), -1).reshape(-1, 2)
HAZARD, RADIUS = jnp.array([1.25, 0.0]), 0.45
SUBSTEPS = 8


def tokens_at(xy):
    code = jnp.exp(-jnp.sum((xy[..., None, :] - CENTERS) ** 2, -1) / (2 * 0.5**2))  # [..., E]
    return jnp.stack([code, code], axis=-2)  # N = 2 identical patches


def poses(start, actions):
    """Dense trajectory [H * SUBSTEPS, 2] of one candidate (actions [H, 4])."""

    def one(pose, a):
        def sub(p, _):
            x, y, psi = p
            dx, dy, dpsi = a[0] / SUBSTEPS, a[1] / SUBSTEPS, a[2] / SUBSTEPS
            p = jnp.stack([x + dx * jnp.cos(psi) - dy * jnp.sin(psi), y + dx * jnp.sin(psi) + dy * jnp.cos(psi),
                           psi + dpsi])
            return p, p[:2]

        return jax.lax.scan(sub, pose, None, length=SUBSTEPS)

    _, xy = jax.lax.scan(one, start, actions)
    return xy.reshape(-1, 2)


def toy_rollout(start, actions, risk_scale=1.0, risk_offset=0.0):
    xy = jax.vmap(lambda a: poses(start, a))(actions)  # [K, H*S, 2]
    inside = jax.nn.sigmoid(20.0 * (RADIUS - jnp.linalg.norm(xy - HAZARD, axis=-1)))
    risk = inside.reshape(actions.shape[0], actions.shape[1], SUBSTEPS).max(-1)  # [K, H]
    return plan.Rollout(tokens_at(xy[:, -1]), risk_scale * risk + risk_offset)


START = jnp.zeros(3)
GOAL_XY = jnp.array([2.5, 0.0])
# The toy's tokens are built for the cosine (a Gaussian bump of similarity at the goal), so its CEM tests pin the
# paper's objective; the default (neg_l1) gets its own goal-reaching test below. Measured on this toy (seeds 0-3):
# at lambda_fail = 1 the cosine plan clears the hazard in 4 of 4 seeds, neg_l1's in 2 of 4 (at 2: 4 of 4): its
# goal term falls off linearly, not as a bump, and outweighs the same risk z-score nearer the start.
CFG = plan.PlannerConfig(num_candidates=256, iterations=6, goal_objective="cosine")


@pytest.fixture(scope="module")
def toy_planner():
    return jax.jit(lambda key, lam: plan.plan(toy_rollout, START, tokens_at(GOAL_XY), key, lam, CFG))


def _trajectory(p):
    return np.asarray(poses(START, p.actions))


def test_cem_reaches_the_goal(toy_planner):
    p = toy_planner(jax.random.key(0), 0.0)
    assert np.linalg.norm(_trajectory(p)[-1] - np.asarray(GOAL_XY)) < 0.3
    assert p.actions.shape == (8, 4) and np.allclose(p.actions[:, 3], CFG.step_durations_s)
    assert p.elite_mean.shape == (6, 8, 3) and p.elite_scores.shape == (6, CFG.num_elites)
    # Later iterations find better elites.
    assert float(p.elite_goal_similarity[-1, 0]) >= float(p.elite_goal_similarity[0, 0])


@pytest.mark.parametrize("objective", [o for o in similarity.GOAL_OBJECTIVES if o != "cosine"])
def test_cem_reaches_the_goal_with_the_other_objectives(objective):
    assert plan.PlannerConfig().goal_objective in similarity.GOAL_OBJECTIVES
    cfg = dataclasses.replace(CFG, goal_objective=objective)
    p = jax.jit(lambda key: plan.plan(toy_rollout, START, tokens_at(GOAL_XY), key, 0.0, cfg))(jax.random.key(0))
    assert np.linalg.norm(_trajectory(p)[-1] - np.asarray(GOAL_XY)) < 0.3


def test_risk_term_steers_around_the_hazard(toy_planner):
    dist = lambda p: np.min(np.linalg.norm(_trajectory(p) - np.asarray(HAZARD), axis=-1))
    straight = toy_planner(jax.random.key(1), 0.0)
    careful = toy_planner(jax.random.key(1), 1.0)
    assert dist(straight) < 0.2, "goal-only planning should drive the straight line through the hazard"
    assert dist(careful) > RADIUS, "lambda_fail = 1 should avoid the hazard"
    assert float(careful.elite_risk[-1].mean()) < float(straight.elite_risk[-1].mean())
    assert np.linalg.norm(_trajectory(careful)[-1] - np.asarray(GOAL_XY)) < 0.6


def test_plan_reports_the_spread_of_both_terms_over_its_candidates():
    """Plan.goal_spread / risk_spread: the std over the first iteration's candidates of s_goal and r_fail,
    recomputed here from the same draws; zeros of risk spread for a goal-only model."""
    cfg = plan.PlannerConfig(num_candidates=32, iterations=2)
    key = jax.random.key(3)
    p = plan.plan(toy_rollout, START, tokens_at(GOAL_XY), key, 1.0, cfg)
    mean0, std0 = jnp.broadcast_to(jnp.asarray(cfg.prior_mean), (8, 3)), jnp.asarray(cfg.prior_std)
    rates = jnp.clip(mean0 + std0 * plan.sampling_noise(key, cfg)[0], jnp.asarray(cfg.rate_low),
                     jnp.asarray(cfg.rate_high))
    out = toy_rollout(START, plan.to_actions(rates, cfg))
    s_goal = similarity.goal_score(out.final_tokens, tokens_at(GOAL_XY), cfg.goal_objective)
    np.testing.assert_allclose(float(p.goal_spread[0]), float(jnp.std(s_goal)), rtol=1e-4)
    np.testing.assert_allclose(float(p.risk_spread[0]), float(jnp.std(out.risk.mean(-1))), rtol=1e-4)
    assert float(p.risk_spread[0]) > 0  # some candidates cross the hazard
    goal_only = plan.plan(lambda s, a: toy_rollout(s, a)._replace(risk=None), START, tokens_at(GOAL_XY), key, 1.0,
                          cfg)
    assert p.risk_spread.shape == (2,) and np.all(np.asarray(goal_only.risk_spread) == 0)


def test_affine_change_of_risk_leaves_the_plan_unchanged():
    paper = dataclasses.replace(CFG, risk_std_floor=0.0)  # the plain z-score, where this invariance is exact
    go = lambda fn: plan.plan(fn, START, tokens_at(GOAL_XY), jax.random.key(2), 1.0, paper)
    base = jax.jit(lambda: go(toy_rollout))()
    scaled = jax.jit(lambda: go(lambda s, a: toy_rollout(s, a, risk_scale=7.0, risk_offset=-3.0)))()
    np.testing.assert_allclose(base.actions, scaled.actions, atol=1e-5)


def test_affine_change_of_either_term_leaves_scores_unchanged():
    rng = np.random.default_rng(0)
    s_goal, r_fail = jnp.asarray(rng.normal(size=64)), jnp.asarray(rng.random(64))
    base = plan.combine(s_goal, r_fail, 0.7)
    np.testing.assert_allclose(plan.combine(3.0 * s_goal + 5.0, r_fail, 0.7), base, atol=1e-5)
    np.testing.assert_allclose(plan.combine(s_goal, 0.1 * r_fail - 2.0, 0.7), base, atol=1e-4)
    assert not np.allclose(plan.combine(s_goal, r_fail**2, 0.7), base)  # a non-affine change matters
    np.testing.assert_array_equal(plan.standardize(jnp.ones(5)), np.zeros(5))  # zero std guarded


def test_risk_std_floor_fades_out_risk_noise_and_keeps_real_risk_differences():
    rng = np.random.default_rng(1)
    s_goal = jnp.asarray(rng.normal(size=64))
    noise, real = jnp.asarray(0.01 + 1e-3 * rng.random(64)), jnp.asarray(rng.random(64))
    # Plain z-scores (the paper): risk noise of 1e-3 weighs as much as the goal term.
    plain = plan.combine(s_goal, noise, 1.0)
    assert np.corrcoef(plain, plan.standardize(s_goal))[0, 1] < 0.8
    # With a floor 20x the noise's spread, the score is nearly the goal term alone ...
    floored = plan.combine(s_goal, noise, 1.0, risk_std_floor=0.02)
    assert np.max(np.abs(floored - plan.standardize(s_goal))) < 0.05
    # ... while a risk spread above the floor is standardized as without it.
    np.testing.assert_allclose(plan.combine(s_goal, real, 1.0, risk_std_floor=0.02), plan.combine(s_goal, real, 1.0),
                               atol=1e-6)
    with pytest.raises(ValueError, match="risk_std_floor"):
        plan.PlannerConfig(risk_std_floor=-1.0)


def test_std_floor_holds():
    cfg = dataclasses.replace(CFG, min_std=(0.15, 0.03, 0.15))
    p = jax.jit(lambda: plan.plan(toy_rollout, START, tokens_at(GOAL_XY), jax.random.key(3), 0.0, cfg))()
    floor = np.asarray(cfg.min_std)
    assert np.all(np.asarray(p.elite_std) >= floor - 1e-7)
    assert np.any(np.isclose(np.asarray(p.elite_std), floor))  # the floor is active somewhere


def test_deterministic_given_key_and_lambda_does_not_recompile(toy_planner):
    a, b = toy_planner(jax.random.key(4), 1.0), toy_planner(jax.random.key(4), 1.0)
    np.testing.assert_array_equal(a.actions, b.actions)
    c = toy_planner(jax.random.key(5), 1.0)
    assert not np.array_equal(a.actions, c.actions)
    toy_planner(jax.random.key(4), 0.25)
    toy_planner(jax.random.key(4), 3.0)
    assert toy_planner._cache_size() == 1


def test_vmap_over_environments_equals_separate_calls():
    cfg = plan.PlannerConfig(num_candidates=32, iterations=2)
    starts = jnp.array([[0.0, 0.0, 0.0], [0.5, -0.5, 0.3], [-0.5, 1.0, -0.2]])
    goals = tokens_at(jnp.array([[2.5, 0.0], [2.0, 1.0], [1.0, -1.0]]))
    keys = jax.random.split(jax.random.key(6), 3)
    one = jax.jit(lambda s, g, k: plan.plan(toy_rollout, s, g, k, 1.0, cfg))
    batched = jax.jit(jax.vmap(lambda s, g, k: plan.plan(toy_rollout, s, g, k, 1.0, cfg)))(starts, goals, keys)
    for i in range(3):
        single = one(starts[i], goals[i], keys[i])
        np.testing.assert_allclose(batched.actions[i], single.actions, atol=1e-6)
        np.testing.assert_allclose(batched.elite_std[i], single.elite_std, atol=1e-6)


def test_plan_batch_with_one_call_for_all_robots_equals_separate_plans():
    """``plan_batch`` takes a rollout over every robot's candidates at once (the true-view oracle renders
    them in one call): same plans as one ``plan`` per robot."""
    cfg = plan.PlannerConfig(num_candidates=32, iterations=2)
    starts = jnp.array([[0.0, 0.0, 0.0], [0.5, -0.5, 0.3]])
    goals = tokens_at(jnp.array([[2.5, 0.0], [2.0, 1.0]]))
    keys = jax.random.split(jax.random.key(7), 2)
    calls = []

    def all_at_once(s, a):  # a [B, K, H, 4]
        calls.append(a.shape)
        return jax.vmap(toy_rollout)(s, a)

    both = jax.jit(lambda s, g, k: plan.plan_batch(all_at_once, s, g, k, 1.0, cfg))(starts, goals, keys)
    assert calls == [(2, 32, 8, 4)]  # traced once per CEM iteration body, with every robot's candidates
    for i in range(2):
        single = plan.plan(toy_rollout, starts[i], goals[i], keys[i], 1.0, cfg)
        np.testing.assert_allclose(both.actions[i], single.actions, atol=1e-6)
        np.testing.assert_allclose(both.elite_scores[i], single.elite_scores, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[B, N, E\]"):
        plan.plan_batch(all_at_once, starts, goals[0], keys, 1.0, cfg)


def test_warm_start_shifts_by_elapsed_time():
    cfg = plan.PlannerConfig()
    rates = jnp.arange(8.0)[:, None] * jnp.ones((1, 3))
    # Old steps end at 0.1 .. 0.4, 0.9, 1.4, 2.4, 3.4 s; new midpoints are 0.05 .. 0.35, 0.65, 1.15, 1.9, 2.9 s.
    shifted = np.asarray(plan.shift_plan(rates, cfg, elapsed_s=0.4))[:, 0]
    np.testing.assert_allclose(shifted, [4, 4, 4, 4, 5, 6, 6, 7])
    shifted = np.asarray(plan.shift_plan(rates, cfg, elapsed_s=1.0))[:, 0]
    np.testing.assert_allclose(shifted, [5, 5, 5, 5, 6, 6, 7, 0.5])  # past the horizon: prior mean
    np.testing.assert_allclose(plan.shift_plan(rates, cfg, 0.0), rates)


def test_correlated_noise_is_unit_variance_ar1():
    """Each step's draw stays N(0, 1); neighbours correlate by exp(-dt / tau), so short steps move
    together and tau = 0 gives independent draws."""
    cfg = dataclasses.replace(plan.PlannerConfig(), noise_correlation_s=2.0, num_candidates=4000)
    eps = np.asarray(plan.sampling_noise(jax.random.key(3), cfg)).reshape(-1, cfg.horizon, 3)
    np.testing.assert_allclose(eps.std(axis=0), 1.0, atol=0.03)
    dt = np.asarray(cfg.step_durations_s)
    for h in range(1, cfg.horizon):
        corr = np.mean(eps[:, h] * eps[:, h - 1]) / (eps[:, h].std() * eps[:, h - 1].std())
        assert abs(corr - np.exp(-dt[h] / 2.0)) < 0.03, (h, corr)
    a = plan.ar1_filter(cfg)
    np.testing.assert_allclose((a**2).sum(1), 1.0, rtol=1e-12)
    assert np.all(np.triu(a, 1) == 0)
    independent = np.asarray(plan.sampling_noise(jax.random.key(3), dataclasses.replace(cfg, noise_correlation_s=0.0)))
    assert abs(np.corrcoef(independent[..., 0, 0].ravel(), independent[..., 1, 0].ravel())[0, 1]) < 0.03
    with pytest.raises(ValueError, match="noise_correlation_s"):
        plan.PlannerConfig(noise_correlation_s=-1.0)
    # One time per rate: a constant speed offset per candidate, independent yaw rates.
    per_rate = np.asarray(plan.sampling_noise(jax.random.key(4), dataclasses.replace(
        cfg, noise_correlation_s=(1e6, 0.0, 0.0)))).reshape(-1, cfg.horizon, 3)
    assert np.corrcoef(per_rate[:, 0, 0], per_rate[:, -1, 0])[0, 1] > 0.99
    assert abs(np.corrcoef(per_rate[:, 0, 2], per_rate[:, 1, 2])[0, 1]) < 0.05
    np.testing.assert_allclose(per_rate.std(axis=0), 1.0, atol=0.03)
    with pytest.raises(ValueError, match="noise_correlation_s"):
        plan.PlannerConfig(noise_correlation_s=(1.0, 0.0))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="num_candidates must be positive"):
        plan.PlannerConfig(num_candidates=0)
    with pytest.raises(ValueError, match="elite count is zero"):
        plan.PlannerConfig(num_candidates=4, elite_fraction=0.1)
    with pytest.raises(ValueError, match=r"goal tokens must match the predicted tokens \[N, E\]"):
        plan.plan(toy_rollout, START, jnp.zeros((3, 121)), jax.random.key(0), 1.0, CFG)
    with pytest.raises(ValueError, match=r"goal tokens must be \[N, E\]"):
        plan.plan(toy_rollout, START, jnp.zeros((121,)), jax.random.key(0), 1.0, CFG)


def test_nan_candidates_rank_last():
    """Candidates driving backwards return NaN tokens: the plan must still drive forward."""

    def broken(start, actions):
        out = toy_rollout(start, actions)
        bad = (actions[:, 0, 0] < 0.0)[:, None, None]
        return out._replace(final_tokens=jnp.where(bad, jnp.nan, out.final_tokens))

    cfg = dataclasses.replace(CFG, prior_mean=(0.0, 0.0, 0.0), iterations=3)
    p = jax.jit(lambda: plan.plan(broken, START, tokens_at(GOAL_XY), jax.random.key(7), 0.0, cfg))()
    assert float(p.nan_fraction[0]) > 0.2
    assert np.all(np.isfinite(np.asarray(p.actions)))
    assert np.all(np.isfinite(np.asarray(p.elite_scores)))
    assert float(p.actions[0, 0]) > 0.0


# ---- the real world model ------------------------------------------------------------------


@pytest.mark.parametrize("variant,residual,action_input,blocks", [
    ("visual", True, "increments", True), ("noprop", True, "increments", True), ("full", True, "increments", True),
    ("full", False, "increments", True), ("full", True, "rates", True), ("full", True, "increments", False)])
def test_fast_candidate_rollout_equals_plain(tiny_cfg, tiny_params, variant, residual, action_input, blocks):
    cfg = dataclasses.replace(tiny_cfg.model.with_variant(variant), residual_tokens=residual,
                              action_input=action_input, action_blocks=blocks)
    params = dict(tiny_params[variant])
    params["film"] = {**params["film"], "fc2": {**params["film"]["fc2"]}}
    params["film"]["fc2"]["w"] = 0.1 * jax.random.normal(jax.random.key(9), params["film"]["fc2"]["w"].shape)
    t, h = cfg.context_frames, cfg.horizon
    k = jax.random.split(jax.random.key(1), 4)
    ctx = model.encode_context(params, cfg, jax.random.normal(k[0], (t, cfg.num_tokens, cfg.token_dim)),
                               jax.random.normal(k[1], (t, cfg.proprio_window, cfg.proprio_channels)))
    past, acts = jax.random.uniform(k[2], (t - 1, 4)), jax.random.uniform(k[3], (16, h, 4))
    both = jax.jit(lambda a: (candidates.rollout_candidates_plain(params, cfg, ctx, past, a),
                              candidates.rollout_candidates(params, cfg, ctx, past, a)))
    plain, fast = both(acts)
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(fast), strict=True):
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-5)


def test_fast_candidate_rollout_with_action_blocks_equals_plain():
    cfg = dataclasses.replace(config.tiny().model, action_blocks=True)
    params = model.init_params(jax.random.key(3), cfg)
    ada = params["blocks"]["ada"]
    ada_w = 0.3 * jax.random.normal(jax.random.key(4), ada["w"].shape)
    params["blocks"] = {**params["blocks"], "ada": {**ada, "w": ada_w}}
    t, h = cfg.context_frames, cfg.horizon
    k = jax.random.split(jax.random.key(1), 4)
    ctx = model.encode_context(params, cfg, jax.random.normal(k[0], (t, cfg.num_tokens, cfg.token_dim)),
                               jax.random.normal(k[1], (t, cfg.proprio_window, cfg.proprio_channels)))
    past, acts = jax.random.uniform(k[2], (t - 1, 4)), jax.random.uniform(k[3], (16, h, 4))
    both = jax.jit(lambda a: (candidates.rollout_candidates_plain(params, cfg, ctx, past, a),
                              candidates.rollout_candidates(params, cfg, ctx, past, a)))
    plain, fast = both(acts)
    assert float(jnp.std(plain.tokens[:, 0], axis=0).mean()) > 1e-3  # the candidates' actions matter
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(fast), strict=True):
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-5)


def test_fast_rollout_with_resampler_equals_plain():
    cfg = dataclasses.replace(config.tiny().model, num_tokens=8, resampler_latents=2)
    params = jax.jit(model.init_params, static_argnums=1)(jax.random.key(0), cfg)
    t, h = cfg.context_frames, cfg.horizon
    k = jax.random.split(jax.random.key(2), 3)
    ctx = model.encode_context(params, cfg, jax.random.normal(k[0], (t, 8, cfg.token_dim)),
                               jnp.zeros((t, cfg.proprio_window, cfg.proprio_channels)))
    past, acts = jax.random.uniform(k[1], (t - 1, 4)), jax.random.uniform(k[2], (4, h, 4))
    both = jax.jit(lambda a: (candidates.rollout_candidates_plain(params, cfg, ctx, past, a).tokens,
                              candidates.rollout_candidates(params, cfg, ctx, past, a).tokens))
    plain, fast = both(acts)
    np.testing.assert_allclose(plain, fast, atol=2e-5, rtol=1e-5)


def test_batched_world_model_planner_runs_and_matches_plain(tiny_cfg, tiny_params):
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    pcfg = plan.PlannerConfig(num_candidates=16, iterations=2)
    b, t = 3, cfg.context_frames
    k = jax.random.split(jax.random.key(3), 4)
    tokens = jax.random.normal(k[0], (b, t, cfg.num_tokens, cfg.token_dim))
    proprio = jax.random.normal(k[1], (b, t, cfg.proprio_window, cfg.proprio_channels))
    past = jnp.zeros((b, t - 1, 4))
    ctx = jax.vmap(lambda a, p, c: planner_model.model_context(params, cfg, a, p, c))(tokens, proprio, past)
    goals = jax.random.normal(k[2], (b, cfg.num_tokens, cfg.token_dim))
    keys = jax.random.split(k[3], b)
    fast = planner_model.make_batched_planner(cfg, pcfg, fast=True)(params, ctx, goals, keys, 1.0)
    plain = planner_model.make_batched_planner(cfg, pcfg, fast=False)(params, ctx, goals, keys, 1.0)
    assert fast.actions.shape == (b, 8, 4)
    np.testing.assert_allclose(fast.actions, plain.actions, atol=1e-4)
    # Warm start from the shifted previous plans changes the search's starting point.
    warm = jax.vmap(lambda r: plan.shift_plan(r, pcfg, 0.4))(fast.rates)
    again = planner_model.make_batched_planner(cfg, pcfg)(params, ctx, goals, keys, 1.0, warm)
    assert again.actions.shape == (b, 8, 4) and not np.allclose(again.actions, fast.actions)
    with pytest.raises(ValueError, match="planner horizon 3 != model horizon 8"):
        planner_model.make_batched_planner(cfg, plan.PlannerConfig(step_durations_s=(0.1, 0.1, 0.1)))


def test_rollout_steps_ends_in_the_planners_endpoint(tiny_cfg, tiny_params):
    """The fidelity benchmark scores every horizon step with ``rollout_steps``: its last step is exactly what
    the planner's ``world_model_rollout`` scores, and the steps before it are other (earlier) views."""
    cfg, params = tiny_cfg.model, tiny_params["full"]
    t = cfg.context_frames
    k = jax.random.split(jax.random.key(4), 3)
    ctx = planner_model.model_context(params, cfg, jax.random.normal(k[0], (t, cfg.num_tokens, cfg.token_dim)),
                                      jax.random.normal(k[1], (t, cfg.proprio_window, cfg.proprio_channels)),
                                      jnp.zeros((t - 1, 4)))
    acts = jax.random.uniform(k[2], (5, cfg.horizon, 4))
    tokens, risk = jax.jit(planner_model.rollout_steps(params, cfg))(ctx, acts)
    end = jax.jit(planner_model.world_model_rollout(params, cfg))(ctx, acts)
    assert tokens.shape == (5, cfg.horizon, cfg.num_tokens, cfg.token_dim) and risk.shape == (5, cfg.horizon)
    np.testing.assert_array_equal(tokens[:, -1], end.final_tokens)
    np.testing.assert_array_equal(risk, end.risk)
    assert np.abs(tokens[:, 0] - tokens[:, -1]).max() > 1e-3


def test_flop_counts_by_hand(tiny_cfg):
    from feelwm_jax.bench.model import candidate_step_flops

    cfg = tiny_cfg.model  # T=4, N=S=4, E=16, D=32, MLP 128, 2 layers
    rows = 16
    layer = 2 * rows * (4 * 32 * 32 + 2 * 32 * 128) + 4 * rows * rows * 32
    # The last layer: keys and values of all 16 rows, queries, output and MLP of the current frame's 4.
    last = 2 * rows * 2 * 32 * 32 + 2 * 4 * (2 * 32 * 32 + 2 * 32 * 128) + 4 * 4 * rows * 32
    plain = layer + last + 2 * 4 * 4 * 16 * 32 + 2 * 4 * 32 * 16
    assert candidate_step_flops(cfg, fast=False) == plain
    fast = candidate_step_flops(cfg, fast=True)
    assert 0.5 * plain < fast < 0.9 * plain  # the shared context frames of the first steps are not counted
