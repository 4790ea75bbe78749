"""The Feel-WM world model as pure functions over a parameter pytree.

Shapes (unbatched; vmap over batch or candidates outside): T context frames, N patch tokens per
frame, E encoder token dim, D model width, S tokens per frame inside the transformer (N, or M
latents with the perceiver resampler), W proprio window samples, C proprio channels, Pe proprio
embedding dim, P physical target channels, H rollout horizon.

One ``step`` maps a window of T frames (tokens, proprio conditioning, actions) to the next frame's
tokens, physical features and a failure logit. ``unroll`` scans it over H steps, sliding the
window: teacher-forced training, scheduled sampling and the planner's rollout are that one scan.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from feelwm_jax import nn
from feelwm_jax.config import ModelConfig
from feelwm_jax.schema import ACTION_DIM

Params = dict


class StepOutput(NamedTuple):
    tokens: jax.Array  # [N, E] predicted next-frame tokens
    proprio: jax.Array | None  # [P] predicted physical features (None without physical heads)
    risk_logit: jax.Array | None  # [] failure logit of this step (None without physical heads)


class Context(NamedTuple):
    """What the rollout starts from: the last T frames and their proprio conditioning."""

    tokens: jax.Array  # [T, N, E]
    cond: jax.Array | None  # [T, Pe] proprio embeddings (None without proprio input)


# ----------------------------------------------------------------------------------------------
# Parameters


def init_params(key, cfg: ModelConfig) -> Params:
    """All parameters of the model; which subtrees exist follows the variant flags."""
    return nn.materialize(key, param_spec(cfg))


def param_spec(cfg: ModelConfig) -> Params:
    """Shapes and initialisers of every parameter (``nn.Init`` leaves)."""
    d, e = cfg.width, cfg.token_dim
    spec: Params = {
        "film": nn.init_film(cfg.cond_dim, e, cfg.film_hidden),
        "in_proj": nn.init_dense(e, d),
        "emb_spatial": nn.normal((cfg.num_tokens, d)),
        "emb_temporal": nn.normal((cfg.context_frames, d)),
        "blocks": nn.stack(_block_spec(cfg), cfg.depth),  # scanned layers, stacked on axis 0
        "final_norm": nn.init_layernorm(d),
        "head_visual": {"norm": nn.init_layernorm(d), "out": nn.init_dense(d, e)},
    }
    if cfg.proprio_input:
        spec["proprio_enc"] = _proprio_encoder_spec(cfg)
        # Predicted physical features re-enter the conditioning input through this projection.
        spec["feedback"] = nn.init_dense(cfg.num_targets, cfg.proprio_embed_dim)
    if cfg.physical_heads:
        for name, out in (("head_proprio", cfg.num_targets), ("head_risk", 1)):
            spec[name] = {"norm": nn.init_layernorm(d), "mlp": nn.init_mlp(cfg.head_input_dim, cfg.head_hidden, out)}
    if cfg.action_blocks:
        # Rates and increments are both O(1) inputs; fan-in init keeps the embedding O(1) too.
        spec["action_embed"] = {
            "fc1": nn.init_dense(_BLOCK_ACTION_FEATURES, d, std=1.0 / _BLOCK_ACTION_FEATURES**0.5),
            "fc2": nn.init_dense(d, d),
        }
    if cfg.resampler_latents:
        spec["resampler"] = {
            "emb_latents": nn.normal((cfg.resampler_latents, d)),
            "compress": _cross_block_spec(cfg),
            "restore": _cross_block_spec(cfg),
        }
    return spec


def _block_spec(cfg: ModelConfig) -> Params:
    spec = {
        "norm1": nn.init_layernorm(cfg.width),
        "attn": nn.init_attention(cfg.width),
        "norm2": nn.init_layernorm(cfg.width),
        "mlp": nn.init_mlp(cfg.width, cfg.mlp_hidden),
    }
    if cfg.action_blocks:  # (shift, scale) of norm1 and of norm2 from the frame's action embedding
        spec["ada"] = nn.init_dense(cfg.width, 4 * cfg.width, zero=True)
    return spec


_BLOCK_ACTION_FEATURES = 7  # (dx, dy, dpsi) / dt, dt, (dx, dy, dpsi)


def _cross_block_spec(cfg: ModelConfig) -> Params:
    d = cfg.width
    return {
        "norm_q": nn.init_layernorm(d),
        "norm_kv": nn.init_layernorm(d),
        "attn": nn.init_attention(d),
        "norm_mlp": nn.init_layernorm(d),
        "mlp": nn.init_mlp(d, cfg.mlp_hidden),
    }


def _proprio_encoder_spec(cfg: ModelConfig) -> Params:
    spec, c_in = {}, cfg.proprio_channels
    for i, (c_out, kernel, _stride) in enumerate(cfg.proprio_conv):
        spec[f"conv{i}"] = nn.init_conv1d(c_in, c_out, kernel)
        c_in = c_out
    spec["out"] = nn.init_dense(c_in, cfg.proprio_embed_dim)
    return spec


# ----------------------------------------------------------------------------------------------
# Pieces


def encode_proprio(params: Params, cfg: ModelConfig, window: jax.Array) -> jax.Array:
    """1-D CNN over the high-rate window, mean-pooled over time. [..., W, C] -> [..., Pe]."""
    if window.shape[-2:] != (cfg.proprio_window, cfg.proprio_channels):
        raise ValueError(
            f"proprio window must be [..., {cfg.proprio_window}, {cfg.proprio_channels}], "
            f"got {tuple(window.shape)}"
        )
    p = params["proprio_enc"]

    def one(x):  # [W, C]
        for i, (_c, _k, stride) in enumerate(cfg.proprio_conv):
            x = jax.nn.gelu(nn.conv1d(p[f"conv{i}"], x, stride), approximate=True)
        return nn.dense(p["out"], jnp.mean(x, axis=0))

    flat = window.reshape((-1,) + window.shape[-2:])
    return jax.vmap(one)(flat).reshape(window.shape[:-2] + (cfg.proprio_embed_dim,))


def frame_causal_mask(num_frames: int, tokens_per_frame: int) -> jax.Array:
    """[T*S, T*S] bool: a token attends to every token of its own and earlier frames."""
    frame = jnp.arange(num_frames * tokens_per_frame) // tokens_per_frame
    return frame[None, :] <= frame[:, None]


def action_embedding(params: Params, cfg: ModelConfig, actions: jax.Array) -> jax.Array | None:
    """What every block reads of each frame's action (``action_blocks``): [F, 4] -> [F, D], else None."""
    if not cfg.action_blocks:
        return None
    dt = actions[..., 3:]
    x = jnp.concatenate([actions[..., :3] / jnp.maximum(dt, 1e-3), dt, actions[..., :3]], axis=-1)
    return nn.mlp(params["action_embed"], x)


def block_modulation(p: Params, emb: jax.Array | None, tokens_per_frame: int) -> jax.Array | None:
    """One block's per-token adaLN parameters from frame action embeddings [F, D] -> [F*S, 4D] (or None)."""
    if emb is None:
        return None
    return jnp.repeat(nn.dense(p["ada"], emb), tokens_per_frame, axis=0)


def norm_modulated(p: Params, x: jax.Array, mod: jax.Array | None, which: int, eps: float) -> jax.Array:
    """Layer norm ``norm1``/``norm2`` (which = 0/1) of a block, shifted and scaled by ``mod`` when given."""
    h = nn.layernorm(p[f"norm{which + 1}"], x, eps)
    if mod is None:
        return h
    shift, scale = jnp.split(mod[..., 2 * which * x.shape[-1] : 2 * (which + 1) * x.shape[-1]], 2, axis=-1)
    return h * (1.0 + scale) + shift


def _block(p: Params, x: jax.Array, mask: jax.Array | None, cfg: ModelConfig, key, mod=None,
           query_rows: int | None = None) -> jax.Array:
    """Pre-norm transformer block. x [L, D], mod [L, 4D] | None (``block_modulation``).

    ``query_rows`` q: only the last q rows are updated (they read all L as keys/values; mask [L, L] is
    sliced to them) and [q, D] is returned: the rest of a last layer's output is never read.
    """
    k_attn, k_res1, k_mlp, k_res2 = jax.random.split(key, 4) if key is not None else (None,) * 4
    h = norm_modulated(p, x, mod, 0, cfg.layer_norm_eps)
    h_q = h
    if query_rows is not None:
        x, h_q = x[-query_rows:], h[-query_rows:]
        mod = None if mod is None else mod[-query_rows:]
        mask = None if mask is None else mask[-query_rows:]
    h = nn.attention(p["attn"], h_q, h, mask, cfg.num_heads, key=k_attn, rate=cfg.dropout)
    x = x + nn.dropout(k_res1, h, cfg.dropout)
    h = nn.mlp(p["mlp"], norm_modulated(p, x, mod, 1, cfg.layer_norm_eps), key=k_mlp, rate=cfg.dropout)
    return x + nn.dropout(k_res2, h, cfg.dropout)


def _cross_block(p: Params, q: jax.Array, kv: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Perceiver-style cross-attention block: queries q [Q, D] read kv [K, D]."""
    eps = cfg.layer_norm_eps
    h = nn.attention(
        p["attn"], nn.layernorm(p["norm_q"], q, eps), nn.layernorm(p["norm_kv"], kv, eps), None,
        cfg.num_heads,
    )
    q = q + h
    return q + nn.mlp(p["mlp"], nn.layernorm(p["norm_mlp"], q, eps))


def dynamics(params: Params, cfg: ModelConfig, x: jax.Array, key=None, act_emb: jax.Array | None = None,
             current_only: bool = False) -> jax.Array:
    """Frame-block-causal transformer. x [T, S, D], act_emb [T, D] | None -> final-normed [T, S, D].

    ``current_only``: -> [S, D], the current (last) frame only, equal to the full output's [-1]. The last
    layer then computes queries and MLP for that frame alone (keys and values for all): the other frames'
    last-layer outputs are never read (at T = 4 the layer runs a quarter of its query rows).
    """
    t, s, d = x.shape
    mask = frame_causal_mask(t, s)
    keys = jax.random.split(key, cfg.depth) if key is not None else None

    def layer(h, xs):
        p, k = xs
        return _block(p, h, mask, cfg, k, block_modulation(p, act_emb, s)), None

    blocks, h = params["blocks"], x.reshape(t * s, d)
    if not current_only:
        # Layers are stacked on a leading axis and scanned: one compiled block, whatever the depth.
        h, _ = jax.lax.scan(layer, h, (blocks, keys))
        return nn.layernorm(params["final_norm"], h, cfg.layer_norm_eps).reshape(t, s, d)
    first = jax.tree_util.tree_map(lambda a: a[:-1], blocks)
    last = jax.tree_util.tree_map(lambda a: a[-1], blocks)
    h, _ = jax.lax.scan(layer, h, (first, None if keys is None else keys[:-1]))
    # The current frame's queries see every frame of the window: no mask.
    h = _block(last, h, None, cfg, None if keys is None else keys[-1], block_modulation(last, act_emb, s), s)
    return nn.layernorm(params["final_norm"], h, cfg.layer_norm_eps)


def action_features(cfg: ModelConfig, actions: jax.Array) -> jax.Array:
    """What FiLM reads of actions [..., 4] = (dx, dy, dpsi, dt): themselves, or (rates, dt) (``action_input``)."""
    if cfg.action_input == "increments":
        return actions
    dt = actions[..., 3:]
    return jnp.concatenate([actions[..., :3] / jnp.maximum(dt, 1e-3), dt], axis=-1)


def embed_frames(
    params: Params, cfg: ModelConfig, tokens: jax.Array, cond: jax.Array | None, actions: jax.Array,
    positions: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Per-frame input path: FiLM, input projection, position embeddings (and the resampler).

    tokens [F, N, E], cond [F, Pe] | None, actions [F, 4], positions [F] window slots
    -> (x_in [F, N, D] the projected grid, x [F, S, D] what enters the transformer).
    Each frame is embedded independently of the others: frames shared by many rollouts are
    embedded once (see ``candidates``).
    """
    # FiLM: each frame's tokens are modulated by its step's action and its proprio state.
    a = action_features(cfg, actions)
    c = a if cond is None else jnp.concatenate([a, cond], axis=-1)
    x = nn.film(params["film"], tokens, c)  # [F, N, E]
    temporal = params["emb_temporal"][positions][:, None]  # [F, 1, D]
    x_in = nn.dense(params["in_proj"], x) + params["emb_spatial"][None] + temporal
    if not cfg.resampler_latents:
        return x_in, x_in
    rp = params["resampler"]
    lat = jnp.broadcast_to(rp["emb_latents"], (x_in.shape[0],) + rp["emb_latents"].shape)
    lat = jax.vmap(lambda q, kv: _cross_block(rp["compress"], q, kv, cfg))(lat, x_in)
    return x_in, lat + temporal


def readout(params: Params, cfg: ModelConfig, h: jax.Array, x_in_last: jax.Array,
            cond_last: jax.Array | None = None, tokens_last: jax.Array | None = None) -> StepOutput:
    """Heads on the current frame's representation h [S, D] (x_in_last [N, D] for the resampler;
    cond_last [Pe]: the current frame's proprio embedding, read by probe heads; tokens_last [N, E]: the
    current frame's tokens, which residual models add their prediction to)."""
    if cfg.resampler_latents:
        h = _cross_block(params["resampler"]["restore"], x_in_last, h, cfg)  # back to the N-token grid
    eps = cfg.layer_norm_eps
    hv = params["head_visual"]
    next_tokens = nn.dense(hv["out"], nn.layernorm(hv["norm"], h, eps))
    if cfg.residual_tokens:
        if tokens_last is None:
            raise ValueError("a residual_tokens model needs the current frame's tokens")
        next_tokens = tokens_last + next_tokens
    if not cfg.physical_heads:
        return StepOutput(next_tokens, None, None)
    # What the robot will undergo is a property of the whole view: pool across patches first (the paper), or
    # keep every patch (ModelConfig.head_pool "patches": where in the view a hazard lies).
    pooled = jnp.mean(h, axis=0) if cfg.head_pool == "mean" else h
    probe = cfg.head_coupling == "probe"
    if probe:  # the physical losses do not train the visual pathway (ModelConfig.head_coupling)
        pooled = jax.lax.stop_gradient(pooled)
    if probe and cfg.proprio_input and cond_last is None:
        raise ValueError("probe heads of a model with proprio input need the current frame's proprio embedding")

    def head(p):
        z = nn.layernorm(p["norm"], pooled, eps).reshape(-1)  # per patch with "patches", then concatenated
        return nn.mlp(p["mlp"], jnp.concatenate([z, cond_last]) if probe and cfg.proprio_input else z)

    return StepOutput(next_tokens, head(params["head_proprio"]), head(params["head_risk"])[0])


def step(
    params: Params,
    cfg: ModelConfig,
    tokens: jax.Array,
    cond: jax.Array | None,
    actions: jax.Array,
    *,
    key=None,
) -> StepOutput:
    """Predict frame t+1 from the window of frames t-T+1 .. t.

    tokens [T, N, E]; cond [T, Pe] proprio embeddings (None without proprio input);
    actions [T, 4], actions[i] the pose change from window frame i to the frame after it.
    ``key`` enables dropout (training); None is evaluation.
    """
    x_in, x = embed_frames(params, cfg, tokens, cond, actions, jnp.arange(tokens.shape[0]))
    h = dynamics(params, cfg, x, key, action_embedding(params, cfg, actions), current_only=True)  # [S, D]
    return readout(params, cfg, h, x_in[-1], None if cond is None else cond[-1], tokens[-1])


def feedback(params: Params, proprio: jax.Array) -> jax.Array:
    """Project predicted physical features [..., P] back into the conditioning input [..., Pe]."""
    return nn.dense(params["feedback"], proprio)


# ----------------------------------------------------------------------------------------------
# The rollout


def unroll(
    params: Params,
    cfg: ModelConfig,
    context: Context,
    actions: jax.Array,
    *,
    teacher: Context | None = None,
    teacher_force: jax.Array | bool = False,
    key=None,
    scan_unroll: int | bool = 1,
) -> StepOutput:
    """H autoregressive steps of ``step`` with a sliding window. Returns outputs stacked [H, ...].

    context: the first window, tokens [T, N, E], cond [T, Pe] | None.
    actions [T+H-1, 4]: the window's past actions then the H planned ones.
    teacher: ground-truth future frames (tokens [H, N, E], cond [H, Pe] | None). When
    ``teacher_force`` (a scalar bool, one decision for the whole rollout) is true, the window
    advances with those instead of the model's own predictions.
    ``scan_unroll``: ``lax.scan``'s unroll (training unrolls all H steps: see ``forward_train``).
    """
    t, h = cfg.context_frames, cfg.horizon
    if actions.shape != (t + h - 1, ACTION_DIM):
        raise ValueError(f"actions must be [T+H-1, 4] = {(t + h - 1, ACTION_DIM)}, got {actions.shape}")
    keys = jax.random.split(key, h) if key is not None else None

    def body(window: Context, xs):
        j, k, gt = xs
        act = jax.lax.dynamic_slice_in_dim(actions, j, t, axis=0)
        out = step(params, cfg, window.tokens, window.cond, act, key=k)
        new_tokens = out.tokens
        new_cond = feedback(params, out.proprio) if cfg.proprio_input else None
        if gt is not None:
            new_tokens = jnp.where(teacher_force, gt.tokens, new_tokens)
            if new_cond is not None:
                new_cond = jnp.where(teacher_force, gt.cond, new_cond)
        tokens = jnp.concatenate([window.tokens[1:], new_tokens[None]], axis=0)
        cond = None if new_cond is None else jnp.concatenate([window.cond[1:], new_cond[None]], axis=0)
        return Context(tokens, cond), out

    _, outs = jax.lax.scan(body, context, (jnp.arange(h), keys, teacher), unroll=scan_unroll)
    return outs


def encode_context(
    params: Params, cfg: ModelConfig, tokens: jax.Array, proprio: jax.Array | None
) -> Context:
    """Context from raw inputs: tokens [T, N, E], proprio windows [T, W, C] (ignored without input)."""
    want = (cfg.context_frames, cfg.num_tokens, cfg.token_dim)
    if tuple(tokens.shape) != want:
        raise ValueError(f"context tokens must be [T, N, E] = {want}, got {tuple(tokens.shape)}")
    if not cfg.proprio_input:
        return Context(tokens, None)
    if proprio is None:
        raise ValueError("this model conditions on proprioception: pass proprio windows [T, W, C]")
    want_p = (cfg.context_frames, cfg.proprio_window, cfg.proprio_channels)
    if tuple(proprio.shape) != want_p:
        raise ValueError(f"context proprio must be [T, W, C] = {want_p}, got {tuple(proprio.shape)}")
    return Context(tokens, encode_proprio(params, cfg, proprio))


def rollout(
    params: Params,
    cfg: ModelConfig,
    context_tokens: jax.Array,
    context_proprio: jax.Array | None,
    actions: jax.Array,
) -> StepOutput:
    """The planner's rollout: H steps on the model's own predictions, no dropout.

    context_tokens [T, N, E], context_proprio [T, W, C] | None, actions [T+H-1, 4]
    -> tokens [H, N, E], proprio [H, P] | None, risk_logit [H] | None.
    """
    context = encode_context(params, cfg, context_tokens, context_proprio)
    return unroll(params, cfg, context, actions)


def forward_train(
    params: Params,
    cfg: ModelConfig,
    tokens: jax.Array,
    proprio: jax.Array,
    actions: jax.Array,
    teacher_force: jax.Array | bool,
    key=None,
) -> StepOutput:
    """One training sample: tokens [T+H, N, E], proprio [T+H, W, C], actions [T+H-1, 4].

    With ``teacher_force`` the whole rollout consumes ground-truth frames (tokens and the proprio
    encoder on the real windows); otherwise its own predictions, exactly as ``rollout``.
    The H steps are unrolled: rolled, the backward pass writes every step's activations into stacked,
    zero-initialised buffers and slices them back out, which on the 2-core CPU cost ~15 % of the step.
    """
    t = cfg.context_frames
    cond = encode_proprio(params, cfg, proprio) if cfg.proprio_input else None
    context = Context(tokens[:t], None if cond is None else cond[:t])
    teacher = Context(tokens[t:], None if cond is None else cond[t:])
    return unroll(params, cfg, context, actions, teacher=teacher, teacher_force=teacher_force, key=key,
                  scan_unroll=True)
