"""Drive B worlds with a policy in compiled chunks, with progress; write the video and the map.

Backs ``feelwm sim``: the host only reads each chunk's log (poses, failures, a few worlds' frames), so the
physics, sensors, controller and camera all run inside one jitted scan per chunk.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from feelwm_jax.schema import robot_schema
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.explore import init_policy_batch, make_drive_chunk
from feelwm_jax.sim.terrain import save_map_png
from feelwm_jax.sim.world import build_world


@dataclass
class DriveResult:
    poses: np.ndarray  # [T, B, 6]
    episodes: np.ndarray  # [T, B] episode index per step
    failures: list = field(default_factory=list)  # (kind, world, episode, time_s, x, y)
    episodes_done: int = 0
    timeouts: int = 0
    arrivals: int = 0
    frames: np.ndarray | None = None  # [T, K, H, W, 3] uint8 of the first K worlds
    wall_s: float = 0.0
    compile_s: float = 0.0
    sim_seconds: float = 0.0


def drive(env_cfg: EnvConfig, num_worlds: int, seconds: float, seed: int = 0, video_worlds: int = 4,
          chunk_seconds: float = 2.0, log=print) -> DriveResult:
    """Run the exploratory policy in ``num_worlds`` worlds for ``seconds`` of simulated time."""
    env = RoughTerrainEnv(env_cfg, num_worlds=num_worlds)
    benv = BatchedEnv(env)
    dt = env.cfg.control_dt
    total = max(1, int(round(seconds / dt)))
    per_chunk = max(1, min(total, int(round(chunk_seconds / dt))))
    render = video_worlds > 0
    chunk = make_drive_chunk(benv, per_chunk, render=render)
    key = jax.random.key(seed)
    k_env, k_pol = jax.random.split(key)
    state = benv.reset_keys(k_env)
    pstate = init_policy_batch(k_pol, num_worlds)
    poses, episodes, frames, failures = [], [], [], []
    done_eps = timeouts = arrivals = 0
    t0 = time.perf_counter()
    compile_s = 0.0
    done_steps = 0
    while done_steps < total:
        tc = time.perf_counter()
        state, pstate, out = chunk(state, pstate)
        out = jax.device_get(out)
        if done_steps == 0:
            compile_s = time.perf_counter() - tc  # includes the first chunk's run
        take = min(per_chunk, total - done_steps)
        poses.append(out["pose"][:take])
        episodes.append(out["episode"][:take])
        if render:
            frames.append(out["rgb"][:take, :video_worlds])
        for t in range(take):
            ended = np.nonzero(out["done"][t])[0]
            for w in ended:
                done_eps += 1
                flags = out["failed"][t, w]
                if not flags.any() and not out["arrived"][t, w]:
                    timeouts += 1
                arrivals += int(out["arrived"][t, w])
                for i, name in enumerate(env.schema.failures):
                    if flags[i]:
                        x, y = out["pose"][t, w, :2]
                        failures.append((name, int(w), int(out["episode"][t, w]), float(out["failure_time"][t, w, i]),
                                         float(x), float(y)))
        done_steps += take
        elapsed = time.perf_counter() - t0
        rate = done_steps * num_worlds * env.cfg.substeps / max(elapsed - compile_s, 1e-9) if done_steps > take else 0
        log(f"[sim] {done_steps * dt:6.1f}/{total * dt:.1f} s simulated x {num_worlds} worlds | "
            f"{elapsed:6.1f} s wall | episodes ended {done_eps} | failures {len(failures)}"
            + (f" | {rate:,.0f} physics steps/s" if rate else " (first chunk includes compilation)"))
    return DriveResult(np.concatenate(poses), np.concatenate(episodes), failures, done_eps, timeouts, arrivals,
                       np.concatenate(frames) if frames else None, time.perf_counter() - t0, compile_s,
                       total * dt)


def write_video(frames: np.ndarray, path, fps: float, scale: int = 4, labels=None) -> Path:
    """An MP4 (opencv, mp4v) of [T, K, H, W, 3] frames tiled side by side, upscaled for viewing."""
    import cv2

    t, k, h, w, _ = frames.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    size = (k * w * scale, h * scale)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise RuntimeError(f"opencv could not open a video writer for {path}")
    for i in range(t):
        tile = np.concatenate(list(frames[i]), axis=1)
        tile = cv2.resize(tile, size, interpolation=cv2.INTER_NEAREST)
        tile = cv2.cvtColor(tile, cv2.COLOR_RGB2BGR)
        for j in range(k):
            text = labels[j] if labels else f"world {j}"
            cv2.putText(tile, f"{text}  t={i / fps:5.1f}s", (j * w * scale + 6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
        writer.write(tile)
    writer.release()
    return path


def run_sim_command(route: str, num_worlds: int, seconds: float, out: str, seed: int = 0, video_worlds: int = 4,
                    episode_seconds: float = 30.0, robot: str = "husky") -> dict:
    """``feelwm sim``: drive, then write sim.mp4, map.png and summary.json into ``out``."""

    log = lambda msg: print(msg, file=sys.stderr, flush=True)
    cfg = EnvConfig(start=route, episode_seconds=episode_seconds, robot=robot)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    video_worlds = min(video_worlds, num_worlds)
    res = drive(cfg, num_worlds, seconds, seed=seed, video_worlds=video_worlds, log=log)
    env_world = build_world(cfg.world, cfg.terrain_seed, cfg.robot)
    files = {}
    if res.frames is not None:
        files["video"] = str(write_video(res.frames, out_dir / "sim.mp4", fps=cfg.control_hz))
    trajectories = []
    for w in range(num_worlds):
        for ep in np.unique(res.episodes[:, w]):
            sel = res.episodes[:, w] == ep
            label = f"world {w}" if ep == res.episodes[0, w] else None
            trajectories.append((label, res.poses[sel, w, :2]))
    files["map"] = str(save_map_png(env_world.terrain, out_dir / "map.png", routes=list(env_world.routes.values()),
                                    trajectories=trajectories,
                                    failures=[(k, x, y) for k, _, _, _, x, y in res.failures],
                                    title=f"feelwm sim --robot {robot} --route {route}: {num_worlds} worlds x "
                                          f"{seconds:.0f} s"))
    counts = {k: sum(1 for f in res.failures if f[0] == k) for k in robot_schema(robot).failures}
    summary = {
        "route": route, "robot": robot, "worlds": num_worlds, "sim_seconds": res.sim_seconds,
        "wall_s": round(res.wall_s, 1),
        "first_chunk_s": round(res.compile_s, 1), "episodes_ended": res.episodes_done, "timeouts": res.timeouts,
        "arrived": res.arrivals,
        "failures": counts, "failures_per_robot_minute": round(len(res.failures) / (num_worlds * seconds / 60), 3),
        "files": files,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
