"""Vectorized cross-entropy-method planning with the separable score (paper Eq. 6).

    S = z(s_goal) - lambda_fail * z(r_fail)

z standardizes across the candidate pool; s_goal is the mean per-patch cosine similarity between
the predicted tokens at the rollout endpoint and the goal tokens; r_fail is the mean predicted
failure probability over the rollout. The planner searches per-step *rates* (dx/dt, dy/dt,
dpsi/dt) under a fixed step-duration schedule; a candidate's pose changes are rates x dt.

The world model enters as a function (as mctx takes ``recurrent_fn``):
``rollout_fn(model_ctx, actions [K, H, 4]) -> Rollout(final_tokens [K, N, E], risk [K, H] | None)``.
``plan`` is unbatched (one robot); ``jax.vmap`` it over environments. Shapes: K candidates,
H horizon, I iterations, N patches, E token dim.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import candidates as cand
from feelwm_jax.config import ModelConfig
from feelwm_jax.model import Context, encode_context

_EPS = 1e-8


@dataclass(frozen=True)
class PlannerConfig:
    num_candidates: int = 64  # K per iteration (paper, simulation)
    iterations: int = 2  # I (paper)
    elite_fraction: float = 0.1  # top 10 % (paper)
    # Step durations of the H-step rollout: 8 steps spanning 3.4 s (paper).
    step_durations_s: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1, 0.5, 0.5, 1.0, 1.0)
    # Rate limits (dx/dt [m/s], dy/dt [m/s], dpsi/dt [rad/s]): a Husky-class skid steer.
    rate_low: tuple[float, float, float] = (-0.2, -0.05, -1.0)
    rate_high: tuple[float, float, float] = (1.0, 0.05, 1.0)
    prior_mean: tuple[float, float, float] = (0.5, 0.0, 0.0)  # action prior at the first iteration
    prior_std: tuple[float, float, float] = (0.4, 0.02, 0.5)
    min_std: tuple[float, float, float] = (0.02, 0.005, 0.02)  # std floor

    def __post_init__(self) -> None:
        if self.num_candidates < 1:
            raise ValueError(f"num_candidates must be positive, got {self.num_candidates}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.num_elites < 1:
            raise ValueError(
                f"elite count is zero: {self.elite_fraction} x {self.num_candidates} candidates rounds to 0; "
                "raise elite_fraction or num_candidates"
            )
        if any(dt <= 0 for dt in self.step_durations_s):
            raise ValueError(f"step durations must be positive, got {self.step_durations_s}")
        if any(lo > hi for lo, hi in zip(self.rate_low, self.rate_high, strict=True)):
            raise ValueError(f"rate_low {self.rate_low} exceeds rate_high {self.rate_high}")

    @property
    def horizon(self) -> int:
        return len(self.step_durations_s)

    @property
    def num_elites(self) -> int:
        return int(round(self.elite_fraction * self.num_candidates))


class Rollout(NamedTuple):
    final_tokens: jax.Array  # [K, N, E] predicted tokens at the rollout endpoint
    risk: jax.Array | None  # [K, H] predicted failure probabilities (None: goal-only model)


class Plan(NamedTuple):
    actions: jax.Array  # [H, 4] the chosen sequence: mean of the final elites, (dx, dy, dpsi, dt)
    rates: jax.Array  # [H, 3] the same as rates
    elite_mean: jax.Array  # [I, H, 3] refit mean after each iteration
    elite_std: jax.Array  # [I, H, 3] refit std (floored) after each iteration
    elite_scores: jax.Array  # [I, M] scores of the M elites, best first
    elite_goal_similarity: jax.Array  # [I, M] their s_goal
    elite_risk: jax.Array  # [I, M] their r_fail (zeros for a goal-only model)
    nan_fraction: jax.Array  # [I] share of candidates whose score was NaN (ranked last)


def goal_similarity(final_tokens: jax.Array, goal_tokens: jax.Array) -> jax.Array:
    """Mean per-patch cosine similarity. final_tokens [K, N, E], goal_tokens [N, E] -> [K]."""
    dot = jnp.sum(final_tokens * goal_tokens[None], axis=-1)
    norms = jnp.linalg.norm(final_tokens, axis=-1) * jnp.linalg.norm(goal_tokens, axis=-1)[None]
    return jnp.mean(dot / jnp.maximum(norms, _EPS), axis=-1)


def standardize(x: jax.Array) -> jax.Array:
    """(x - mean) / std across the pool, ignoring NaNs; all-equal pools map to 0 (no preference)."""
    mean = jnp.nanmean(x)
    std = jnp.nanstd(x)
    return jnp.where(std > _EPS, (x - mean) / jnp.maximum(std, _EPS), 0.0)


def combine(s_goal: jax.Array, r_fail: jax.Array | None, lambda_fail) -> jax.Array:
    """S = z(s_goal) - lambda_fail z(r_fail); goal-only when r_fail is None. [K] -> [K]."""
    if r_fail is None:
        return standardize(s_goal)
    return standardize(s_goal) - lambda_fail * standardize(r_fail)


def score(final_tokens, risk, goal_tokens, lambda_fail) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Separable score per candidate -> (score [K], s_goal [K], r_fail [K]; zeros when goal-only)."""
    s_goal = goal_similarity(final_tokens, goal_tokens)
    r_fail = None if risk is None else jnp.mean(risk, axis=-1)
    s = combine(s_goal, r_fail, lambda_fail)
    return s, s_goal, jnp.zeros_like(s_goal) if r_fail is None else r_fail


def shift_plan(rates: jax.Array, cfg: PlannerConfig, elapsed_s: float) -> jax.Array:
    """Warm start: the previous plan's rates [H, 3] moved ``elapsed_s`` seconds forward in time.

    Each new step takes the old rate at its (shifted) midpoint; beyond the old horizon the
    action prior fills in.
    """
    durations = np.asarray(cfg.step_durations_s)
    ends = np.cumsum(durations)
    mids = ends - durations / 2 + elapsed_s
    idx = np.searchsorted(ends, mids, side="right")
    prior = jnp.broadcast_to(jnp.asarray(cfg.prior_mean, rates.dtype), rates.shape)
    inside = jnp.asarray(idx < len(durations))[:, None]
    return jnp.where(inside, rates[np.minimum(idx, len(durations) - 1)], prior)


def to_actions(rates: jax.Array, cfg: PlannerConfig) -> jax.Array:
    """Rates [..., H, 3] -> pose-change actions [..., H, 4] = (rate x dt, dt)."""
    dt = jnp.asarray(cfg.step_durations_s, rates.dtype)
    dt = jnp.broadcast_to(dt[:, None], rates.shape[:-1] + (1,))
    return jnp.concatenate([rates * dt, dt], axis=-1)


def sampling_noise(key, cfg: PlannerConfig) -> jax.Array:
    """The standard-normal draws of every iteration [I, K, H, 3] (exposed for parity checks)."""
    return jax.random.normal(key, (cfg.iterations, cfg.num_candidates, cfg.horizon, 3))


def plan(
    rollout_fn: Callable[[Any, jax.Array], Rollout],
    model_ctx: Any,
    goal_tokens: jax.Array,
    key,
    lambda_fail,
    cfg: PlannerConfig,
    init_mean: jax.Array | None = None,
) -> Plan:
    """CEM for one robot. ``lambda_fail`` is traced: changing it does not recompile.

    goal_tokens [N, E]; init_mean [H, 3] warm-start rates (see ``shift_plan``), else the prior.
    Deterministic given ``key``. NaN scores rank last.
    """
    if goal_tokens.ndim != 2:
        raise ValueError(f"goal tokens must be [N, E], got shape {tuple(goal_tokens.shape)}")
    h, m = cfg.horizon, cfg.num_elites
    low, high = jnp.asarray(cfg.rate_low), jnp.asarray(cfg.rate_high)
    floor = jnp.asarray(cfg.min_std)
    mean0 = jnp.broadcast_to(jnp.asarray(cfg.prior_mean), (h, 3)) if init_mean is None else init_mean
    if mean0.shape != (h, 3):
        raise ValueError(f"init_mean must be [H, 3] = {(h, 3)}, got {mean0.shape}")
    std0 = jnp.broadcast_to(jnp.asarray(cfg.prior_std), (h, 3))

    def iteration(carry, noise):
        mean, std = carry
        rates = jnp.clip(mean[None] + std[None] * noise, low, high)  # [K, H, 3]
        out = rollout_fn(model_ctx, to_actions(rates, cfg))
        if out.final_tokens.shape[1:] != goal_tokens.shape:
            raise ValueError(
                f"goal tokens must match the predicted tokens [N, E] = {out.final_tokens.shape[1:]}, "
                f"got {tuple(goal_tokens.shape)}"
            )
        s, s_goal, r_fail = score(out.final_tokens, out.risk, goal_tokens, lambda_fail)
        is_nan = jnp.isnan(s)
        top, idx = jax.lax.top_k(jnp.where(is_nan, -jnp.inf, s), m)
        elites = rates[idx]  # [M, H, 3]
        mean = jnp.mean(elites, axis=0)
        std = jnp.maximum(jnp.std(elites, axis=0), floor)
        info = (mean, std, top, s_goal[idx], r_fail[idx], jnp.mean(is_nan.astype(jnp.float32)))
        return (mean, std), info

    _, (means, stds, tops, goals, risks, nans) = jax.lax.scan(
        iteration, (mean0, std0), sampling_noise(key, cfg)
    )
    final = means[-1]  # the mean of the final elite set
    return Plan(to_actions(final, cfg), final, means, stds, tops, goals, risks, nans)


# ----------------------------------------------------------------------------------------------
# The world model as a rollout_fn


class ModelContext(NamedTuple):
    """What one robot's planner needs from the world model: encoded context and past actions."""

    context: Context  # tokens [T, N, E], cond [T, Pe] | None
    past_actions: jax.Array  # [T-1, 4] between the context frames


def model_context(params, cfg: ModelConfig, tokens, proprio, past_actions) -> ModelContext:
    """Encode the context once per replan: tokens [T, N, E], proprio [T, W, C] | None, past [T-1, 4]."""
    return ModelContext(encode_context(params, cfg, tokens, proprio), past_actions)


def world_model_rollout(params, cfg: ModelConfig, fast: bool = True) -> Callable[[ModelContext, jax.Array], Rollout]:
    """The Feel-WM rollout as a planner ``rollout_fn`` (exact shared-prefix path when ``fast``)."""
    fn = cand.rollout_candidates if fast else cand.rollout_candidates_plain

    def rollout_fn(ctx: ModelContext, actions: jax.Array) -> Rollout:
        out = fn(params, cfg, ctx.context, ctx.past_actions, actions)
        risk = None if out.risk_logit is None else jax.nn.sigmoid(out.risk_logit)
        return Rollout(out.tokens[:, -1], risk)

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
        rollout_fn = world_model_rollout(params, model_cfg, fast)
        one = lambda c, g, k, m: plan(rollout_fn, c, g, k, lambda_fail, cfg, init_mean=m)
        return jax.vmap(one)(ctx, goal, keys, init_mean)

    return jax.jit(planner)
