"""Rendered RGB-D frames along the routes' reference lines, for the goal-ranking measurement.

``drive_reference(cfg)`` starts one world per (route, start arc-length, lateral offset) on the route's
safe reference line, facing along it, drives all of them in one batch with the privileged reference
follower (``sim.explore.reference_action``, pure pursuit at a constant speed) and renders the camera
after every control step. Drives of one (route, start) form a segment: the same stretch of the route
seen from a few lateral starting offsets (the follower pulls each back onto the line within a few
metres, so the views converge but never coincide). A world's frames stop at its first ``done``
(arrival at the route's final goal, a failure or the time limit); the frames after it belong to a
restarted episode elsewhere.

``ranking_inputs(segments)`` turns segments into what ``ranking.evaluate`` takes, as
``synthetic_frames`` routes are: [(RGB-D [T, H, W, 4], poses [T, 3] (x, y, yaw))].

Shapes: B worlds, T frames of a segment, H x W camera pixels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.encoders import preprocess
from feelwm_jax.schema import FAILURES
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.explore import init_policy_batch, make_drive_chunk, reference_action
from feelwm_jax.sim.world import build_world


@dataclass(frozen=True)
class DriveConfig:
    routes: tuple[str, ...] = ("park",)  # names in the world's routes (env.route_names)
    offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)  # m, lateral start offsets (left of the line positive)
    start_every: float = 12.0  # m of reference line between a route's start arc-lengths (0, 12, 24, ...)
    start_s: tuple[float, ...] | None = None  # explicit start arc-lengths (m) instead of every start_every
    seconds: float = 20.0  # simulated time per drive
    speed: float = 0.6  # m/s, the follower's constant speed
    chunk_seconds: float = 5.0  # simulated time per compiled drive chunk
    world: str = "offroad"
    terrain_seed: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.routes or not self.offsets:
            raise ValueError("need at least one route and one offset")
        if self.seconds <= 0 or self.chunk_seconds <= 0 or self.start_every <= 0:
            raise ValueError("seconds, chunk_seconds and start_every must be positive")


class Segment(NamedTuple):
    """The frames of all drives that started at one arc-length of one route, drive after drive."""

    route: str
    start_s: float  # m along the reference line
    rgb: np.ndarray  # [T, H, W, 3] uint8
    depth: np.ndarray  # [T, H, W] float32 metres (0 where the ray hits nothing: the sky)
    poses: np.ndarray  # [T, 3] (x, y, yaw)
    drive: np.ndarray  # [T] int32: which world (drive) each frame is from, unique across segments
    offsets: tuple[float, ...]  # per drive, in order: its lateral start offset (m)
    ended: tuple[str, ...]  # per drive: "running", "arrived", "failed: KIND" or "timeout" where its frames stop


def start_poses(reference, length_needed: float, start_every: float, offsets,
                start_s=None) -> list[tuple[float, float, tuple]]:
    """(start arc-length, offset, (x, y, yaw)) for every start on a reference polyline [K, 2].

    Starts every ``start_every`` metres while at least ``length_needed`` metres of line remain (always
    at least the one at 0), or at the arc-lengths ``start_s``; the offset moves the start sideways (to
    the left for positive), the heading follows the line there.
    """
    ref = np.asarray(reference, np.float64)
    seg = np.diff(ref, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    if start_s is None:
        starts = [0.0] + [s for s in np.arange(start_every, total, start_every) if total - s >= length_needed]
    else:
        starts = [float(np.clip(s, 0.0, total)) for s in start_s]
    out = []
    for s in starts:
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        t = (s - cum[i]) / seg_len[i]
        xy = ref[i] + t * seg[i]
        yaw = math.atan2(seg[i, 1], seg[i, 0])
        normal = np.array([-math.sin(yaw), math.cos(yaw)])
        for off in offsets:
            x, y = xy + off * normal
            out.append((float(s), float(off), (float(x), float(y), yaw)))
    return out


def drive_reference(cfg: DriveConfig = DriveConfig(), log=None) -> list[Segment]:
    """Drive every (route, start, offset) world with the reference follower; the frames per segment.

    ``log(message)`` gets progress (compile and drive times). One batch of worlds: a physics step costs
    about the same for a few worlds as for dozens on CPU, so more starts cost little more wall time.
    """
    # The simulator (MuJoCo, Warp) is imported here: the rest of the encoders package does without it.

    log = log or (lambda _: None)
    t0 = time.perf_counter()
    # The episode limit lies past the drive's end: no drive is cut short by it.
    env_cfg = EnvConfig(world=cfg.world, terrain_seed=cfg.terrain_seed, episode_seconds=cfg.seconds + 10.0)
    world = build_world(env_cfg.world, env_cfg.terrain_seed, env_cfg.robot)
    names = tuple(world.routes)
    starts = []  # (route index, route name, start_s, offset index, pose)
    for name in cfg.routes:
        if name not in world.routes:
            raise ValueError(f"unknown route {name!r}; valid: {', '.join(names)}")
        for s, off, pose in start_poses(world.routes[name].reference, 0.5 * cfg.start_every, cfg.start_every,
                                        cfg.offsets, cfg.start_s):
            starts.append((names.index(name), name, s, cfg.offsets.index(off), pose))
    num = len(starts)
    env = RoughTerrainEnv(env_cfg, num_worlds=num, world=world)
    assert env.route_names == names, (env.route_names, names)
    benv = BatchedEnv(env)
    dt = env.cfg.control_dt
    total = max(1, round(cfg.seconds / dt))
    chunks = math.ceil(total / max(1, round(cfg.chunk_seconds / dt)))
    per_chunk = math.ceil(total / chunks)  # equal chunks covering the drive: one compile, little overrun
    speed = cfg.speed
    chunk = make_drive_chunk(benv, per_chunk, policy=lambda p, s: reference_action(env, p, s, speed=speed),
                             render=True)
    k_reset, k_pol = jax.random.split(jax.random.key(cfg.seed))
    state = benv.reset_at(jax.random.split(k_reset, num), jnp.asarray([p for *_, p in starts], jnp.float32),
                          jnp.asarray([r for r, *_ in starts], jnp.int32))
    pstate = init_policy_batch(k_pol, num)
    logs, done_steps = [], 0
    while done_steps < total:
        tc = time.perf_counter()
        state, pstate, out = chunk(state, pstate)
        out = jax.device_get({k: out[k] for k in ("rgb", "depth", "pose", "done", "failed", "arrived")})
        logs.append(out)
        done_steps += per_chunk
        log(f"rendered routes: {min(done_steps, total)}/{total} steps of {num} worlds "
            f"({time.perf_counter() - tc:.1f} s{' incl. compile' if len(logs) == 1 else ''})")
        if np.all(np.any(np.concatenate([o["done"] for o in logs]), axis=0)):
            break
    cat = {k: np.concatenate([o[k] for o in logs])[:total] for k in logs[0]}
    log(f"rendered routes: {num} worlds x {len(cat['done'])} steps in {time.perf_counter() - t0:.1f} s")

    segments = []
    for key in dict.fromkeys((name, s) for _, name, s, _, _ in starts):
        rgb, depth, poses, drive, ended, offsets = [], [], [], [], [], []
        for w, (_, name, s, oi, _) in enumerate(starts):
            if (name, s) != key:
                continue
            done = cat["done"][:, w]
            stop = int(np.argmax(done)) if done.any() else len(done)  # the done frame is terminal: dropped
            rgb.append(cat["rgb"][:stop, w])
            depth.append(cat["depth"][:stop, w])
            poses.append(cat["pose"][:stop, w][:, [0, 1, 5]])
            drive.append(np.full(stop, w, np.int32))
            offsets.append(cfg.offsets[oi])
            if not done.any():
                ended.append("running")
            elif cat["failed"][stop, w].any():
                kinds = [f for f, x in zip(FAILURES, cat["failed"][stop, w], strict=True) if x]
                ended.append("failed: " + ",".join(kinds))
            else:
                ended.append("arrived" if cat["arrived"][stop, w] else "timeout")
        segments.append(Segment(key[0], key[1], np.concatenate(rgb), np.concatenate(depth).astype(np.float32),
                                np.concatenate(poses).astype(np.float64), np.concatenate(drive), tuple(offsets),
                                tuple(ended)))
    return segments


def ranking_inputs(segments, every: int = 1, cross_drive: bool = False) -> list[tuple]:
    """Per segment, every ``every``-th frame: (RGB-D [T', H, W, 4] float32 (``preprocess.rgbd``),
    poses [T', 3]), the routes ``ranking.evaluate`` and ``benchmark.compare_patch_encoders`` take;
    ``cross_drive``: with the drive index [T'] third, so near frames must come from another drive."""
    out = []
    for s in segments:
        item = (np.asarray(preprocess.rgbd(s.rgb[::every], s.depth[::every])), s.poses[::every])
        out.append(item + (s.drive[::every],) if cross_drive else item)
    return out
