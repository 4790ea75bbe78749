"""The training batch: the one interface between data sources and the trainer.

Layout for T context frames and H future steps (frames indexed 0 .. T+H-1, the present is T-1):
``actions[i]`` is the body-frame pose change from frame i to frame i+1, so step h (0-based)
predicts frame T+h from frames h .. h+T-1 and their actions; ``targets[h]``, ``labels[h]`` and
``valid[h]`` belong to that step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from feelwm_jax.config import ModelConfig
from feelwm_jax.schema import ACTION_DIM


class Views(NamedTuple):
    """Counterfactual samples (``data.counterfactual``): recorded context, other future actions, the view the
    camera would have had at their kinematic endpoint. C samples, independent of the batch's B."""

    tokens: jax.Array  # [C, T+H, N, E] recorded frames (the rollout is autoregressive: only the T context frames count)
    proprio: jax.Array  # [C, T+H, W, C] standardized proprio windows (likewise)
    actions: jax.Array  # [C, T+H-1, 4] the recorded past actions, then the candidate's H future actions
    end_tokens: jax.Array  # [C, N, E] the encoded view at the candidate's kinematic endpoint
    # With a risk pool (``feelwm build-views --risk-candidates``), else None: per future step, whether the
    # candidate's kinematic path has met a hazard within the label interval (``sim.obstacles``), and which
    # samples carry a rendered view (risk-only samples have zero end_tokens, excluded from the visual loss).
    labels: jax.Array | None = None  # [C, H]
    has_view: jax.Array | None = None  # [C]


class Batch(NamedTuple):
    tokens: jax.Array  # [B, T+H, N, E] frozen-encoder patch tokens of every frame
    proprio: jax.Array  # [B, T+H, W, C] causal proprio window ending at each frame (standardized)
    actions: jax.Array  # [B, T+H-1, 4] (dx, dy, dpsi, dt) between consecutive frames
    targets: jax.Array  # [B, H, P] z-scored physical target channels at each future frame
    labels: jax.Array  # [B, H] 1.0 where the step is unsafe (failure ahead), else 0.0
    valid: jax.Array  # [B, H] 1.0 for real steps, 0.0 past the episode's end
    views: Views | None = None  # counterfactual endpoint views (TrainConfig.counterfactual_weight), or none


def expected_shapes(cfg: ModelConfig, batch_size: int) -> dict[str, tuple[int, ...]]:
    t, h = cfg.context_frames, cfg.horizon
    return {
        "tokens": (batch_size, t + h, cfg.num_tokens, cfg.token_dim),
        "proprio": (batch_size, t + h, cfg.proprio_window, cfg.proprio_channels),
        "actions": (batch_size, t + h - 1, ACTION_DIM),
        "targets": (batch_size, h, cfg.num_targets),
        "labels": (batch_size, h),
        "valid": (batch_size, h),
    }


def check_batch(batch: Batch, cfg: ModelConfig) -> None:
    """Raise ValueError naming the expected shape of every field that does not match.

    Works on concrete arrays and on tracers (shapes are static), so jitted steps call it too.
    """
    if not isinstance(batch, Batch):
        raise ValueError(f"expected a feelwm_jax.batch.Batch, got {type(batch).__name__}")
    if batch.tokens.ndim != 4:
        raise ValueError(f"tokens must be [B, T+H, N, E], got shape {tuple(batch.tokens.shape)}")
    want = expected_shapes(cfg, batch.tokens.shape[0])
    errors = []
    for name, shape in want.items():
        arr = getattr(batch, name)
        if tuple(arr.shape) != shape:
            errors.append(f"{name}: expected shape {shape}, got {tuple(arr.shape)}")
        elif not jnp.issubdtype(arr.dtype, jnp.floating):
            errors.append(f"{name}: expected a floating dtype, got {arr.dtype}")
    if batch.views is not None:
        c = batch.views.tokens.shape[0]
        want_views = {**{k: (c,) + v[1:] for k, v in want.items() if k in ("tokens", "proprio", "actions")},
                      "end_tokens": (c, cfg.num_tokens, cfg.token_dim)}
        if batch.views.labels is not None:
            want_views.update(labels=(c, cfg.horizon), has_view=(c,))
        for name, shape in want_views.items():
            got = getattr(batch.views, name)
            if got is None or tuple(got.shape) != shape:
                errors.append(f"views.{name}: expected shape {shape}, got {None if got is None else tuple(got.shape)}")
    if errors:
        raise ValueError("bad batch for this model config:\n  " + "\n  ".join(errors))
