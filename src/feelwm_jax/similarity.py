"""How close a predicted view is to the goal view: the planner's goal term, also what the encoders are fitted
and benchmarked for. Pure functions on token arrays: final_tokens [K, N, E], goal_tokens [N, E] -> [K]."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-8


def goal_similarity(final_tokens: jax.Array, goal_tokens: jax.Array) -> jax.Array:
    """Mean per-patch cosine similarity. final_tokens [K, N, E], goal_tokens [N, E] -> [K]."""
    dot = jnp.sum(final_tokens * goal_tokens[None], axis=-1)
    norms = jnp.linalg.norm(final_tokens, axis=-1) * jnp.linalg.norm(goal_tokens, axis=-1)[None]
    return jnp.mean(dot / jnp.maximum(norms, _EPS), axis=-1)


# The goal term. "cosine": the paper's mean per-patch cosine. "neg_l1" / "neg_l2": minus the mean absolute /
# squared difference of layer-normed tokens (V-JEPA 2-AC uses L1 on layer-normed tokens, DINO-WM MSE).
# Masking patches that never change is no option here: a patch that is the same for every candidate adds
# the same value to each, which the standardization across the pool removes exactly.
GOAL_OBJECTIVES = ("cosine", "neg_l1", "neg_l2")


def layer_norm(x: jax.Array) -> jax.Array:
    """Each token standardized over its channels, no affine parameters (the neg_l1 / neg_l2 normalisation)."""
    mu = jnp.mean(x, axis=-1, keepdims=True)
    return (x - mu) / jnp.sqrt(jnp.var(x, axis=-1, keepdims=True) + 1e-6)


def goal_distance(pred: jax.Array, target: jax.Array) -> jax.Array:
    """The neg_l1 goal term as a distance: mean |LN(pred) - LN(target)| over patches and channels.
    pred/target [..., N, E] (broadcasting) -> [...]."""
    return jnp.mean(jnp.abs(layer_norm(pred) - layer_norm(target)), axis=(-2, -1))


def goal_score(final_tokens: jax.Array, goal_tokens: jax.Array, objective: str = "cosine") -> jax.Array:
    """s_goal per candidate (higher is closer): final_tokens [K, N, E], goal_tokens [N, E] -> [K]."""
    if objective == "cosine":
        return goal_similarity(final_tokens, goal_tokens)
    if objective == "neg_l1":
        return -goal_distance(final_tokens, goal_tokens[None])
    diff = layer_norm(final_tokens) - layer_norm(goal_tokens)[None]
    if objective == "neg_l2":
        return -jnp.mean(diff * diff, axis=(-2, -1))
    raise ValueError(f"goal objective must be one of {GOAL_OBJECTIVES}, got {objective!r}")
