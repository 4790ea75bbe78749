"""Driving episodes written through the real MCAP writer, with a known trajectory (an arc), and a small dataset
built from them: shared by the dataset, physical-future and open-loop tests."""

import numpy as np

from feelwm_jax.data.dataset import build_dataset
from feelwm_jax.data.mcap_io import EpisodeRecord, write_episode
from feelwm_jax.schema import PROPRIO_CHANNELS

CH = {n: i for i, n in enumerate(PROPRIO_CHANNELS)}


def true_pose(t):
    """An arc at 0.6 m/s turning at 0.2 rad/s: (x, y, yaw) at times t."""
    yaw = 0.2 * t
    return np.stack([3.0 * np.sin(yaw), 3.0 * (1 - np.cos(yaw)), yaw], -1)


def make_record(seconds: float, seed: int, failure_at: float | None = None) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    s = int(round(seconds * 100))
    t = (np.arange(s) + 1) * 0.01
    pose = true_pose(t)
    samples = np.zeros((s, 21), np.float32)
    samples[:, CH["acc_z"]] = 9.81 + 0.3 * np.sin(2 * np.pi * 5 * t)
    samples[:, CH["gyro_z"]] = 0.2
    samples[:, CH["vel_x"]] = 0.6
    samples[:, CH["yaw"]] = (pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    samples[:, CH["wheel_vel_fl"]:CH["wheel_vel_rr"] + 1] = 0.6 / 0.165
    samples[:, CH["ground_speed"]] = 0.6
    positions = np.concatenate([pose[:, :2], np.zeros((s, 1))], 1)
    f = s // 10
    frame_times = t[9::10][:f]
    rgb = rng.integers(0, 255, (f, 64, 64, 3), dtype=np.uint8)
    rgb[:, :, :, 1] = (np.arange(f) * 7 % 255)[:, None, None]  # frames differ over time
    depth = np.full((f, 64, 64), 5.0, np.float32)
    a = f
    failures = [("collision", failure_at)] if failure_at is not None else []
    return EpisodeRecord(
        meta={"robot": "husky", "world": "offroad", "route": "park", "seed": str(seed)},
        sample_times=t, samples=samples, positions=positions, frame_times=frame_times, rgb=rgb, depth=depth,
        action_times=frame_times - 0.1, actions=np.tile([0.06, 0.0, 0.02, 0.1], (a, 1)).astype(np.float32),
        commands=np.tile([0.6, 0.2], (a, 1)).astype(np.float32), failures=failures,
        end_reason="collision" if failures else "timeout")


def write_small_dataset(episodes_dir, out, episodes: int = 5, seconds: float = 12.0) -> dict:
    """``episodes`` arc episodes (every second one ending in a collision) encoded with the tiny preset's
    patch_dct (4 tokens x 16); a quarter held out. Returns the manifest."""
    episodes_dir.mkdir(parents=True, exist_ok=True)
    for i in range(episodes):
        write_episode(episodes_dir / f"episode_{i:05d}.mcap",
                      make_record(seconds, seed=i, failure_at=seconds - 0.5 if i % 2 else None))
    return build_dataset(episodes_dir, out, "patch_dct", encoder_options={"grid": 2, "dim": 16}, val_fraction=0.25,
                         log=lambda m: None)
