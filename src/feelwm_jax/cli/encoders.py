"""``feelwm encode`` and ``feelwm bench encoders``: registered into the main parser by ``feelwm_jax.cli``.

    feelwm encode --encoder dinov2_vitb14 --weights ~/weights/dinov2-base --images a.png b.png --out tokens.npy
    feelwm encode --encoder patch_dct --images a.png --depth a_depth.npy --out tokens.npy
    feelwm encode --encoder patch_pca_white --fit --weights pca.safetensors --images frames/*.png \\
        --depth frames/*_depth.npy --out tokens.npy     # fit once on these frames, save, encode them

Images: PNG / JPEG (8-bit RGB) or .npy ([H, W, 3] uint8 or float in [0, 1]; [H, W, 4] with depth in
metres as the 4th channel). Depth (RGB-D encoders): .npy in metres, or a 16-bit PNG in millimetres.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

from feelwm_jax import encoders
from feelwm_jax.bench.encoders import bench_encoders
from feelwm_jax.cli import UserError
from feelwm_jax.encoders import patch


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(rgb [H, W, 3] uint8 or float, depth [H, W] metres or None)."""
    if path.suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
        if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
            raise ValueError(f"{path}: want [H, W, 3] RGB or [H, W, 4] RGB-D, got shape {arr.shape}")
        if arr.shape[-1] == 4:
            return arr[..., :3].astype(np.float32), arr[..., 3].astype(np.float32)
        return arr, None

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not an image opencv can read")
    return bgr[..., ::-1].copy(), None


def _read_depth(path: Path) -> np.ndarray:
    if path.suffix == ".npy":
        depth = np.load(path, allow_pickle=False)
    else:

        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"{path}: depth must be .npy metres or a single-channel 16-bit PNG in millimetres")
        depth = depth.astype(np.float32) / 1000.0
    if depth.ndim != 2:
        raise ValueError(f"{path}: depth must be [H, W], got shape {depth.shape}")
    return depth.astype(np.float32)


def _inputs(args, spec) -> np.ndarray:
    """Every image prepared for the encoder, in the order given -> [num_images, H, W, C]."""

    paths = [Path(p) for p in args.images]
    missing = [str(p) for p in paths if not p.is_file()]
    depths = [Path(p) for p in args.depth] if args.depth else None
    if depths is not None:
        missing += [str(p) for p in depths if not p.is_file()]
        if len(depths) != len(paths):
            raise ValueError(f"{len(paths)} images but {len(depths)} depth files")
    if missing:
        raise FileNotFoundError("no such file: " + ", ".join(missing))
    out = []
    for i, path in enumerate(paths):
        rgb, depth = _read_image(path)
        if depths is not None:
            depth = _read_depth(depths[i])
        if spec.channels == "rgbd" and depth is None:
            raise ValueError(f"encoder {spec.name} takes RGB-D: give --depth files or [H, W, 4] .npy images "
                             f"({path} has no depth)")
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise ValueError(f"{path}: depth {depth.shape} does not match the image {rgb.shape[:2]}")
        out.append(encoders.prepare(spec, rgb[None], None if depth is None else depth[None])[0])
    return np.stack(out)


def _fit(args) -> None:
    """Fit a patch PCA encoder on the given frames and save it to --weights."""

    kind = args.encoder.removeprefix("patch_")
    if kind not in patch.FITTED:
        raise ValueError(f"--fit fits {[f'patch_{k}' for k in patch.FITTED]}, not {args.encoder}")
    if not args.weights:
        raise ValueError("--fit needs --weights PATH: where the fitted encoder is saved")
    defaults = patch.PatchConfig()
    cfg = patch.PatchConfig(kind=kind, image_size=args.image_size or defaults.image_size,
                            grid=args.grid or defaults.grid, dim=args.dim or defaults.dim)
    spec = encoders.EncoderSpec(args.encoder, (cfg.image_size,) * 2, "rgbd", (cfg.grid,) * 2, cfg.num_tokens,
                                cfg.dim, "")
    frames = _inputs(args, spec)
    params = patch.fit_pca(frames, cfg)
    Path(args.weights).parent.mkdir(parents=True, exist_ok=True)
    patch.save(args.weights, params, cfg)
    print(f"fitted {args.encoder} on {len(frames)} frames -> {args.weights}", file=sys.stderr)


def cmd_encode(args) -> int:
    try:
        if args.encoder not in encoders.NAMES:
            raise ValueError(f"unknown encoder {args.encoder!r}; choose one of: {', '.join(encoders.NAMES)}")
        if args.fit:
            _fit(args)
        enc = encoders.load(args.encoder, args.weights, image_size=args.image_size, grid=args.grid, dim=args.dim,
                            with_cls=args.with_cls)
        inputs = _inputs(args, enc.spec)
    except (ValueError, FileNotFoundError) as err:
        raise UserError(str(err)) from err
    encode = jax.jit(enc.encode)
    t0 = time.perf_counter()
    chunks = []
    for start in range(0, len(inputs), args.batch_size):
        chunks.append(np.asarray(encode(enc.params, inputs[start:start + args.batch_size]), np.float32))
        if len(inputs) > args.batch_size:
            print(f"encoded {min(start + args.batch_size, len(inputs))}/{len(inputs)}", file=sys.stderr, flush=True)
    tokens = np.concatenate(chunks)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, tokens)
    print(json.dumps({**enc.spec.to_dict(), "num_images": len(tokens), "out": str(out),
                      "shape": list(tokens.shape), "seconds": round(time.perf_counter() - t0, 3)}))
    return 0


def cmd_bench_encoders(args) -> int:
    result = bench_encoders(dino_archs=args.dino, dino_sizes=args.dino_sizes, dino_batch=args.dino_batch,
                            patch_batches=args.patch_batches, iters=args.iters, ranking_routes=args.ranking_routes,
                            throughput=not args.ranking_only, rendered=args.rendered)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def register(add) -> None:
    e = add(('encode',))
    e.add_argument("--encoder", required=True, help="dinov2, dinov2_vit{s,b,l,g}14[_reg], patch_conv (CPU "
                                                    "default), patch_dct, patch_pool, patch_randproj, patch_pca_white, "
                                                    "patch_pca")
    e.add_argument("--weights", default=None, help="local weights (DINOv2 checkpoint, fitted patch encoder, a "
                                                   "trained patch_conv other than the shipped one)")
    e.add_argument("--images", nargs="+", required=True, help="PNG/JPEG or .npy frames, encoded in this order")
    e.add_argument("--depth", nargs="+", default=None, help="depth per image: .npy metres or 16-bit PNG mm")
    e.add_argument("--out", required=True, help="tokens .npy: float32 [num_images, tokens, dim]")
    e.add_argument("--image-size", type=int, default=None, help="encoder input side (DINOv2 224, patch 64)")
    e.add_argument("--grid", type=int, default=None, help="patch encoders: tokens per side (cpu preset 4)")
    e.add_argument("--dim", type=int, default=None, help="patch encoders: token width (cpu preset 64)")
    e.add_argument("--with-cls", action="store_true", help="DINOv2: put the CLS token first")
    e.add_argument("--fit", action="store_true", help="fit a patch PCA encoder on --images, save it to --weights")
    e.add_argument("--batch-size", type=int, default=32)
    e.set_defaults(func=cmd_encode)

    b = add(('bench', 'encoders'))
    b.add_argument("--dino", nargs="*", default=["vits14", "vitb14"], help="DINOv2 archs at random init")
    b.add_argument("--dino-sizes", type=int, nargs="*", default=[224, 112])
    b.add_argument("--dino-batch", type=int, default=8)
    b.add_argument("--patch-batches", type=int, nargs="*", default=[1, 64, 256])
    b.add_argument("--iters", type=int, default=5, help="timed steady-state calls per entry")
    b.add_argument("--ranking-routes", type=int, default=12, help="synthetic routes for the ranking (0: skip)")
    b.add_argument("--rendered", action="store_true",
                   help="also the ranking on simulator frames along the three routes (~6 min on 2 CPU cores)")
    b.add_argument("--ranking-only", action="store_true", help="skip the images/s measurements")
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.set_defaults(func=cmd_bench_encoders)
