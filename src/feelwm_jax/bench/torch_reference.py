"""A PyTorch reference of the world model and the CEM planner, for parity checks and benchmarks.

Written the way the published PyTorch world-model codebases do it (DINO-WM, NWM): eager
``nn.Module``s, a Python loop over CEM iterations and over rollout steps, and the predictor re-run
on the whole sliding window at every step. Weights are ported from a JAX parameter pytree, and the
CEM consumes the JAX planner's own sampling noise, so both must produce the same plan.

torch is a benchmark/test dependency only (``pip install torch==2.13.0``); the library never
imports this module. The perceiver resampler is not mirrored (``from_jax`` refuses it).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from feelwm_jax.config import ModelConfig


def _tensor(x) -> torch.Tensor:
    return torch.from_numpy(np.array(x, dtype=np.float32))


def _linear(p) -> nn.Linear:
    w = np.asarray(p["w"])
    layer = nn.Linear(w.shape[0], w.shape[1])
    with torch.no_grad():
        layer.weight.copy_(_tensor(w.T))
        layer.bias.copy_(_tensor(p["b"]))
    return layer


def _layernorm(p, eps: float) -> nn.LayerNorm:
    layer = nn.LayerNorm(np.asarray(p["scale"]).shape[0], eps=eps)
    with torch.no_grad():
        layer.weight.copy_(_tensor(p["scale"]))
        layer.bias.copy_(_tensor(p["bias"]))
    return layer


class MLP(nn.Module):
    def __init__(self, p):
        super().__init__()
        self.fc1, self.fc2 = _linear(p["fc1"]), _linear(p["fc2"])

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class Block(nn.Module):
    """Pre-norm transformer block with an explicit boolean attention mask."""

    def __init__(self, p, cfg: ModelConfig):
        super().__init__()
        self.heads = cfg.num_heads
        self.norm1, self.norm2 = _layernorm(p["norm1"], cfg.layer_norm_eps), _layernorm(p["norm2"], cfg.layer_norm_eps)
        self.q, self.k, self.v, self.o = (_linear(p["attn"][n]) for n in "qkvo")
        self.mlp = MLP(p["mlp"])
        self.ada = _linear(p["ada"]) if cfg.action_blocks else None

    def forward(self, x, mask, act_emb=None):  # x [B, L, D], mask [L, L] bool, act_emb [B, L, D] per token
        b, length, d = x.shape
        shift1, scale1, shift2, scale2 = (None,) * 4 if self.ada is None else self.ada(act_emb).chunk(4, dim=-1)
        mod = lambda h, shift, scale: h if shift is None else h * (1 + scale) + shift
        h = mod(self.norm1(x), shift1, scale1)
        split = lambda t: t.view(b, length, self.heads, d // self.heads).transpose(1, 2)
        a = F.scaled_dot_product_attention(split(self.q(h)), split(self.k(h)), split(self.v(h)), attn_mask=mask)
        x = x + self.o(a.transpose(1, 2).reshape(b, length, d))
        return x + self.mlp(mod(self.norm2(x), shift2, scale2))


class ProprioEncoder(nn.Module):
    def __init__(self, p, cfg: ModelConfig):
        super().__init__()
        self.strides = [s for _, _, s in cfg.proprio_conv]
        self.convs = nn.ModuleList()
        for i in range(len(cfg.proprio_conv)):
            w = np.asarray(p[f"conv{i}"]["w"])  # [K, Cin, Cout]
            conv = nn.Conv1d(w.shape[1], w.shape[2], w.shape[0], stride=self.strides[i])
            with torch.no_grad():
                conv.weight.copy_(_tensor(w.transpose(2, 1, 0)))
                conv.bias.copy_(_tensor(p[f"conv{i}"]["b"]))
            self.convs.append(conv)
        self.out = _linear(p["out"])

    def forward(self, x):  # [B, W, C] -> [B, Pe]
        x = x.transpose(1, 2)
        for conv, stride in zip(self.convs, self.strides, strict=True):
            length, k = x.shape[-1], conv.kernel_size[0]
            pad = max((math.ceil(length / stride) - 1) * stride + k - length, 0)  # XLA 'SAME'
            x = F.gelu(conv(F.pad(x, (pad // 2, pad - pad // 2))), approximate="tanh")
        return self.out(x.mean(dim=-1))


class TorchFeelWM(nn.Module):
    """The Feel-WM step in PyTorch: FiLM, projection, frame-causal transformer, heads."""

    def __init__(self, params, cfg: ModelConfig):
        super().__init__()
        if cfg.resampler_latents:
            raise NotImplementedError("the PyTorch reference does not mirror the perceiver resampler")
        self.cfg = cfg
        eps = cfg.layer_norm_eps
        self.film_fc1, self.film_fc2 = _linear(params["film"]["fc1"]), _linear(params["film"]["fc2"])
        self.in_proj = _linear(params["in_proj"])
        self.emb_spatial = nn.Parameter(_tensor(params["emb_spatial"]))
        self.emb_temporal = nn.Parameter(_tensor(params["emb_temporal"]))
        blocks = params["blocks"]
        layer = lambda i: {k: _index(v, i) for k, v in blocks.items()}
        self.blocks = nn.ModuleList([Block(layer(i), cfg) for i in range(cfg.depth)])
        self.final_norm = _layernorm(params["final_norm"], eps)
        heads = {k: params[k] for k in ("head_visual", "head_proprio", "head_risk") if k in params}
        self.vis_norm = _layernorm(heads["head_visual"]["norm"], eps)
        self.vis_out = _linear(heads["head_visual"]["out"])
        if cfg.physical_heads:
            self.prop_norm = _layernorm(heads["head_proprio"]["norm"], eps)
            self.prop_mlp = MLP(heads["head_proprio"]["mlp"])
            self.risk_norm = _layernorm(heads["head_risk"]["norm"], eps)
            self.risk_mlp = MLP(heads["head_risk"]["mlp"])
        self.action_embed = MLP(params["action_embed"]) if cfg.action_blocks else None
        if cfg.proprio_input:
            self.proprio_enc = ProprioEncoder(params["proprio_enc"], cfg)
            self.feedback = _linear(params["feedback"])
        t, s = cfg.context_frames, cfg.num_tokens
        frame = torch.arange(t * s) // s
        self.register_buffer("mask", frame[None, :] <= frame[:, None])

    def step(self, tokens, cond, actions):
        """tokens [B, T, N, E], cond [B, T, Pe] | None, actions [B, T, 4] -> next tokens, proprio, risk."""
        b, t, n, e = tokens.shape
        dt = actions[..., 3:]
        act_emb = None
        if self.action_embed is not None:  # each frame's action embedding, repeated over its tokens
            feats = torch.cat([actions[..., :3] / dt.clamp_min(1e-3), dt, actions[..., :3]], dim=-1)
            act_emb = self.action_embed(feats).repeat_interleave(n, dim=1)  # [B, T*N, D]
        if self.cfg.action_input == "rates":
            actions = torch.cat([actions[..., :3] / dt.clamp_min(1e-3), dt], dim=-1)
        c = actions if cond is None else torch.cat([actions, cond], dim=-1)
        gamma, beta = self.film_fc2(F.gelu(self.film_fc1(c), approximate="tanh")).unsqueeze(2).chunk(2, dim=-1)
        x = self.in_proj(tokens * (1 + gamma) + beta) + self.emb_spatial + self.emb_temporal[:, None]
        x = x.reshape(b, t * n, -1)
        for block in self.blocks:
            x = block(x, self.mask, act_emb)
        h = self.final_norm(x).reshape(b, t, n, -1)[:, -1]
        next_tokens = self.vis_out(self.vis_norm(h))
        if self.cfg.residual_tokens:
            next_tokens = tokens[:, -1] + next_tokens
        if not self.cfg.physical_heads:
            return next_tokens, None, None
        pooled = h.mean(dim=1)
        skip = self.cfg.head_coupling == "probe" and cond is not None  # probe heads also read the proprio embedding
        zp, zr = self.prop_norm(pooled), self.risk_norm(pooled)
        if skip:
            zp, zr = torch.cat([zp, cond[:, -1]], dim=-1), torch.cat([zr, cond[:, -1]], dim=-1)
        return next_tokens, self.prop_mlp(zp), self.risk_mlp(zr)[:, 0]

    def rollout(self, tokens, cond, actions):
        """Autoregressive rollout with a sliding window (the window re-run every step).

        tokens [K, T, N, E], cond [K, T, Pe] | None, actions [K, T+H-1, 4]
        -> final tokens [K, N, E], risk probabilities [K, H] | None.
        """
        t, h = self.cfg.context_frames, self.cfg.horizon
        risks = []
        for j in range(h):
            nxt, prop, risk = self.step(tokens, cond, actions[:, j : j + t])
            tokens = torch.cat([tokens[:, 1:], nxt[:, None]], dim=1)
            if cond is not None:
                cond = torch.cat([cond[:, 1:], self.feedback(prop)[:, None]], dim=1)
            if risk is not None:
                risks.append(torch.sigmoid(risk))
        return tokens[:, -1], (torch.stack(risks, dim=1) if risks else None)


def _index(tree, i):
    if isinstance(tree, dict):
        return {k: _index(v, i) for k, v in tree.items()}
    return np.asarray(tree)[i]


def _standardize(x, std_floor: float = 0.0):
    std = torch.clamp(x.std(unbiased=False), min=std_floor)
    return (x - x.mean()) / std if float(std) > 1e-8 else torch.zeros_like(x)


def goal_score(final, goal, objective: str):
    """``similarity.goal_score`` in PyTorch: final [K, N, E], goal [N, E] -> [K] (higher is closer)."""
    if objective == "cosine":
        return F.cosine_similarity(final, goal[None], dim=-1, eps=1e-8).mean(dim=-1)
    norm = lambda x: (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + 1e-6)
    diff = norm(final) - norm(goal)[None]
    if objective == "neg_l1":
        return -diff.abs().mean(dim=(-2, -1))
    if objective == "neg_l2":
        return -(diff * diff).mean(dim=(-2, -1))
    raise ValueError(f"unknown goal objective {objective!r}")


@torch.no_grad()
def cem_plan(model: TorchFeelWM, rollout, tokens, proprio, past_actions, goal, noise, pcfg, lambda_fail: float):
    """The CEM of ``feelwm_jax.plan.plan`` for one robot, in eager PyTorch with Python loops.

    tokens [T, N, E], proprio [T, W, C], past_actions [T-1, 4], goal [N, E], noise [I, K, H, 3]
    (the JAX planner's ``sampling_noise``); ``rollout`` is ``model.rollout`` or a compiled twin.
    Returns the plan's rates [H, 3].
    """
    k = noise.shape[1]
    cond = model.proprio_enc(proprio) if model.cfg.proprio_input else None
    tokens_k = tokens.expand(k, *tokens.shape)
    cond_k = None if cond is None else cond.expand(k, *cond.shape)
    dt = torch.tensor(pcfg.step_durations_s)[:, None]
    low, high = torch.tensor(pcfg.rate_low), torch.tensor(pcfg.rate_high)
    mean = torch.tensor(pcfg.prior_mean).expand(pcfg.horizon, 3)
    std = torch.tensor(pcfg.prior_std).expand(pcfg.horizon, 3)
    floor = torch.tensor(pcfg.min_std)
    for i in range(pcfg.iterations):
        rates = torch.clamp(mean + std * noise[i], low, high)  # [K, H, 3]
        acts = torch.cat([rates * dt, dt.expand(pcfg.horizon, 1).expand(k, -1, -1)], dim=-1)
        acts = torch.cat([past_actions.expand(k, *past_actions.shape), acts], dim=1)
        final, risk = rollout(tokens_k, cond_k, acts)
        s_goal = goal_score(final, goal, pcfg.goal_objective)
        s = _standardize(s_goal)
        if risk is not None:
            s = s - lambda_fail * _standardize(risk.mean(dim=-1), pcfg.risk_std_floor)
        elites = rates[torch.topk(s, pcfg.num_elites).indices]
        mean = elites.mean(dim=0)
        std = torch.maximum(elites.std(dim=0, unbiased=False), floor)
    return mean
