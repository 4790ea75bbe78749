"""The training objective (paper Eq. 5): L = L_vis + lambda_p L_prop + lambda_c L_fail.

All terms are masked means over the batch: each masked element counts once, so samples whose
rollouts run past an episode's end (``valid``) or past H_p (physical terms) weigh less.
Shapes: B batch, H horizon, N patches, E token dim, P physical channels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from feelwm_jax.batch import Batch
from feelwm_jax.config import ModelConfig, TrainConfig
from feelwm_jax.model import StepOutput
from feelwm_jax.similarity import goal_distance

_EPS = 1e-8


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``values`` over entries where ``mask`` is 1 (0 when the mask is empty)."""
    mask = jnp.broadcast_to(mask, values.shape).astype(values.dtype)
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def visual_terms(pred: jax.Array, target: jax.Array, cosine_weight: float) -> tuple[jax.Array, jax.Array]:
    """Per patch [..., N]: the visual loss, mean squared error over E + cosine_weight * (1 - cos), and the
    cosine itself. pred/target [..., N, E]."""
    se = jnp.mean(jnp.square(pred - target), axis=-1)
    dot = jnp.sum(pred * target, axis=-1)
    norms = jnp.linalg.norm(pred, axis=-1) * jnp.linalg.norm(target, axis=-1)
    cos = dot / jnp.maximum(norms, _EPS)
    return se + cosine_weight * (1.0 - cos), cos


def visual_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, cosine_weight: float) -> jax.Array:
    """``visual_terms``' loss, averaged over patches and the masked steps. pred/target [B, H, N, E]."""
    per_patch, _ = visual_terms(pred, target, cosine_weight)  # [B, H, N]
    return masked_mean(jnp.mean(per_patch, axis=-1), mask)


def proprio_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, weights: jax.Array) -> jax.Array:
    """Channel-weighted squared error, normalised by the weight sum. pred/target [B, H, P]."""
    weights = jnp.asarray(weights, pred.dtype)
    per_step = jnp.sum(weights * jnp.square(pred - target), axis=-1) / jnp.sum(weights)
    return masked_mean(per_step, mask)


def failure_loss(logits: jax.Array, labels: jax.Array, mask: jax.Array, pos_weight) -> jax.Array:
    """Class-weighted binary cross-entropy on logits [B, H] (torch BCEWithLogits(pos_weight))."""
    bce = -(pos_weight * labels * jax.nn.log_sigmoid(logits) + (1.0 - labels) * jax.nn.log_sigmoid(-logits))
    return masked_mean(bce, mask)


def pos_weight_from_frequency(positive_fraction: float, max_weight: float = 100.0) -> float:
    """Positive-class weight n_neg / n_pos from the label frequency (capped for near-empty classes)."""
    if not 0.0 <= positive_fraction <= 1.0:
        raise ValueError(f"positive fraction must be in [0, 1], got {positive_fraction}")
    if positive_fraction == 0.0:
        return 1.0  # no positives: the weight multiplies nothing
    return float(min((1.0 - positive_fraction) / positive_fraction, max_weight))


def step_times(actions: jax.Array, context_frames: int) -> jax.Array:
    """Seconds from the present to each future frame. actions [B, T+H-1, 4] -> [B, H]."""
    return jnp.cumsum(actions[:, context_frames - 1 :, 3], axis=-1)


def physical_mask(batch: Batch, cfg: ModelConfig, physical_horizon_s: float) -> jax.Array:
    """Steps that are real and lie within H_p of the present: the shared physical-loss mask [B, H]."""
    within = step_times(batch.actions, cfg.context_frames) <= physical_horizon_s + 1e-6
    return batch.valid * within.astype(batch.valid.dtype)


def action_contrast_loss(pred_true: jax.Array, pred_other: jax.Array, target: jax.Array, mask: jax.Array,
                         temperature: float) -> tuple[jax.Array, jax.Array]:
    """Ranking loss (ours): the recorded future must be closer, in the planner's goal distance, to the rollout
    under the recorded actions than to the rollout of the same context under other actions.

    Per step: temperature * softplus((d_true - d_other) / temperature), a smooth hinge at margin 0 in the units
    of the goal distance (its gradient in d is at most 1). The recorded future plays the goal image and the two
    rollouts two candidates: this is the planner's choice, supervised where the answer is known.
    pred_* / target [B, H, N, E], mask [B, H] -> (loss, share of masked steps the recorded actions win)."""
    if temperature <= 0:
        raise ValueError(f"action contrast temperature must be positive, got {temperature}")
    d_true = goal_distance(pred_true, target)
    d_other = goal_distance(pred_other, target)
    loss = masked_mean(temperature * jax.nn.softplus((d_true - d_other) / temperature), mask)
    wins = masked_mean((d_true < d_other).astype(pred_true.dtype), mask)
    return loss, wins


def total_loss(
    outputs: StepOutput,
    batch: Batch,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    pos_weight,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The paper's objective on batched rollout outputs [B, H, ...]; returns (loss, terms)."""
    t = model_cfg.context_frames
    l_vis = visual_loss(outputs.tokens, batch.tokens[:, t:], batch.valid, train_cfg.cosine_weight)
    terms = {"vis": l_vis}
    loss = l_vis
    if model_cfg.physical_heads:
        weights = train_cfg.prop_channel_weights or (1.0,) * model_cfg.num_targets
        if len(weights) != model_cfg.num_targets:
            raise ValueError(
                f"prop_channel_weights has {len(weights)} entries, the model predicts {model_cfg.num_targets} channels"
            )
        pmask = physical_mask(batch, model_cfg, train_cfg.physical_horizon_s)
        l_prop = proprio_loss(outputs.proprio, batch.targets, pmask, jnp.array(weights, jnp.float32))
        fmask = pmask if not train_cfg.risk_horizon_s else physical_mask(batch, model_cfg, train_cfg.risk_horizon_s)
        l_fail = failure_loss(outputs.risk_logit, batch.labels, fmask, pos_weight)
        loss = loss + train_cfg.lambda_prop * l_prop + train_cfg.lambda_fail * l_fail
        terms.update(prop=l_prop, fail=l_fail)
    return loss, terms
