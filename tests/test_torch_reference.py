"""The PyTorch reference the planner benchmark times must compute what the JAX model computes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from feelwm_jax import model, plan, planner_model, similarity
from feelwm_jax.bench.torch_reference import TorchFeelWM, cem_plan

torch.set_grad_enabled(False)


def _t(x):
    return torch.from_numpy(np.array(x, np.float32))


def _params(cfg):
    params = jax.jit(model.init_params, static_argnums=1)(jax.random.key(0), cfg)
    params["film"]["fc2"]["w"] = 0.1 * jax.random.normal(jax.random.key(1), params["film"]["fc2"]["w"].shape)
    if cfg.action_blocks:  # zero at init: give the per-block action conditioning something to compute
        params["blocks"]["ada"]["w"] = 0.1 * jax.random.normal(jax.random.key(3), params["blocks"]["ada"]["w"].shape)
    return params


@pytest.mark.parametrize("action_input,action_blocks", [("increments", False), ("rates", False), ("increments", True)])
def test_step_and_proprio_encoder_match_jax(tiny_cfg, action_input, action_blocks):
    cfg = dataclasses.replace(tiny_cfg.model, action_input=action_input, action_blocks=action_blocks)
    params = _params(cfg)
    ref = TorchFeelWM(jax.device_get(params), cfg)
    t = cfg.context_frames
    k = jax.random.split(jax.random.key(2), 3)
    tokens = jax.random.normal(k[0], (3, t, cfg.num_tokens, cfg.token_dim))
    proprio = jax.random.normal(k[1], (3, t, cfg.proprio_window, cfg.proprio_channels))
    actions = jax.random.uniform(k[2], (3, t, 4))
    cond = jax.vmap(lambda p: model.encode_proprio(params, cfg, p))(proprio)
    np.testing.assert_allclose(ref.proprio_enc(_t(proprio.reshape(-1, *proprio.shape[2:]))).numpy(),
                               np.asarray(cond).reshape(-1, cond.shape[-1]), atol=1e-5)
    out = jax.vmap(lambda a, b, c: model.step(params, cfg, a, b, c))(tokens, cond, actions)
    nxt, prop, risk = ref.step(_t(tokens), _t(cond), _t(actions))
    np.testing.assert_allclose(nxt.numpy(), out.tokens, atol=1e-5)
    np.testing.assert_allclose(prop.numpy(), out.proprio, atol=1e-5)
    np.testing.assert_allclose(risk.numpy(), out.risk_logit, atol=1e-5)


@pytest.mark.parametrize("objective", similarity.GOAL_OBJECTIVES)
def test_cem_plan_matches_jax_plan(tiny_cfg, objective):
    cfg = tiny_cfg.model
    params = _params(cfg)
    ref = TorchFeelWM(jax.device_get(params), cfg)
    pcfg = plan.PlannerConfig(num_candidates=32, iterations=2, goal_objective=objective)
    t = cfg.context_frames
    k = jax.random.split(jax.random.key(3), 5)
    tokens = jax.random.normal(k[0], (t, cfg.num_tokens, cfg.token_dim))
    proprio = jax.random.normal(k[1], (t, cfg.proprio_window, cfg.proprio_channels))
    past = 0.1 * jax.random.uniform(k[2], (t - 1, 4))
    goal = jax.random.normal(k[3], (cfg.num_tokens, cfg.token_dim))
    ctx = planner_model.model_context(params, cfg, tokens, proprio, past)
    rollout_fn = planner_model.world_model_rollout(params, cfg)
    jax_plan = jax.jit(lambda c: plan.plan(rollout_fn, c, goal, k[4], 1.0, pcfg))(ctx)
    rates = cem_plan(ref, ref.rollout, _t(tokens), _t(proprio), _t(past), _t(goal),
                     _t(plan.sampling_noise(k[4], pcfg)), pcfg, 1.0)
    np.testing.assert_allclose(rates.numpy(), jax_plan.rates, atol=1e-4)
    assert float(jnp.std(jax_plan.rates[:, 0])) > 0  # a non-trivial plan
