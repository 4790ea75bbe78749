"""DINOv2 vision transformers (S/14, B/14, L/14, g/14, with or without registers) as pure functions.

``forward(params, images, cfg)`` computes what the reference ``DinoVisionTransformer.forward_features``
(and Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel``) computes: patch embedding, CLS token,
position embeddings (interpolated to the input's patch grid), register tokens, ``depth`` pre-norm blocks
with layer-scale (GELU MLP, or the SwiGLU MLP of ViT-g/14), and the final LayerNorm. It returns the
final-norm patch tokens (``x_norm_patchtokens``) and the final-norm CLS token.

Shapes: B images, H x W pixels (NHWC, ImageNet-normalised RGB), p patch size, (gh, gw) = (H // p, W // p)
patch grid, N = gh * gw patch tokens, R register tokens, D width, M x M the grid the position embeddings
were trained on (37 x 37 for the published 518-px checkpoints).

Parameter pytree (every linear ``w`` is [in, out], ``nn.dense`` layout; blocks stacked on a leading
layer axis L and run with ``lax.scan``, so one block is compiled whatever the depth)::

    patch_embed   {w [p, p, C, D], b [D]}
    cls_token     [D]
    pos_embed     [1 + M * M, D]            (CLS position first)
    register_tokens [R, D]                  (R may be 0)
    blocks        {norm1 {scale, bias} [L, D], attn {q, k, v, o} {w [L, D, D], b [L, D]}, ls1 [L, D],
                   norm2, mlp {fc1, fc2} | {w1, w2, w3} (SwiGLU: silu(x w1) * (x w2) -> w3), ls2 [L, D]}
    norm          {scale, bias} [D]

Position-embedding interpolation follows the checkpoint's own convention (see ``DinoV2Config``): it is
done as torch's ``F.interpolate(mode="bicubic", align_corners=False)`` does it, written as two
separable resampling matrices (``resize_matrix``) computed in numpy from static shapes. jax.image.resize
is not used: its cubic kernel is Keys' a = -0.5, torch's non-antialiased bicubic uses a = -0.75.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import nn

Params = dict

# The published DINOv2 models: width, depth, heads, MLP hidden and MLP kind. Every one uses 64-wide
# heads, patch 14 and position embeddings for a 37 x 37 grid (518 px), and layer-scale.
ARCHS: dict[str, dict] = {
    "vits14": dict(dim=384, depth=12, num_heads=6, mlp_hidden=1536, swiglu=False),
    "vitb14": dict(dim=768, depth=12, num_heads=12, mlp_hidden=3072, swiglu=False),
    "vitl14": dict(dim=1024, depth=24, num_heads=16, mlp_hidden=4096, swiglu=False),
    # ViT-g/14: SwiGLU with 2/3 of 4 x 1536, rounded up to a multiple of 8 = 4096 (both references).
    "vitg14": dict(dim=1536, depth=40, num_heads=24, mlp_hidden=4096, swiglu=True),
}

# The published "with registers" checkpoints carry 4 register tokens.
PUBLISHED_REGISTERS = 4


@dataclass(frozen=True)
class DinoV2Config:
    """A DINOv2 ViT. Static (hashable): pass it as a static argument of jitted functions.

    Position-embedding interpolation conventions (both references call torch bicubic,
    align_corners=False, and skip interpolation when the patch grid already is M x M):

    - ``interpolate_offset == 0``: resample to the output size (Hugging Face, and the original
      DINOv2 code for the register models).
    - ``interpolate_offset > 0``: the original DINOv2 code for the models without registers
      (offset 0.1): ``scale_factor = (g + offset) / M`` per axis, which torch uses for the sampling
      positions (source = (dst + 0.5) * M / (g + offset) - 0.5), so the result differs slightly from
      resampling by size.
    - ``interpolate_antialias``: torch's antialiased bicubic (a = -0.5, widened support when
      downsampling): the register models in both references. Hugging Face ``Dinov2Model`` and the
      original models without registers use the plain bicubic (a = -0.75, clamped borders).
    """

    dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_hidden: int = 3072
    swiglu: bool = False
    patch_size: int = 14
    in_chans: int = 3
    pos_grid: int = 37  # M: position embeddings for M x M patches (+1 CLS)
    num_registers: int = 0
    layer_norm_eps: float = 1e-6
    interpolate_offset: float = 0.0
    interpolate_antialias: bool = False

    def __post_init__(self) -> None:
        if self.dim % self.num_heads:
            raise ValueError(f"dim {self.dim} is not divisible by num_heads {self.num_heads}")
        for name in ("dim", "depth", "num_heads", "mlp_hidden", "patch_size", "in_chans", "pos_grid"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_registers < 0 or self.interpolate_offset < 0:
            raise ValueError("num_registers and interpolate_offset must be >= 0")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid of an input; the patch conv drops the pixels past the last whole patch."""
        return height // self.patch_size, width // self.patch_size


def config(arch: str, registers: bool = False) -> DinoV2Config:
    """A published architecture (``vits14`` ... ``vitg14``) with the original code's interpolation
    convention for it (offset 0.1 plain bicubic without registers; antialiased, by size, with)."""
    if arch not in ARCHS:
        raise ValueError(f"unknown DINOv2 architecture {arch!r}; choose one of {sorted(ARCHS)}")
    return DinoV2Config(
        **ARCHS[arch],
        num_registers=PUBLISHED_REGISTERS if registers else 0,
        interpolate_offset=0.0 if registers else 0.1,
        interpolate_antialias=registers,
    )


# ----------------------------------------------------------------------------------------------
# Torch-compatible bicubic resampling as a matrix (numpy, static shapes).


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
    """Keys' cubic convolution kernel with coefficient ``a`` (torch: -0.75 plain, -0.5 antialiased)."""
    x = np.abs(x)
    inner = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    outer = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return np.where(x < 1.0, inner, np.where(x < 2.0, outer, 0.0))


def resize_matrix(n_in: int, n_out: int, *, antialias: bool = False, scale_factor: float | None = None) -> np.ndarray:
    """[n_out, n_in] weights with ``out = W @ in`` equal to torch's 1-D bicubic resampling.

    Matches ``F.interpolate(mode="bicubic", align_corners=False, antialias=..., size=... or
    scale_factor=...)`` along one axis (tests check it against torch). ``scale_factor`` only changes
    the sampling positions (torch uses 1 / scale_factor as the step when it is given).
    """
    # torch computes the step in float32 for float32 inputs: keep it, the offset convention is sensitive.
    step = np.float32(1.0 / scale_factor) if scale_factor else np.float32(n_in / n_out)
    w = np.zeros((n_out, n_in), np.float64)
    if not antialias:
        src = step * (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) - np.float32(0.5)
        base = np.floor(src)
        t = (src - base).astype(np.float64)
        rows = np.arange(n_out)
        for k in range(-1, 3):  # 4 taps, indices clamped to the border (torch's upsample_bicubic2d)
            idx = np.clip(base.astype(np.int64) + k, 0, n_in - 1)
            np.add.at(w, (rows, idx), _cubic(t - k, -0.75))
        return w.astype(np.float32)
    if n_in == n_out:  # torch's antialiased kernel copies an axis whose size does not change
        return np.eye(n_in, dtype=np.float32)
    # torch's separable antialiased kernel (PIL's): support widened by the step when downsampling,
    # taps truncated to the input and renormalised.
    step = float(step)
    support = 2.0 * step if step >= 1.0 else 2.0
    inv = 1.0 / step if step >= 1.0 else 1.0
    for i in range(n_out):
        center = step * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        taps = _cubic((np.arange(lo, hi) - center + 0.5) * inv, -0.5)
        w[i, lo:hi] = taps / taps.sum()
    return w.astype(np.float32)


def interpolate_pos_embed(pos_embed: jax.Array, pixels: tuple[int, int], cfg: DinoV2Config) -> jax.Array:
    """pos_embed [1 + M * M, D] -> [1 + gh * gw, D] for an H x W input (CLS position kept).

    Both references skip the interpolation only when the grid is M x M *and* the input is square.
    """
    m = cfg.pos_grid
    gh, gw = cfg.grid(*pixels)
    if (gh, gw) == (m, m) and pixels[0] == pixels[1]:
        return pos_embed
    scales = [None, None]
    if cfg.interpolate_offset:
        scales = [(gh + cfg.interpolate_offset) / m, (gw + cfg.interpolate_offset) / m]
        # torch derives the output size from the scale factor; the reference asserts it equals the grid.
        if (math.floor(m * scales[0]), math.floor(m * scales[1])) != (gh, gw):
            raise ValueError(f"interpolate_offset {cfg.interpolate_offset} gives no {gh}x{gw} grid from {m}x{m}")
    wh = resize_matrix(m, gh, antialias=cfg.interpolate_antialias, scale_factor=scales[0])
    ww = resize_matrix(m, gw, antialias=cfg.interpolate_antialias, scale_factor=scales[1])
    patch = pos_embed[1:].astype(jnp.float32).reshape(m, m, -1)
    patch = jnp.einsum("ij,jkd,lk->ild", wh, patch, ww, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([pos_embed[:1], patch.reshape(gh * gw, -1).astype(pos_embed.dtype)], axis=0)


# ----------------------------------------------------------------------------------------------
# Parameters and forward pass.


def init_params(key, cfg: DinoV2Config) -> Params:
    """Random weights in the DINOv2 layout (ViT init std 0.02, layer-scale 1): for benchmarks and tests."""
    d, p = cfg.dim, cfg.patch_size

    def ln():
        return nn.init_layernorm(d)

    if cfg.swiglu:
        mlp = {"w1": nn.init_dense(d, cfg.mlp_hidden), "w2": nn.init_dense(d, cfg.mlp_hidden),
               "w3": nn.init_dense(cfg.mlp_hidden, d)}
    else:
        mlp = nn.init_mlp(d, cfg.mlp_hidden)
    block = {"norm1": ln(), "attn": nn.init_attention(d), "ls1": nn.Init((d,), value=1.0),
             "norm2": ln(), "mlp": mlp, "ls2": nn.Init((d,), value=1.0)}
    spec = {
        "patch_embed": {"w": nn.normal((p, p, cfg.in_chans, d)), "b": nn.Init((d,))},
        "cls_token": nn.normal((d,)),
        "pos_embed": nn.normal((1 + cfg.pos_grid**2, d)),
        "register_tokens": nn.normal((cfg.num_registers, d)) if cfg.num_registers else nn.Init((0, d)),
        "blocks": nn.stack(block, cfg.depth),
        "norm": ln(),
    }
    return nn.materialize(key, spec)


def _block(p: Params, x: jax.Array, cfg: DinoV2Config) -> jax.Array:
    """One pre-norm block on x [S, D]: x + ls1 * attn(norm1 x); x + ls2 * mlp(norm2 x)."""
    h = nn.layernorm(p["norm1"], x, cfg.layer_norm_eps)
    x = x + p["ls1"] * nn.attention(p["attn"], h, h, None, cfg.num_heads)
    h = nn.layernorm(p["norm2"], x, cfg.layer_norm_eps)
    if cfg.swiglu:
        h = nn.dense(p["mlp"]["w3"], jax.nn.silu(nn.dense(p["mlp"]["w1"], h)) * nn.dense(p["mlp"]["w2"], h))
    else:
        # Exact (erf) GELU: the references use it, and parity to 1e-4 needs it.
        h = nn.dense(p["mlp"]["fc2"], jax.nn.gelu(nn.dense(p["mlp"]["fc1"], h), approximate=False))
    return x + p["ls2"] * h


def embed(params: Params, image: jax.Array, cfg: DinoV2Config) -> jax.Array:
    """One image [H, W, C] -> the block input [1 + R + N, D]: CLS, registers, patches (row-major)."""
    p = cfg.patch_size
    gh, gw = cfg.grid(image.shape[0], image.shape[1])
    x = image[: gh * p, : gw * p].reshape(gh, p, gw, p, cfg.in_chans)
    patches = jnp.einsum("hpwqc,pqcd->hwd", x, params["patch_embed"]["w"]) + params["patch_embed"]["b"]
    pos = interpolate_pos_embed(params["pos_embed"], (image.shape[0], image.shape[1]), cfg)
    cls = (params["cls_token"] + pos[0])[None]
    tokens = patches.reshape(gh * gw, cfg.dim) + pos[1:]
    # Registers are added after the position embeddings and get none (both references).
    return jnp.concatenate([cls, params["register_tokens"], tokens], axis=0)


def forward_single(params: Params, image: jax.Array, cfg: DinoV2Config) -> tuple[jax.Array, jax.Array]:
    """One image [H, W, C] -> (patch tokens [N, D], CLS token [D]), both after the final norm."""
    x = embed(params, image, cfg)
    x, _ = jax.lax.scan(lambda h, blk: (_block(blk, h, cfg), None), x, params["blocks"])
    x = nn.layernorm(params["norm"], x, cfg.layer_norm_eps)
    return x[1 + cfg.num_registers :], x[0]


def forward(params: Params, images: jax.Array, cfg: DinoV2Config) -> tuple[jax.Array, jax.Array]:
    """images [B, H, W, C] (ImageNet-normalised) -> (x_norm_patchtokens [B, N, D], x_norm_clstoken [B, D])."""
    if images.ndim != 4 or images.shape[-1] != cfg.in_chans:
        raise ValueError(f"images must be [B, H, W, {cfg.in_chans}], got {images.shape}")
    if min(cfg.grid(images.shape[1], images.shape[2])) < 1:
        raise ValueError(f"images {images.shape[1]}x{images.shape[2]} are smaller than one {cfg.patch_size}-px patch")
    return jax.vmap(lambda im: forward_single(params, im, cfg))(images)


def encode(params: Params, images: jax.Array, cfg: DinoV2Config) -> jax.Array:
    """images [B, H, W, C] -> the final-norm patch tokens [B, N, D] (what the world model consumes)."""
    return forward(params, images, cfg)[0]


def flops_per_image(cfg: DinoV2Config, height: int, width: int) -> float:
    """Matmul FLOPs of one forward (patch embedding, projections, attention scores, MLP)."""
    gh, gw = cfg.grid(height, width)
    n, s, d = gh * gw, 1 + cfg.num_registers + gh * gw, cfg.dim
    mlp = (3 if cfg.swiglu else 2) * d * cfg.mlp_hidden
    per_block = 2 * s * (4 * d * d + mlp) + 2 * 2 * s * s * d
    return float(2 * n * cfg.patch_size**2 * cfg.in_chans * d + cfg.depth * per_block)


def shapes(cfg: DinoV2Config) -> dict:
    """The parameter pytree's shapes (ShapeDtypeStructs), without allocating it."""
    return jax.eval_shape(lambda: init_params(jax.random.key(0), cfg))
