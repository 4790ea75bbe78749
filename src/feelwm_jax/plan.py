"""Vectorized cross-entropy-method planning with the separable score (paper Eq. 6).

    S = z(s_goal) - lambda_fail * z(r_fail)

z standardizes across the candidate pool (the risk's spread floored at ``PlannerConfig.risk_std_floor``,
ours: see ``combine``); s_goal is the mean per-patch cosine similarity between
the predicted tokens at the rollout endpoint and the goal tokens; r_fail is the mean predicted
failure probability over the rollout. The planner searches per-step *rates* (dx/dt, dy/dt,
dpsi/dt) under a fixed step-duration schedule; a candidate's pose changes are rates x dt.

The world model enters as a function (as mctx takes ``recurrent_fn``):
``rollout_fn(model_ctx, actions [K, H, 4]) -> Rollout(final_tokens [K, N, E], risk [K, H] | None)``.
``plan`` is unbatched (one robot); ``jax.vmap`` it over environments, or use ``plan_batch`` with a
rollout that takes every robot's candidates in one call. Shapes: B robots, K candidates, H horizon,
I iterations, N patches, E token dim.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.config import PLANNER_STEP_DURATIONS_S
from feelwm_jax.similarity import GOAL_OBJECTIVES, goal_score

_EPS = 1e-8


@dataclass(frozen=True)
class PlannerConfig:
    num_candidates: int = 64  # K per iteration (paper, simulation)
    iterations: int = 2  # I (paper)
    elite_fraction: float = 0.1  # top 10 % (paper)
    step_durations_s: tuple[float, ...] = PLANNER_STEP_DURATIONS_S  # 8 steps spanning 3.4 s (paper)
    # Rate limits (dx/dt [m/s], dy/dt [m/s], dpsi/dt [rad/s]): a Husky-class skid steer.
    rate_low: tuple[float, float, float] = (-0.2, -0.05, -1.0)
    rate_high: tuple[float, float, float] = (1.0, 0.05, 1.0)
    prior_mean: tuple[float, float, float] = (0.5, 0.0, 0.0)  # action prior at the first iteration
    prior_std: tuple[float, float, float] = (0.4, 0.02, 0.5)
    min_std: tuple[float, float, float] = (0.02, 0.005, 0.02)  # std floor
    # The goal term s_goal: see GOAL_OBJECTIVES. Departure from the paper ("cosine"): minus the mean absolute
    # difference of layer-normed tokens (V-JEPA 2-AC's). Measured (README, "Method choices"): the true-view oracle
    # with it reached park's goal in 10 / 10 episodes (cosine 7 / 10) and progressed 95.0 / 92.7 % on forest /
    # hill (cosine 67.9 / 89.8 %); the goal-signal bench chose arcs as well or better on every route.
    goal_objective: str = "neg_l1"
    # Floor of the risk term's spread in z(r_fail) (ours; 0 = the paper's plain z-score): see ``combine``.
    # Measured (README, "Method choices"): on park, where every candidate is safe, the plain z-score let
    # risk noise of ~1e-3 steer the plan ~0.3 rad left of what the goal term chose (closed loop progress
    # 23 %); with 0.02 the planner follows the goal term (95 %, 4 episodes). One value tried.
    risk_std_floor: float = 0.02
    # Correlation time (s) of the sampling noise along the horizon (AR(1) with rho = exp(-dt / tau) per step);
    # 0: independent per step. One value for all three rates, or one per rate (dx/dt, dy/dt, dpsi/dt).
    # See sampling_noise.
    noise_correlation_s: float | tuple[float, float, float] = 0.0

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
        taus = self.correlation_times
        if len(taus) != 3 or min(taus) < 0:
            raise ValueError(f"noise_correlation_s must be >= 0 (one value, or one per rate), "
                             f"got {self.noise_correlation_s}")
        if self.risk_std_floor < 0:
            raise ValueError(f"risk_std_floor must be >= 0, got {self.risk_std_floor}")
        if self.goal_objective not in GOAL_OBJECTIVES:
            raise ValueError(f"goal_objective must be one of {GOAL_OBJECTIVES}, got {self.goal_objective!r}")

    @property
    def correlation_times(self) -> tuple[float, ...]:
        """The sampling-noise correlation time of each rate (dx/dt, dy/dt, dpsi/dt)."""
        tau = self.noise_correlation_s
        return tuple(float(t) for t in tau) if isinstance(tau, tuple | list) else (float(tau),) * 3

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
    goal_spread: jax.Array  # [I] std of s_goal over the candidates (what the z-score divides by)
    # [I] std of r_fail over the candidates (zeros for a goal-only model): below PlannerConfig.risk_std_floor
    # the risk term is damped, above it the risk weighs as much as the goal
    risk_spread: jax.Array


def standardize(x: jax.Array, std_floor: float = 0.0) -> jax.Array:
    """(x - mean) / max(std, std_floor) across the pool, ignoring NaNs; all-equal pools map to 0."""
    mean = jnp.nanmean(x)
    std = jnp.maximum(jnp.nanstd(x), std_floor)
    return jnp.where(std > _EPS, (x - mean) / jnp.maximum(std, _EPS), 0.0)


def combine(s_goal: jax.Array, r_fail: jax.Array | None, lambda_fail, risk_std_floor: float = 0.0) -> jax.Array:
    """S = z(s_goal) - lambda_fail z(r_fail); goal-only when r_fail is None. [K] -> [K].

    ``risk_std_floor`` (ours): z(r_fail) divides by max(std, floor). The plain z-score gives the risk term
    unit spread whatever its size, so where every candidate is safe (predicted risks within ~1e-3 of each
    other) the head's noise weighs as much as the goal; with a floor, risk differences well below it
    fade out and larger ones are standardized as in the paper."""
    if r_fail is None:
        return standardize(s_goal)
    return standardize(s_goal) - lambda_fail * standardize(r_fail, risk_std_floor)


def score(final_tokens, risk, goal_tokens, lambda_fail, objective: str = "cosine", risk_std_floor: float = 0.0
          ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Separable score per candidate -> (score [K], s_goal [K], r_fail [K]; zeros when goal-only)."""
    s_goal = goal_score(final_tokens, goal_tokens, objective)
    r_fail = None if risk is None else jnp.mean(risk, axis=-1)
    s = combine(s_goal, r_fail, lambda_fail, risk_std_floor)
    return s, s_goal, jnp.zeros_like(s_goal) if r_fail is None else r_fail


def shift_plan(rates: jax.Array, cfg: PlannerConfig, elapsed_s) -> jax.Array:
    """Warm start: the previous plan's rates [H, 3] moved ``elapsed_s`` seconds forward in time.

    Each new step takes the old rate at its (shifted) midpoint; beyond the old horizon the
    action prior fills in. ``elapsed_s`` may be traced (a per-world plan age inside the closed loop).
    """
    durations = jnp.asarray(cfg.step_durations_s, jnp.float32)
    ends = jnp.cumsum(durations)
    mids = ends - durations / 2 + elapsed_s
    idx = jnp.searchsorted(ends, mids, side="right")
    prior = jnp.broadcast_to(jnp.asarray(cfg.prior_mean, rates.dtype), rates.shape)
    inside = (idx < len(cfg.step_durations_s))[:, None]
    return jnp.where(inside, rates[jnp.minimum(idx, len(cfg.step_durations_s) - 1)], prior)


def to_actions(rates: jax.Array, cfg: PlannerConfig) -> jax.Array:
    """Rates [..., H, 3] -> pose-change actions [..., H, 4] = (rate x dt, dt)."""
    dt = jnp.asarray(cfg.step_durations_s, rates.dtype)
    dt = jnp.broadcast_to(dt[:, None], rates.shape[:-1] + (1,))
    return jnp.concatenate([rates * dt, dt], axis=-1)


def sampling_noise(key, cfg: PlannerConfig) -> jax.Array:
    """The unit-variance draws of every iteration [I, K, H, 3] (exposed for parity checks).

    Independent per step, or (``noise_correlation_s`` = tau > 0) an AR(1) sequence along the horizon,
    eps_h = rho_h eps_{h-1} + sqrt(1 - rho_h^2) xi_h with rho_h = exp(-dt_h / tau): each candidate is then
    a smooth sequence rather than 8 unrelated rates. With the horizon's steps lasting 0.1 ... 1.0 s, the
    endpoint hardly depends on the first 0.1 s steps, so with independent noise the steps that are
    executed before the next replan are what the score selects least."""
    xi = jax.random.normal(key, (cfg.iterations, cfg.num_candidates, cfg.horizon, 3))
    if max(cfg.correlation_times) <= 0:
        return xi
    filters = np.stack([ar1_filter(cfg, tau) for tau in cfg.correlation_times], -1)  # [H, H, 3]
    return jnp.einsum("hjc,ikjc->ikhc", jnp.asarray(filters, xi.dtype), xi)


def planner_prior_actions(key, actions: jax.Array, context_frames: int,
                          planner: PlannerConfig | None = None) -> jax.Array:
    """``actions`` [B, T+H-1, 4] with the H future steps redrawn as the planner's first CEM iteration draws its
    candidates (rates ~ N(prior_mean, prior_std), clipped to the rate limits, independent per step) and
    applied over each step's own recorded duration; the context's past actions are kept."""
    planner = planner or PlannerConfig()
    future = actions[:, context_frames - 1:]
    mean, std = jnp.asarray(planner.prior_mean), jnp.asarray(planner.prior_std)
    rates = mean + std * jax.random.normal(key, future.shape[:-1] + (3,))
    rates = jnp.clip(rates, jnp.asarray(planner.rate_low), jnp.asarray(planner.rate_high))
    dt = future[..., 3:]
    return jnp.concatenate([actions[:, :context_frames - 1], jnp.concatenate([rates * dt, dt], -1)], axis=1)


def ar1_filter(cfg: PlannerConfig, tau: float | None = None) -> np.ndarray:
    """The AR(1) recursion of ``sampling_noise`` as a lower-triangular map [H, H] from independent draws:
    eps = A xi, A[h, j] = sqrt(1 - rho_j^2) prod_{j < k <= h} rho_k (rho_0 = 0: eps_0 = xi_0).
    ``tau``: the correlation time (default: the first rate's); tau = 0 gives the identity."""
    tau = cfg.correlation_times[0] if tau is None else tau
    if tau <= 0:
        return np.eye(len(cfg.step_durations_s))
    rho = np.exp(-np.asarray(cfg.step_durations_s, np.float64) / tau)
    rho[0] = 0.0
    h = len(rho)
    a = np.zeros((h, h))
    for i in range(h):
        for j in range(i + 1):
            a[i, j] = np.sqrt(1.0 - rho[j] ** 2) * np.prod(rho[j + 1:i + 1])
    return a


def plan_batch(
    rollout_fn: Callable[[Any, jax.Array], Rollout],
    model_ctx: Any,
    goal_tokens: jax.Array,
    keys,
    lambda_fail,
    cfg: PlannerConfig,
    init_mean: jax.Array | None = None,
) -> Plan:
    """CEM for B robots at once, with a batched ``rollout_fn(model_ctx, actions [B, K, H, 4]) ->
    Rollout(final_tokens [B, K, N, E], risk [B, K, H] | None)``: one call per iteration for all robots'
    candidates (what a renderer with a fixed world count needs: the true-view oracle). The CEM itself
    is per robot (vmapped). ``lambda_fail`` is traced: changing it does not recompile.

    goal_tokens [B, N, E]; keys [B]; init_mean [B, H, 3] warm-start rates (see ``shift_plan``), else the
    prior. Returns a Plan with a leading B axis. Deterministic given ``keys``. NaN scores rank last.
    """
    if goal_tokens.ndim != 3:
        raise ValueError(f"goal tokens must be [B, N, E], got shape {tuple(goal_tokens.shape)}")
    b, h, m = goal_tokens.shape[0], cfg.horizon, cfg.num_elites
    low, high = jnp.asarray(cfg.rate_low), jnp.asarray(cfg.rate_high)
    floor = jnp.asarray(cfg.min_std)
    mean0 = jnp.broadcast_to(jnp.asarray(cfg.prior_mean), (b, h, 3)) if init_mean is None else init_mean
    if mean0.shape != (b, h, 3):
        raise ValueError(f"init_mean must be [B, H, 3] = {(b, h, 3)}, got {mean0.shape}")
    std0 = jnp.broadcast_to(jnp.asarray(cfg.prior_std), (b, h, 3))

    def refit(rates, final_tokens, risk, goal):  # one robot: rates [K, H, 3]
        s, s_goal, r_fail = score(final_tokens, risk, goal, lambda_fail, cfg.goal_objective, cfg.risk_std_floor)
        is_nan = jnp.isnan(s)
        top, idx = jax.lax.top_k(jnp.where(is_nan, -jnp.inf, s), m)
        elites = rates[idx]  # [M, H, 3]
        mean = jnp.mean(elites, axis=0)
        std = jnp.maximum(jnp.std(elites, axis=0), floor)
        return mean, std, (top, s_goal[idx], r_fail[idx], jnp.mean(is_nan.astype(jnp.float32)), jnp.std(s_goal),
                           jnp.std(r_fail))

    def iteration(carry, noise):  # noise [B, K, H, 3]
        mean, std = carry
        rates = jnp.clip(mean[:, None] + std[:, None] * noise, low, high)  # [B, K, H, 3]
        out = rollout_fn(model_ctx, to_actions(rates, cfg))
        if out.final_tokens.shape[2:] != goal_tokens.shape[1:]:
            raise ValueError(
                f"goal tokens must match the predicted tokens [N, E] = {out.final_tokens.shape[2:]}, "
                f"got {tuple(goal_tokens.shape[1:])}"
            )
        mean, std, info = jax.vmap(refit)(rates, out.final_tokens, out.risk, goal_tokens)
        return (mean, std), (mean, std, *info)

    noise = jnp.moveaxis(jax.vmap(lambda k: sampling_noise(k, cfg))(keys), 1, 0)  # [I, B, K, H, 3]
    _, per_iter = jax.lax.scan(iteration, (mean0, std0), noise)
    means, stds, *info = (jnp.moveaxis(x, 0, 1) for x in per_iter)  # [B, I, ...]
    final = means[:, -1]  # the mean of the final elite set
    return Plan(to_actions(final, cfg), final, means, stds, *info)


def plan(
    rollout_fn: Callable[[Any, jax.Array], Rollout],
    model_ctx: Any,
    goal_tokens: jax.Array,
    key,
    lambda_fail,
    cfg: PlannerConfig,
    init_mean: jax.Array | None = None,
) -> Plan:
    """CEM for one robot (``plan_batch`` with one robot): ``rollout_fn(model_ctx, actions [K, H, 4]) ->
    Rollout(final_tokens [K, N, E], risk [K, H] | None)``; goal_tokens [N, E]; init_mean [H, 3] warm-start
    rates, else the prior. Deterministic given ``key``; ``jax.vmap`` it over environments."""
    if goal_tokens.ndim != 2:
        raise ValueError(f"goal tokens must be [N, E], got shape {tuple(goal_tokens.shape)}")
    one = lambda x: jnp.asarray(x)[None]
    out = plan_batch(jax.vmap(rollout_fn), jax.tree.map(one, model_ctx), goal_tokens[None], key[None], lambda_fail,
                     cfg, None if init_mean is None else init_mean[None])
    return jax.tree.map(lambda x: x[0], out)
