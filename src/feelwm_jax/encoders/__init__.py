"""Frozen image encoders behind one registry: ``load(name, weights=None) -> Encoder(encode, params, spec)``.

``encode(params, images) -> tokens [B, N, E]`` is pure and jittable (batched); ``images`` is what
``prepare(spec, rgb, depth)`` makes from raw frames (host-side resize and normalisation), laid out as
``spec.input_format`` says. The dataset builder and the closed loop both go through ``load``, so the
tokens a world model trains on and the tokens it plans with come from the same function.

Names:

- ``dinov2`` (architecture read from the weights), ``dinov2_vit{s,b,l,g}14`` and ``..._reg`` (checked
  against the weights): DINOv2 final-norm patch tokens, 256 x 768 for ViT-B/14 at 224 px. Weights are
  required and local (``dinov2_weights.HOW_TO_GET``).
- ``patch_dct``, ``patch_pool``, ``patch_randproj``: training-free per-patch maps (no weights).
- ``patch_pca_white``, ``patch_pca``: per-patch PCA of RGB-D pixels, fitted once on collected frames
  (``patch.fit_pca`` or ``feelwm encode --fit``) and loaded from that file.
- ``patch_conv`` (the CPU default, ``DEFAULT_CPU``): a small conv encoder trained once to rank the
  simulator's views by pose (``conv``; ``feelwm fit-encoder``), loaded from
  ``envs/encoders/patch_conv.safetensors`` unless another file is given.

``benchmarks/README.md`` (goal signal) has the measurement that chose the default.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from feelwm_jax.encoders import conv, dinov2, dinov2_weights, patch, preprocess
from feelwm_jax.encoders.dinov2_weights import HOW_TO_GET, WeightsError
from feelwm_jax.paths import envs_dir

# Chosen by the goal-signal benchmark on rendered 64x64 RGB-D views (benchmarks/README.md: the only
# encoder that meets the arc-choice targets on all three routes; judged on a terrain seed it was not
# trained on). The training-free patch_dct is what the tiny preset's 2 x 2 grid uses.
DEFAULT_CPU = "patch_conv"
DINOV2_SIZE = 224

_DINO_NAMES = {"dinov2": None} | {
    f"dinov2_{arch}{'_reg' if reg else ''}": (arch, reg) for arch in dinov2.ARCHS for reg in (False, True)
}
_PATCH_NAMES = {f"patch_{kind}": kind for kind in patch.KINDS}
CONV = "patch_conv"
NAMES = tuple(_DINO_NAMES) + tuple(_PATCH_NAMES) + (CONV,)


def default_conv_weights():
    """The trained ``patch_conv`` that ships with the world (``feelwm fit-encoder`` writes it)."""
    return envs_dir() / "encoders" / "patch_conv.safetensors"


@dataclass(frozen=True)
class EncoderSpec:
    """What an encoder takes and gives. Static; ``to_dict`` for printing."""

    name: str
    input_size: tuple[int, int]  # (H, W) of the images ``encode`` takes
    channels: str  # "rgb" or "rgbd"
    grid: tuple[int, int]  # patch grid (rows, cols); tokens are row-major
    tokens_per_frame: int  # N (grid rows * cols, + 1 when the CLS token is included)
    token_dim: int  # E
    input_format: str  # what ``prepare`` produces
    weights: str | None = None  # the file the parameters came from

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class Encoder(NamedTuple):
    encode: Any  # (params, images [B, H, W, C]) -> tokens [B, N, E]; pure, jittable
    params: Any
    spec: EncoderSpec


def options_for(model_cfg) -> dict:
    """``load`` options giving a patch encoder the token count and width a ModelConfig expects."""
    grid = math.isqrt(model_cfg.num_tokens)
    if grid * grid != model_cfg.num_tokens:
        raise ValueError(f"num_tokens {model_cfg.num_tokens} is not a square patch grid")
    return {"grid": grid, "dim": model_cfg.token_dim}


def check_matches(spec: EncoderSpec, model_cfg) -> None:
    """Raise when an encoder's tokens do not fit a world model's ModelConfig."""
    if (spec.tokens_per_frame, spec.token_dim) != (model_cfg.num_tokens, model_cfg.token_dim):
        raise ValueError(f"encoder {spec.name} gives {spec.tokens_per_frame} x {spec.token_dim} tokens, the model "
                         f"expects {model_cfg.num_tokens} x {model_cfg.token_dim}")


def fingerprint(encoder: Encoder) -> str:
    """sha256 of what an encoder computes: its spec (without the path its weights came from) and the bytes
    of every parameter, in tree order. Two encoders with equal fingerprints give the same tokens."""
    import jax

    h = hashlib.sha256()
    spec = {k: v for k, v in encoder.spec.to_dict().items() if k != "weights"}
    h.update(json.dumps(spec, sort_keys=True).encode())
    leaves, treedef = jax.tree_util.tree_flatten(encoder.params)
    h.update(str(treedef).encode())
    for leaf in leaves:
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _load_dinov2(name: str, weights, image_size: int | None, with_cls: bool, convention, num_heads) -> Encoder:
    if weights is None:
        raise FileNotFoundError(f"encoder {name} needs weights.\n{HOW_TO_GET}")
    arch = _DINO_NAMES[name]
    want = None if arch is None else dinov2.config(*arch)
    params, cfg, _ = dinov2_weights.load(weights, want, convention=convention, num_heads=num_heads)
    size = image_size or DINOV2_SIZE
    grid = cfg.grid(size, size)
    if min(grid) < 1:
        raise ValueError(f"image_size {size} is smaller than one {cfg.patch_size}-px patch")
    params = {"dino": _tree_to_jnp(params)}

    def encode(p, images):
        tokens, cls = dinov2.forward(p["dino"], images, cfg)
        return jnp.concatenate([cls[:, None], tokens], axis=1) if with_cls else tokens

    spec = EncoderSpec(
        name=name, input_size=(size, size), channels="rgb", grid=grid,
        tokens_per_frame=grid[0] * grid[1] + int(with_cls), token_dim=cfg.dim,
        input_format="float32 [B, H, W, 3] ImageNet-normalised RGB" + (" (CLS token first)" if with_cls else ""),
        weights=str(weights),
    )
    return Encoder(encode, params, spec)


def _tree_to_jnp(tree):
    if isinstance(tree, dict):
        return {k: _tree_to_jnp(v) for k, v in tree.items()}
    return jnp.asarray(tree)


def _load_patch(name: str, weights, image_size, grid, dim) -> Encoder:
    kind = _PATCH_NAMES[name]
    if kind in patch.FITTED:
        if weights is None:
            raise FileNotFoundError(
                f"encoder {name} is fitted on collected frames and needs its file (weights=PATH). Fit one with "
                f"`feelwm encode --encoder {name} --fit --weights PATH --images ...` or patch.fit_pca + patch.save; "
                "patch_dct needs no file"
            )
        params, cfg = patch.load(weights)
        if cfg.kind != kind:
            raise ValueError(f"{weights} holds a patch_{cfg.kind} encoder, not {name}")
        asked = {"image_size": image_size, "grid": grid, "dim": dim}
        clash = [f"{k}: file has {getattr(cfg, k)}, asked for {v}" for k, v in asked.items()
                 if v is not None and v != getattr(cfg, k)]
        if clash:
            raise ValueError(f"{weights} was fitted for another size: " + "; ".join(clash))
    else:
        if weights is not None:
            raise ValueError(f"encoder {name} is training-free and takes no weights (got {weights})")
        defaults = patch.PatchConfig()
        cfg = patch.PatchConfig(kind=kind, image_size=image_size or defaults.image_size,
                                grid=grid or defaults.grid, dim=dim or defaults.dim)
        params = patch.init_params(cfg)

    def encode(p, images):
        return patch.encode(p, images, cfg)

    return Encoder(encode, params, _rgbd_spec(name, cfg.image_size, cfg.grid, cfg.dim, weights))


def _rgbd_spec(name, image_size, grid, dim, weights) -> EncoderSpec:
    return EncoderSpec(
        name=name, input_size=(image_size, image_size), channels="rgbd", grid=(grid, grid),
        tokens_per_frame=grid * grid, token_dim=dim,
        input_format="float32 [B, H, W, 4]: RGB in [0, 1], depth in metres (preprocess.rgbd)",
        weights=None if weights is None else str(weights),
    )


def _load_conv(weights, image_size, grid, dim) -> Encoder:
    weights = default_conv_weights() if weights is None else weights
    params, cfg, _ = conv.load(weights)
    asked = {"image_size": image_size, "grid": grid, "dim": dim}
    clash = [f"{k}: file has {getattr(cfg, k)}, asked for {v}" for k, v in asked.items()
             if v is not None and v != getattr(cfg, k)]
    if clash:
        raise ValueError(f"{weights} was trained for another size: " + "; ".join(clash) + " (train one with "
                         "`feelwm fit-encoder --grid G --dim E`, or use a training-free patch_dct)")

    def encode(p, images):
        return conv.encode(p, images, cfg)

    return Encoder(encode, params, _rgbd_spec(CONV, cfg.image_size, cfg.grid, cfg.dim, weights))


def load(name: str, weights=None, *, image_size: int | None = None, grid: int | None = None,
         dim: int | None = None, with_cls: bool = False, convention: str | None = None,
         num_heads: int | None = None) -> Encoder:
    """The encode function, its parameters and its spec.

    ``weights``: a local path (DINOv2 checkpoints, fitted patch encoders, a trained ``patch_conv``: by
    default the one in ``envs/encoders``); never downloaded.
    ``image_size``: input side in pixels (DINOv2: 224; patch encoders: 64). ``grid`` / ``dim``: the
    training-free patch encoders' token grid and width (``options_for(model_cfg)``). ``with_cls``:
    DINOv2 tokens with the CLS token first. ``convention`` / ``num_heads``: see ``dinov2_weights.load``.
    """
    if name in _DINO_NAMES:
        if grid is not None or dim is not None:
            raise ValueError(f"{name}: grid and dim come from the weights and image_size")
        return _load_dinov2(name, weights, image_size, with_cls, convention, num_heads)
    if name in _PATCH_NAMES or name == CONV:
        if with_cls or convention or num_heads:
            raise ValueError(f"{name}: with_cls, convention and num_heads apply to DINOv2 only")
        if name == CONV:
            return _load_conv(weights, image_size, grid, dim)
        return _load_patch(name, weights, image_size, grid, dim)
    raise ValueError(f"unknown encoder {name!r}; choose one of: {', '.join(NAMES)}")


def prepare(spec: EncoderSpec, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
    """Raw frames -> the encoder's input: RGB [B, H, W, 3] uint8 or float in [0, 1], depth [B, H, W] m."""
    if spec.channels == "rgb":
        return preprocess.imagenet(rgb, spec.input_size)
    return preprocess.rgbd_frames(rgb, depth, spec.input_size)


__all__ = [
    "DEFAULT_CPU",
    "Encoder",
    "EncoderSpec",
    "HOW_TO_GET",
    "NAMES",
    "WeightsError",
    "check_matches",
    "default_conv_weights",
    "load",
    "options_for",
    "prepare",
]
