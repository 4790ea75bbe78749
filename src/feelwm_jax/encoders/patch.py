"""Cheap frozen patch encoders for CPU runs on small RGB-D frames.

Each one is a fixed linear map per patch, like a ViT patch embedding without the transformer: the
frame is cut into a ``grid x grid`` array of square patches (row-major, as DINOv2 orders its patch
tokens), each patch's pixels (RGB in [0, 1], depth clipped to ``depth_max`` and scaled to [0, 1]) are
flattened to a K-vector, centred and projected to E dims: ``token = (patch - mean) @ proj``. The kinds
differ only in how ``mean`` and ``proj`` are made:

- ``dct``: training-free; the E / C lowest 2-D DCT-II frequencies of each channel (zig-zag order).
- ``pool``: training-free; the mean of each channel over an s x s sub-grid of cells (E = C s^2).
- ``randproj``: training-free; a seeded Gaussian random projection.
- ``pca`` / ``pca_white``: fitted once on collected frames (``fit_pca``), then frozen and saved beside
  the dataset (``save`` / ``load``); the top-E principal directions of the patch vectors, optionally
  whitened (each direction scaled to unit variance).

All are deterministic, jittable, and a few MFLOP per frame. Shapes: B frames, S x S pixels, C = 4
channels (RGB-D), P = S / grid pixels per patch side, K = P * P * C, N = grid^2 tokens, E token dim.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("dct", "pool", "randproj", "pca", "pca_white")
FITTED = ("pca", "pca_white")
CHANNELS = 4  # RGB + depth
FORMAT = "feelwm_patch_encoder/1"


@dataclass(frozen=True)
class PatchConfig:
    kind: str = "dct"
    image_size: int = 64  # S: frames are S x S (the cpu preset's camera)
    grid: int = 4  # tokens per side: N = grid^2 (cpu preset: 4 x 4 = 16 tokens)
    dim: int = 64  # E (cpu preset: 64; tiny: 2 x 2 grid, 16)
    depth_max: float = 10.0  # metres: depth is clipped here and scaled to [0, 1]; sky / no hit saturates
    seed: int = 0  # randproj only

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown patch encoder kind {self.kind!r}; choose one of {list(KINDS)}")
        if self.grid < 1 or self.image_size % self.grid:
            raise ValueError(f"image_size {self.image_size} must be a positive multiple of grid {self.grid}")
        if not 1 <= self.dim <= self.patch_dim:
            raise ValueError(f"dim must be in [1, {self.patch_dim}] for {self.patch}-px RGB-D patches, got {self.dim}")
        if self.kind == "dct" and self.dim % CHANNELS:
            raise ValueError(f"dct needs dim divisible by {CHANNELS} channels, got {self.dim}")
        if self.kind == "pool":
            s = round((self.dim / CHANNELS) ** 0.5)
            if CHANNELS * s * s != self.dim or self.patch % s:
                raise ValueError(f"pool needs dim = {CHANNELS} s^2 with s dividing the {self.patch}-px patch, "
                                 f"got {self.dim}")
        if self.depth_max <= 0:
            raise ValueError(f"depth_max must be positive, got {self.depth_max}")

    @property
    def patch(self) -> int:
        return self.image_size // self.grid

    @property
    def patch_dim(self) -> int:
        return self.patch * self.patch * CHANNELS

    @property
    def num_tokens(self) -> int:
        return self.grid * self.grid


def normalize(images: jax.Array, cfg: PatchConfig) -> jax.Array:
    """[..., S, S, 4] RGB in [0, 1] + depth metres -> all channels in [0, 1]."""
    depth = jnp.clip(images[..., 3:], 0.0, cfg.depth_max) / cfg.depth_max
    return jnp.concatenate([images[..., :3], depth], axis=-1)


def patches(images: jax.Array, cfg: PatchConfig) -> jax.Array:
    """[B, S, S, 4] -> normalised patch vectors [B, N, K] (patch rows, then columns; pixel order y, x, c)."""
    if images.ndim != 4 or images.shape[1:] != (cfg.image_size, cfg.image_size, CHANNELS):
        raise ValueError(f"images must be [B, {cfg.image_size}, {cfg.image_size}, {CHANNELS}] RGB-D, "
                         f"got {images.shape}")
    b, g, p = images.shape[0], cfg.grid, cfg.patch
    x = normalize(images.astype(jnp.float32), cfg).reshape(b, g, p, g, p, CHANNELS)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, g * g, cfg.patch_dim)


def encode(params: dict, images: jax.Array, cfg: PatchConfig) -> jax.Array:
    """images [B, S, S, 4] (``preprocess.rgbd``) -> tokens [B, N, E]."""
    return jnp.einsum("bnk,ke->bne", patches(images, cfg) - params["mean"], params["proj"])


# ----------------------------------------------------------------------------------------------
# Parameters of the training-free kinds.


def _dct_basis(n: int) -> np.ndarray:
    """Orthonormal DCT-II basis [n (frequency), n (position)]."""
    k, x = np.arange(n)[:, None], np.arange(n)[None, :]
    basis = np.cos(np.pi * (x + 0.5) * k / n) * np.sqrt(2.0 / n)
    basis[0] /= np.sqrt(2.0)
    return basis


def _dct_proj(cfg: PatchConfig) -> np.ndarray:
    p, per_channel = cfg.patch, cfg.dim // CHANNELS
    freqs = sorted(((u, v) for u in range(p) for v in range(p)), key=lambda f: (f[0] + f[1], max(f), f[0]))
    basis = _dct_basis(p)
    proj = np.zeros((p, p, CHANNELS, cfg.dim), np.float64)
    for c in range(CHANNELS):
        for j, (u, v) in enumerate(freqs[:per_channel]):
            proj[:, :, c, c * per_channel + j] = np.outer(basis[u], basis[v])
    return proj.reshape(cfg.patch_dim, cfg.dim)


def _pool_proj(cfg: PatchConfig) -> np.ndarray:
    s = round((cfg.dim / CHANNELS) ** 0.5)
    cell = cfg.patch // s
    proj = np.zeros((cfg.patch, cfg.patch, CHANNELS, s, s, CHANNELS), np.float64)
    for c in range(CHANNELS):
        for i in range(s):
            for j in range(s):
                proj[i * cell:(i + 1) * cell, j * cell:(j + 1) * cell, c, i, j, c] = 1.0 / cell**2
    return proj.reshape(cfg.patch_dim, cfg.dim)


def init_params(cfg: PatchConfig) -> dict:
    """Parameters of a training-free kind (``fit_pca`` makes the fitted ones)."""
    if cfg.kind in FITTED:
        raise ValueError(f"{cfg.kind} is fitted on frames: use fit_pca(frames, cfg), or load(path) a saved fit")
    if cfg.kind == "dct":
        proj = _dct_proj(cfg)
    elif cfg.kind == "pool":
        proj = _pool_proj(cfg)
    else:
        proj = np.random.default_rng(cfg.seed).standard_normal((cfg.patch_dim, cfg.dim)) / np.sqrt(cfg.patch_dim)
    # Centre on mid-grey / mid-range: cosine similarity of all-positive pixel vectors is ~1 for any pair.
    mean = np.full((cfg.patch_dim,), 0.5)
    return {"mean": jnp.asarray(mean, jnp.float32), "proj": jnp.asarray(proj, jnp.float32)}


# ----------------------------------------------------------------------------------------------
# The fitted kinds: PCA of patch vectors, frozen after one fit.


def _top_eigen(cov: np.ndarray, k: int, exact_up_to: int = 2048, iters: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The top-k eigenpairs of a symmetric PSD matrix, eigenvalues descending.

    ``eigh`` up to ``exact_up_to`` rows (1024-dim patches: 0.5 s here); past that (the 2 x 2 grid's
    4096-dim patches: eigh takes ~50 s on 2 cores) a seeded block power iteration with 16 extra
    directions and Rayleigh-Ritz (3.5 s; on synthetic frames its 16 eigenvalues matched eigh's to 1e-9
    relative and its directions to |cos| = 1.0000).
    """
    if len(cov) <= exact_up_to:
        evals, evecs = np.linalg.eigh(cov)
    else:
        q = np.random.default_rng(0).standard_normal((len(cov), min(k + 16, len(cov))))
        for _ in range(iters):
            q, _ = np.linalg.qr(cov @ q)
        evals, small = np.linalg.eigh(q.T @ cov @ q)
        evecs = q @ small
    order = np.argsort(evals)[::-1][:k]
    return evals[order], evecs[:, order]


def fit_pca(images: np.ndarray, cfg: PatchConfig, chunk: int = 256) -> dict:
    """Fit ``pca`` / ``pca_white`` on frames [T, S, S, 4] (all patch positions share one map).

    Deterministic: float64 moments, ``eigh``, each direction's sign fixed so its largest entry is
    positive. Whitening divides by sqrt(eigenvalue + 1e-6 * top eigenvalue).
    """
    if cfg.kind not in FITTED:
        raise ValueError(f"fit_pca fits {FITTED}, not {cfg.kind!r}")
    images = np.asarray(images, np.float32)
    k = cfg.patch_dim
    total, outer, count = np.zeros(k), np.zeros((k, k)), 0
    to_patches = jax.jit(lambda x: patches(x, cfg))
    for start in range(0, len(images), chunk):
        x = np.asarray(to_patches(images[start:start + chunk]), np.float64).reshape(-1, k)
        total += x.sum(0)
        outer += x.T @ x
        count += len(x)
    if count < 2:
        raise ValueError("fit_pca needs frames")
    mean = total / count
    cov = outer / count - np.outer(mean, mean)
    evals, evecs = _top_eigen(cov, cfg.dim)
    signs = np.sign(evecs[np.argmax(np.abs(evecs), axis=0), np.arange(cfg.dim)])
    evecs = evecs * signs
    if cfg.kind == "pca_white":
        evecs = evecs / np.sqrt(np.maximum(evals, 0.0) + 1e-6 * evals[0])
    return {"mean": jnp.asarray(mean, jnp.float32), "proj": jnp.asarray(evecs, jnp.float32)}


def save(path: str | Path, params: dict, cfg: PatchConfig) -> None:
    """safetensors with the config in the metadata: the frozen encoder that a dataset was built with."""
    from safetensors.numpy import save_file

    meta = {"format": FORMAT, "config": json.dumps(dataclasses.asdict(cfg))}
    save_file({k: np.asarray(v, np.float32) for k, v in params.items()}, str(path), metadata=meta)


def read_encoder_file(path: str | Path, fmt: str, what: str, how_to_make: str) -> tuple[dict, dict]:
    """(numpy tensors, metadata) of a saved encoder file whose metadata format is ``fmt``; the errors say
    what is wrong (no file: ``how_to_make``; a damaged file; another kind of file)."""
    from safetensors import safe_open

    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no {what} file at {path}: {how_to_make}")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types on a damaged file
        raise ValueError(f"{path}: not a readable safetensors file ({type(err).__name__}: {err})") from err
    if meta.get("format") != fmt:
        raise ValueError(f"{path} is not a saved {what} (metadata format {meta.get('format')!r})")
    return tensors, meta


def load(path: str | Path) -> tuple[dict, PatchConfig]:
    """(params, config) from ``save``; the error says what is wrong with anything else."""
    params, meta = read_encoder_file(path, FORMAT, "patch encoder", "fit one with feelwm_jax.encoders.patch."
                                     "fit_pca(frames, cfg) and save(path, params, cfg)")
    cfg = PatchConfig(**json.loads(meta["config"]))
    expected = {"mean": (cfg.patch_dim,), "proj": (cfg.patch_dim, cfg.dim)}
    got = {k: tuple(v.shape) for k, v in params.items()}
    if got != expected:
        raise ValueError(f"{path}: tensors {got} do not match its config ({expected})")
    return {k: jnp.asarray(v) for k, v in params.items()}, cfg
