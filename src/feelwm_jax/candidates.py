"""Rolling out K candidate action sequences from one shared context: the planner's inner loop.

``rollout_candidates_plain`` is ``model.unroll`` vmapped over candidates. ``rollout_candidates``
computes exactly the same numbers with less work, using two facts of the model:

1. Frame-block-causal attention: a frame's hidden states depend only on itself and earlier
   frames of the window. The context frames before the present carry past actions, identical
   for every candidate, so at rollout step j the first ``T-1-j`` window frames are computed ONCE
   and only the candidate-specific frames run per candidate (their queries read the shared keys).
2. Only the current frame's output feeds the heads, so the last transformer layer computes
   queries, attention output and MLP for that frame alone (keys/values still for all frames).

With T = 4, H = 8 the per-candidate transformer work falls to 26/32 of the frames, and the last
layer to ~1/T. Inference only (no dropout). Shapes: K candidates, H horizon, T context frames,
N tokens, E token dim, S tokens per frame in the transformer, D width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from feelwm_jax import nn
from feelwm_jax.config import ModelConfig
from feelwm_jax.model import (
    Context,
    Params,
    StepOutput,
    action_embedding,
    block_modulation,
    embed_frames,
    feedback,
    norm_modulated,
    readout,
    unroll,
)
from feelwm_jax.schema import ACTION_DIM


def _check(cfg: ModelConfig, context: Context, past_actions: jax.Array, actions: jax.Array) -> None:
    t, h = cfg.context_frames, cfg.horizon
    if past_actions.shape != (t - 1, ACTION_DIM):
        raise ValueError(f"past actions must be [T-1, 4] = {(t - 1, ACTION_DIM)}, got {past_actions.shape}")
    if actions.ndim != 3 or actions.shape[1:] != (h, ACTION_DIM):
        raise ValueError(f"candidate actions must be [K, H, 4] with H = {h}, got {actions.shape}")
    if context.tokens.shape != (t, cfg.num_tokens, cfg.token_dim):
        raise ValueError(f"context tokens must be {(t, cfg.num_tokens, cfg.token_dim)}, got {context.tokens.shape}")


def rollout_candidates_plain(
    params: Params, cfg: ModelConfig, context: Context, past_actions: jax.Array, actions: jax.Array
) -> StepOutput:
    """Reference: every candidate rolled out independently. actions [K, H, 4] -> outputs [K, H, ...]."""
    _check(cfg, context, past_actions, actions)
    full = jnp.concatenate([jnp.broadcast_to(past_actions, (actions.shape[0],) + past_actions.shape), actions], 1)
    return jax.vmap(lambda a: unroll(params, cfg, context, a))(full)


def _ln(p, x, cfg):
    return nn.layernorm(p, x, cfg.layer_norm_eps)


def _kv(p: Params, h: jax.Array, cfg: ModelConfig):
    return nn.key_value_heads(p["attn"]["k"], h, cfg.num_heads), nn.key_value_heads(p["attn"]["v"], h, cfg.num_heads)


def _finish(p: Params, x: jax.Array, o: jax.Array, cfg: ModelConfig, mod=None) -> jax.Array:
    """Residual attention output, then the residual MLP (as model._block without dropout)."""
    x = x + nn.merge_heads(p["attn"]["o"], o)
    return x + nn.mlp(p["mlp"], norm_modulated(p, x, mod, 1, cfg.layer_norm_eps))


def dynamics_shared_prefix(
    params: Params, cfg: ModelConfig, x_prefix: jax.Array | None, x_suffix: jax.Array,
    emb_prefix: jax.Array | None = None, emb_suffix: jax.Array | None = None,
) -> jax.Array:
    """Current-frame output of the transformer over [prefix frames, suffix frames] per candidate.

    x_prefix [P, S, D] frames shared by all candidates (or None), x_suffix [K, Q, S, D] ->
    final-normed [K, S, D], equal to ``model.dynamics(concat(prefix, suffix_k))[-1]``.
    emb_prefix [P, D], emb_suffix [K, Q, D]: the frames' action embeddings (``action_blocks``) or None.
    """
    k_cand, q_frames, s, d = x_suffix.shape
    p_frames = 0 if x_prefix is None else x_prefix.shape[0]
    xs = x_suffix.reshape(k_cand, q_frames * s, d)
    xp = None if x_prefix is None else x_prefix.reshape(p_frames * s, d)
    frame_q = jnp.arange(q_frames * s) // s + p_frames
    frame_k = jnp.arange((p_frames + q_frames) * s) // s
    mask_suffix = frame_k[None, :] <= frame_q[:, None]  # [Q*S, (P+Q)*S]
    mask_prefix = frame_k[None, : p_frames * s] <= frame_k[: p_frames * s, None] if p_frames else None

    eps = cfg.layer_norm_eps

    def mods(p):
        mp = None if emb_prefix is None else block_modulation(p, emb_prefix, s)
        ms = None if emb_suffix is None else jax.vmap(lambda e: block_modulation(p, e, s))(emb_suffix)
        return mp, ms

    def keys_values(p, xp, xs, mp, ms):
        hs = jax.vmap(lambda x, m: norm_modulated(p, x, m, 0, eps))(xs, ms)
        ks, vs = jax.vmap(lambda h: _kv(p, h, cfg))(hs)  # [K, Q*S, h, e]
        if xp is None:
            return hs, None, ks, vs
        hp = norm_modulated(p, xp, mp, 0, eps)
        kp, vp = _kv(p, hp, cfg)  # [P*S, h, e], computed once
        bcast = lambda a: jnp.broadcast_to(a, (k_cand,) + a.shape)
        return hs, hp, jnp.concatenate([bcast(kp), ks], axis=1), jnp.concatenate([bcast(vp), vs], axis=1)

    def layer(carry, p):
        xp, xs = carry
        mp, ms = mods(p)
        hs, hp, k_all, v_all = keys_values(p, xp, xs, mp, ms)
        qs = jax.vmap(lambda h: nn.split_heads(p["attn"]["q"], h, cfg.num_heads))(hs)
        o = jax.vmap(lambda q, k, v: nn.attend(q, k, v, mask_suffix))(qs, k_all, v_all)
        xs = jax.vmap(lambda x, o, m: _finish(p, x, o, cfg, m))(xs, o, ms)
        if xp is not None:
            qp = nn.split_heads(p["attn"]["q"], hp, cfg.num_heads)
            kp, vp = k_all[0, : p_frames * s], v_all[0, : p_frames * s]
            xp = _finish(p, xp, nn.attend(qp, kp, vp, mask_prefix), cfg, mp)
        return (xp, xs), None

    blocks = params["blocks"]
    first = jax.tree_util.tree_map(lambda a: a[:-1], blocks)
    last = jax.tree_util.tree_map(lambda a: a[-1], blocks)
    (xp, xs), _ = jax.lax.scan(layer, (xp, xs), first)
    # Last layer: keys/values of every frame, queries and MLP for the current frame only.
    mp, ms = mods(last)
    hs, _, k_all, v_all = keys_values(last, xp, xs, mp, ms)
    x_cur, h_cur = xs[:, -s:], hs[:, -s:]
    m_cur = None if ms is None else ms[:, -s:]
    q_cur = jax.vmap(lambda h: nn.split_heads(last["attn"]["q"], h, cfg.num_heads))(h_cur)
    o = jax.vmap(lambda q, k, v: nn.attend(q, k, v, None))(q_cur, k_all, v_all)
    x_cur = jax.vmap(lambda x, o, m: _finish(last, x, o, cfg, m))(x_cur, o, m_cur)
    return _ln(params["final_norm"], x_cur, cfg)


def rollout_candidates(
    params: Params, cfg: ModelConfig, context: Context, past_actions: jax.Array, actions: jax.Array
) -> StepOutput:
    """Exactly ``rollout_candidates_plain``, computing shared frames once (module docstring).

    context: tokens [T, N, E], cond [T, Pe] | None; past_actions [T-1, 4] between the context
    frames; actions [K, H, 4] the candidates -> tokens [K, H, N, E], proprio [K, H, P] | None,
    risk_logit [K, H] | None.
    """
    _check(cfg, context, past_actions, actions)
    t, h = cfg.context_frames, cfg.horizon
    k_cand = actions.shape[0]
    bcast = lambda a: jnp.broadcast_to(a, (k_cand,) + a.shape)
    embed = lambda tok, cond, act, pos: embed_frames(params, cfg, tok, cond, act, pos)

    # Candidate-specific frames so far: the present frame (shared tokens, candidate action) ...
    cand_tokens = bcast(context.tokens[t - 1 :])  # [K, 1, N, E]
    cand_cond = None if context.cond is None else bcast(context.cond[t - 1 :])
    outs = []

    def advance(out, cand_tokens, cand_cond):
        cand_tokens = jnp.concatenate([cand_tokens, out.tokens[:, None]], axis=1)
        if cand_cond is not None:
            cand_cond = jnp.concatenate([cand_cond, feedback(params, out.proprio)[:, None]], axis=1)
        return cand_tokens, cand_cond

    # Steps whose window still starts inside the shared context: shapes differ, so unrolled.
    for j in range(min(h, t - 1)):
        p, q = t - 1 - j, j + 1
        shared_cond = None if context.cond is None else context.cond[j : t - 1]
        _, x_p = embed(context.tokens[j : t - 1], shared_cond, past_actions[j:], jnp.arange(p))
        suffix_pos = jnp.arange(p, t)
        x_in_s, x_s = jax.vmap(lambda tok, c, a, pos=suffix_pos: embed(tok, c, a, pos))(
            cand_tokens, cand_cond, actions[:, :q]
        )
        emb_p = action_embedding(params, cfg, past_actions[j:])
        emb_s = None if emb_p is None else jax.vmap(lambda a: action_embedding(params, cfg, a))(actions[:, :q])
        hidden = dynamics_shared_prefix(params, cfg, x_p, x_s, emb_p, emb_s)
        last_cond = None if cand_cond is None else cand_cond[:, -1]
        out = jax.vmap(lambda hh, xi, c, tk: readout(params, cfg, hh, xi, c, tk))(hidden, x_in_s[:, -1], last_cond,
                                                                                   cand_tokens[:, -1])
        outs.append(out)
        cand_tokens, cand_cond = advance(out, cand_tokens, cand_cond)

    if h > t - 1:
        # From here every window frame is candidate-specific: a scan over the remaining steps.
        def body(window, j):
            tok, cond = window
            act = jax.lax.dynamic_slice_in_dim(actions, j - t + 1, t, axis=1)  # [K, T, 4]
            x_in, x = jax.vmap(lambda a, b, c: embed(a, b, c, jnp.arange(t)))(tok, cond, act)
            emb = None if not cfg.action_blocks else jax.vmap(lambda a: action_embedding(params, cfg, a))(act)
            hidden = dynamics_shared_prefix(params, cfg, None, x, None, emb)
            last_cond = None if cond is None else cond[:, -1]
            out = jax.vmap(lambda hh, xi, c, tk: readout(params, cfg, hh, xi, c, tk))(hidden, x_in[:, -1], last_cond,
                                                                                       tok[:, -1])
            new_tok, new_cond = advance(out, tok, cond)
            return (new_tok[:, 1:], None if new_cond is None else new_cond[:, 1:]), out

        _, tail = jax.lax.scan(body, (cand_tokens, cand_cond), jnp.arange(t - 1, h))
        tail = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, 1), tail)  # [K, H-T+1, ...]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=1), *outs) if outs else None
    if stacked is None:
        return tail
    if h <= t - 1:
        return stacked
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], axis=1), stacked, tail)
