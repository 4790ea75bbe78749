"""The world model as the planner's ``rollout_fn``: the adapter between ``model`` / ``candidates`` and the CEM
in ``plan``, which knows nothing of the model."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax

from feelwm_jax import candidates as cand
from feelwm_jax.config import ModelConfig
from feelwm_jax.model import Context, encode_context
from feelwm_jax.plan import PlannerConfig, Rollout, plan_batch


class ModelContext(NamedTuple):
    """What one robot's planner needs from the world model: encoded context and past actions."""

    context: Context  # tokens [T, N, E], cond [T, Pe] | None
    past_actions: jax.Array  # [T-1, 4] between the context frames


def model_context(params, cfg: ModelConfig, tokens, proprio, past_actions) -> ModelContext:
    """Encode the context once per replan: tokens [T, N, E], proprio [T, W, C] | None, past [T-1, 4]."""
    return ModelContext(encode_context(params, cfg, tokens, proprio), past_actions)


def rollout_steps(params, cfg: ModelConfig, fast: bool = True) -> Callable:
    """``(ctx, actions [K, H, 4]) -> (tokens [K, H, N, E] after every horizon step, risk [K, H] | None)``:
    the rollout the planner scores, with its intermediate steps (the fidelity benchmark scores them too)."""
    fn = cand.rollout_candidates if fast else cand.rollout_candidates_plain

    def steps_fn(ctx: ModelContext, actions: jax.Array):
        out = fn(params, cfg, ctx.context, ctx.past_actions, actions)
        return out.tokens, None if out.risk_logit is None else jax.nn.sigmoid(out.risk_logit)

    return steps_fn


def world_model_rollout(params, cfg: ModelConfig, fast: bool = True) -> Callable[[ModelContext, jax.Array], Rollout]:
    """The Feel-WM rollout as a planner ``rollout_fn`` (exact shared-prefix path when ``fast``): the goal term
    reads the endpoint's tokens."""
    steps_fn = rollout_steps(params, cfg, fast)

    def rollout_fn(ctx: ModelContext, actions: jax.Array) -> Rollout:
        tokens, risk = steps_fn(ctx, actions)
        return Rollout(tokens[:, -1], risk)

    return rollout_fn


def check_planner_matches_model(pcfg: PlannerConfig, mcfg: ModelConfig) -> None:
    if pcfg.horizon != mcfg.horizon:
        raise ValueError(f"planner horizon {pcfg.horizon} != model horizon {mcfg.horizon}")


def make_batched_planner(model_cfg: ModelConfig, cfg: PlannerConfig, fast: bool = True) -> Callable:
    """Jitted ``planner(params, model_ctx [B...], goal_tokens [B, N, E], keys [B], lambda_fail,
    init_mean=None | [B, H, 3]) -> Plan [B...]``: one CEM per robot, all robots in one compiled
    program; ``lambda_fail`` is a runtime scalar; ``init_mean`` warm-starts (see ``shift_plan``)."""
    check_planner_matches_model(cfg, model_cfg)

    def planner(params, ctx, goal, keys, lambda_fail, init_mean=None):
        rollout_fn = jax.vmap(world_model_rollout(params, model_cfg, fast))
        return plan_batch(rollout_fn, ctx, goal, keys, lambda_fail, cfg, init_mean)

    return jax.jit(planner)
