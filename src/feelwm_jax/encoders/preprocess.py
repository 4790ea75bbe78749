"""Host-side frame preprocessing: batched resize (opencv), ImageNet normalisation, RGB-D stacking.

Frames come from the simulator (``mjx.render``: RGB uint8 [H, W, 3], depth float [H, W] in metres) or
from logs (uint8 PNG/JPEG, or float RGB in [0, 1]). Everything here runs on numpy before the jitted
encoder; the cheap encoders' own normalisation (depth scaling) happens inside their jittable encode
function, so a closed loop can feed rendered frames to them without leaving jit (``rgbd``).

Shapes: B frames, H x W pixels, channels last.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

# ImageNet statistics used by every DINOv2 reference (torchvision / Hugging Face BitImageProcessor).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _size(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def to_float_rgb(frames: np.ndarray) -> np.ndarray:
    """uint8 [0, 255] or float [0, 1] RGB [..., H, W, 3] -> float32 in [0, 1]."""
    frames = np.asarray(frames)
    if frames.shape[-1] != 3:
        raise ValueError(f"RGB frames must end in 3 channels, got shape {frames.shape}")
    if frames.dtype == np.uint8:
        return frames.astype(np.float32) / 255.0
    if not np.issubdtype(frames.dtype, np.floating):
        raise ValueError(f"RGB frames must be uint8 or float in [0, 1], got dtype {frames.dtype}")
    return frames.astype(np.float32)


def resize(frames: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Batched resize of [B, H, W, C] (or [B, H, W]) to ``size`` = (H', W') or an int for square.

    Area averaging when shrinking (no aliasing of fine terrain texture), bicubic when enlarging.
    Frames already at the size are returned unchanged (no copy of the pixels' values).
    """
    frames = np.asarray(frames)
    h, w = _size(size)
    if frames.ndim not in (3, 4):
        raise ValueError(f"frames must be [B, H, W] or [B, H, W, C], got shape {frames.shape}")
    if frames.shape[1:3] == (h, w):
        return frames
    shrink = h * w < frames.shape[1] * frames.shape[2]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
    work = frames.astype(np.float32) if frames.dtype not in (np.uint8, np.float32) else frames
    out = np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in work])
    return out.reshape(frames.shape[0], h, w, *frames.shape[3:])


def imagenet(frames: np.ndarray, size: int | tuple[int, int] = 224) -> np.ndarray:
    """RGB [B, H, W, 3] (uint8 or float in [0, 1]) -> float32 [B, size, size, 3], ImageNet-normalised.

    The whole frame is resized (no centre crop): the spatial layout the goal similarity compares is
    the full camera view.
    """
    rgb = resize(to_float_rgb(frames), size)
    return ((rgb - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)).astype(np.float32)


def rgbd(rgb, depth):
    """RGB [..., H, W, 3] (uint8 or float in [0, 1]) + depth [..., H, W] metres -> float32 [..., H, W, 4].

    jnp, so it also runs inside jit on rendered frames; the cheap encoders take this layout.
    """
    rgb = jnp.asarray(rgb)
    rgb = rgb.astype(jnp.float32) / 255.0 if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
    depth = jnp.asarray(depth, jnp.float32)
    if depth.shape != rgb.shape[:-1]:
        raise ValueError(f"depth {depth.shape} does not match RGB {rgb.shape}")
    return jnp.concatenate([rgb, depth[..., None]], axis=-1)


def rgbd_frames(rgb: np.ndarray, depth: np.ndarray | None, size: int | tuple[int, int]) -> np.ndarray:
    """Host version for logs: resize RGB and depth to ``size`` and stack -> float32 [B, H, W, 4].

    Depth is resized like colour (area averaging when shrinking): each output pixel's depth is the
    mean distance over its footprint, which is what the per-patch encoders average anyway.
    """
    rgb = resize(to_float_rgb(rgb), size)
    if depth is None:
        raise ValueError("this encoder takes RGB-D frames: depth [B, H, W] in metres is required")
    depth = resize(np.asarray(depth, np.float32), size)
    return np.asarray(rgbd(rgb, depth))
