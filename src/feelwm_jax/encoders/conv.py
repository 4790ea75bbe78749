"""``patch_conv``: a small convolutional patch encoder, trained once to rank views by pose, then frozen.

Why it exists: on the simulator's 64 x 64 RGB-D views, no training-free per-patch map (DCT, pooling,
random projection) nor a PCA fitted on frames ranks the planner's candidate end views by their distance
to a goal image well enough on the forest and hill routes (benchmarks/README.md, goal signal): a 16-px
patch that is half sky and half canopy changes its colour statistics with every metre driven, and those
mixed patches decide the per-patch cosine. A few stride-2 convolutions trained on the planner's own
question -- which of these views ends nearest the goal? -- learn features that keep what is stable over
metres (skyline, landmarks, ground layout) and discount what is not.

Architecture (pure functions over a parameter dict, like every encoder here): RGB in [0, 1] and depth
clipped to ``depth_max`` and scaled to [0, 1], both centred on 0.5; then ``len(channels)`` 3 x 3 stride-2
convolutions with GELU, and a last 3 x 3 stride-2 convolution to ``dim`` channels, which leaves a
``grid x grid`` map: token i is the feature at grid cell i (row-major, as DINOv2 orders its patches).

Training (``fit``): listwise ranking. A group is one goal view and A candidate views with known
distances d_a from their camera positions to the goal's; the target distribution is
softmax(-(d_a - min d) / distance_temperature_m) and the model's is softmax(s_a / score_temperature) with s_a
the planner's goal similarity (``similarity.goal_score``); the loss is their cross-entropy. The groups come from
rendered views on other terrain seeds than the one the encoder is judged on (``eval.goal_signal``).

Shapes: B frames, S x S pixels, C = 4 channels (RGB-D), N = grid^2 tokens, E = dim, A candidates.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import similarity
from feelwm_jax.encoders.patch import read_encoder_file

FORMAT = "feelwm_conv_encoder/1"
CHANNELS = 4


@dataclass(frozen=True)
class ConvConfig:
    image_size: int = 64  # S
    grid: int = 4  # tokens per side (N = grid^2)
    dim: int = 64  # E
    channels: tuple[int, ...] = (16, 32, 64)  # widths of the hidden stride-2 convolutions
    depth_max: float = 10.0  # metres: depth is clipped here and scaled to [0, 1]

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if self.image_size != self.grid * 2 ** (len(self.channels) + 1):
            raise ValueError(f"image_size {self.image_size} must be grid {self.grid} x 2^(convs = "
                             f"{len(self.channels) + 1}): each convolution halves the map")
        if self.dim < 1 or min(self.channels, default=1) < 1 or self.depth_max <= 0:
            raise ValueError(f"dim, channels and depth_max must be positive: {self}")

    @property
    def num_tokens(self) -> int:
        return self.grid * self.grid

    @property
    def widths(self) -> tuple[int, ...]:
        return (CHANNELS, *self.channels, self.dim)


@dataclass(frozen=True)
class FitConfig:
    steps: int = 3000
    batch: int = 16  # groups per step
    lr: float = 2e-3  # AdamW, cosine decay to 0
    weight_decay: float = 1e-4
    distance_temperature_m: float = 0.3  # target sharpness: candidates 0.3 m further count e^-1 as much
    score_temperature: float = 0.05  # goal similarities are cosines in [-1, 1]
    seed: int = 0
    log_every: int = 250


def init_params(key, cfg: ConvConfig) -> dict:
    """He-initialised 3 x 3 kernels and zero biases, one entry per layer: {"conv0": {"w", "b"}, ...}."""
    params = {}
    widths = cfg.widths
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        key, k = jax.random.split(key)
        params[f"conv{i}"] = {"w": jax.random.normal(k, (3, 3, a, b)) * np.sqrt(2.0 / (9 * a)),
                              "b": jnp.zeros((b,))}
    return params


def encode(params: dict, images: jax.Array, cfg: ConvConfig) -> jax.Array:
    """images [B, S, S, 4] (RGB in [0, 1], depth in metres: ``preprocess.rgbd``) -> tokens [B, N, E]."""
    if images.ndim != 4 or images.shape[1:] != (cfg.image_size, cfg.image_size, CHANNELS):
        raise ValueError(f"images must be [B, {cfg.image_size}, {cfg.image_size}, {CHANNELS}] RGB-D, "
                         f"got {images.shape}")
    x = images.astype(jnp.float32)
    x = jnp.concatenate([x[..., :3], jnp.clip(x[..., 3:], 0.0, cfg.depth_max) / cfg.depth_max], -1) - 0.5
    n = len(cfg.widths) - 1
    for i in range(n):
        p = params[f"conv{i}"]
        x = jax.lax.conv_general_dilated(x, p["w"], (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        x = x + p["b"]
        if i < n - 1:
            x = jax.nn.gelu(x)
    return x.reshape(x.shape[0], cfg.num_tokens, cfg.dim)


def flops_per_frame(cfg: ConvConfig) -> int:
    """Multiply-adds x 2 of one frame's forward pass."""
    total, side = 0, cfg.image_size
    for a, b in zip(cfg.widths[:-1], cfg.widths[1:], strict=True):
        side //= 2
        total += 2 * side * side * 9 * a * b
    return total


# ----------------------------------------------------------------------------------------------- files


def save(path: str | Path, params: dict, cfg: ConvConfig, meta: dict | None = None) -> Path:
    """safetensors with the config (and how it was trained) in the metadata; written atomically."""
    from safetensors.numpy import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {f"{layer}/{k}": np.asarray(v, np.float32) for layer, d in params.items() for k, v in d.items()}
    info = {"format": FORMAT, "config": json.dumps(dataclasses.asdict(cfg)), "training": json.dumps(meta or {})}
    tmp = path.with_name(path.name + ".partial")
    save_file(flat, str(tmp), metadata=info)
    tmp.replace(path)
    return path


def load(path: str | Path) -> tuple[dict, ConvConfig, dict]:
    """(params, config, training metadata) from ``save``; the error says what is wrong with anything else."""

    flat, meta = read_encoder_file(path, FORMAT, "conv encoder", f"train one with `feelwm fit-encoder --out {path}`")
    cfg = ConvConfig(**json.loads(meta["config"]))
    expected = jax.eval_shape(lambda: init_params(jax.random.key(0), cfg))
    params: dict = {}
    for name, value in flat.items():
        layer, leaf = name.split("/")
        params.setdefault(layer, {})[leaf] = jnp.asarray(value)
    want = {f"{k}/{leaf}": tuple(v.shape) for k, d in expected.items() for leaf, v in d.items()}
    got = {k: tuple(v.shape) for k, v in flat.items()}
    if want != got:
        raise ValueError(f"{path}: tensors {got} do not match its config ({want})")
    return params, cfg, json.loads(meta.get("training", "{}"))


# ---------------------------------------------------------------------------------------------- training


def ranking_loss(params, cfg: ConvConfig, fit: FitConfig, candidates, goals, distances) -> jax.Array:
    """Listwise cross-entropy (module docstring). candidates [b, A, S, S, 4], goals [b, S, S, 4],
    distances [b, A] metres."""

    b, a = candidates.shape[:2]
    cand = encode(params, candidates.reshape(b * a, *candidates.shape[2:]), cfg).reshape(b, a, cfg.num_tokens, cfg.dim)
    goal = encode(params, goals, cfg)
    sims = jax.vmap(similarity.goal_similarity)(cand, goal)  # [b, A]
    target = jax.nn.softmax(-(distances - distances.min(1, keepdims=True)) / fit.distance_temperature_m, axis=1)
    return -jnp.mean(jnp.sum(target * jax.nn.log_softmax(sims / fit.score_temperature, axis=1), axis=1))


def fit(sample: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: ConvConfig, fit_cfg: FitConfig,
        log: Callable[[str], None] = print) -> tuple[dict, list[float]]:
    """Train from ``sample(step) -> (candidates, goals, distances)`` (one batch of groups, numpy); returns
    the parameters and the per-step losses. A non-finite loss stops training with an error."""
    import optax

    params = init_params(jax.random.key(fit_cfg.seed), cfg)
    schedule = optax.cosine_decay_schedule(fit_cfg.lr, fit_cfg.steps)
    opt = optax.adamw(schedule, weight_decay=fit_cfg.weight_decay)
    state = opt.init(params)

    @jax.jit
    def step(params, state, cand, goal, dist):
        loss, grads = jax.value_and_grad(ranking_loss)(params, cfg, fit_cfg, cand, goal, dist)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    losses, t0 = [], time.perf_counter()
    for i in range(fit_cfg.steps):
        cand, goal, dist = sample(i)
        params, state, loss = step(params, state, jnp.asarray(cand, jnp.float32), jnp.asarray(goal, jnp.float32),
                                   jnp.asarray(dist, jnp.float32))
        loss = float(loss)
        if not np.isfinite(loss):
            raise FloatingPointError(f"conv encoder training diverged at step {i + 1} (loss {loss})")
        losses.append(loss)
        if (i + 1) % fit_cfg.log_every == 0 or i == 0 or i + 1 == fit_cfg.steps:
            recent = np.mean(losses[-fit_cfg.log_every:])
            log(f"[fit-encoder] step {i + 1:5d}/{fit_cfg.steps}  loss {recent:.4f}  ({time.perf_counter() - t0:.0f} s)")
    return params, losses
