"""The legged robot's trot in the MJX env (``EnvConfig(robot="anymal")``) on slopes and on the map's routes:
velocity tracking and falls per minute (issue 16's terrain measurements; ``benchmarks/legged_terrain.py``).

- **Slopes**: one map of parallel 16 m-wide strips, each a plane rising along +x at its own angle (0, 10, 20,
  30 deg by default); in every strip robots walk uphill (+x), downhill (-x) and across (+y), holding their
  heading by pure pursuit of a point far ahead, at a commanded speed.
- **Routes**: the offroad map's routes (park, forest, hill), the privileged reference-line follower
  (``sim.explore.reference_action``) at a commanded speed.

Tracking error: the forward speed (pose change along the heading over 0.5 s, one gait period) against the
speed the env commanded, RMS over every world and time after the first ``settle_s`` of each episode.
A fall is a ``rollover`` or ``fall`` failure; episodes restart (auto-reset) after any failure or arrival.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.sim import control as ctl
from feelwm_jax.sim import explore
from feelwm_jax.sim import terrain as terrain_mod
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.locomotion import TrotConfig
from feelwm_jax.sim.routes import Route
from feelwm_jax.sim.world import compile_world

STRIP_WIDTH_M, RAMP_LENGTH_M, RESOLUTION_M = 16.0, 40.0, 0.1
DIRECTIONS = {"up": 0.0, "down": np.pi, "across": np.pi / 2}


def slope_terrain(angles_deg=(0.0, 10.0, 20.0, 30.0)) -> terrain_mod.Terrain:
    """Strip k (y in [16 k, 16 (k + 1)) m) is the plane h = tan(angle_k) x for x in [0, 40] m; no obstacles."""
    nx = int(round(RAMP_LENGTH_M / RESOLUTION_M)) + 1
    ny = int(round(len(angles_deg) * STRIP_WIDTH_M / RESOLUTION_M)) + 1
    x = np.arange(nx) * RESOLUTION_M
    y = np.arange(ny) * RESOLUTION_M
    strip = np.minimum((y / STRIP_WIDTH_M).astype(int), len(angles_deg) - 1)
    heights = (np.tan(np.deg2rad(np.asarray(angles_deg)))[strip][:, None] * x[None, :]).astype(np.float32)
    slope = np.broadcast_to(np.asarray(angles_deg, np.float32)[strip][:, None], heights.shape).copy()
    texture = np.full((64, 64, 3), (80, 115, 50), np.uint8)
    return terrain_mod.Terrain(name="slopes", origin=(0.0, 0.0), resolution=RESOLUTION_M, heights=heights,
                               roughness=np.zeros_like(heights), slope_deg=slope,
                               hazard=np.zeros(heights.shape, bool), texture=texture, obstacles=(),
                               regions={"slopes": (0.0, RAMP_LENGTH_M)})


def slope_starts(angles_deg, per_direction: int):
    """[(angle, direction, x, y, yaw)] of every walker: up from x = 6, down from x = 34, across from the
    strip's lower edge + 2 m, side by side 1.5 m apart (3.5 m for the walkers going across)."""
    out = []
    for k, a in enumerate(angles_deg):
        y0 = k * STRIP_WIDTH_M
        for d, yaw in DIRECTIONS.items():
            for i in range(per_direction):
                if d == "across":
                    x, y = 8.0 + 3.5 * i, y0 + 2.0
                else:
                    x, y = (6.0 if d == "up" else 34.0), y0 + 2.5 + 1.5 * i
                out.append((float(a), d, x, y, yaw))
    return out


def _tracking(log, control_dt: float, settle_s: float, window_steps: int = 5) -> dict:
    """Forward-speed and yaw-rate tracking over ``window_steps`` control steps, per world, from a drive log."""
    pose, cmd, ep, t = log["pose"], log["command"], log["episode"], log["time"]
    yaw = np.unwrap(pose[..., 5], axis=0)
    dxy = pose[window_steps:, :, :2] - pose[:-window_steps, :, :2]
    mid_yaw = 0.5 * (yaw[window_steps:] + yaw[:-window_steps])
    span = window_steps * control_dt
    vx = (dxy[..., 0] * np.cos(mid_yaw) + dxy[..., 1] * np.sin(mid_yaw)) / span
    wz = (yaw[window_steps:] - yaw[:-window_steps]) / span
    # The command held over the window (the env's (v, omega) of each step), averaged.
    c = np.stack([cmd[i + 1:i + 1 + len(vx)] for i in range(window_steps)]).mean(0)
    keep = (ep[window_steps:] == ep[:-window_steps]) & (t[:-window_steps] >= settle_s)
    return {"vx_err": (vx - c[..., 0])[keep], "wz_err": (wz - c[..., 1])[keep], "vx": vx[keep],
            "cmd_v": c[..., 0][keep]}


def _failures(log, kinds) -> tuple[dict, int]:
    """Failure counts by kind (a kind counted once per episode it occurred in), and the episodes that ended
    in a fall (``rollover`` or ``fall``, counted once when both fired)."""
    done, failed = log["done"], log["failed"]
    counts = dict.fromkeys(kinds, 0)
    fell = [i for i, k in enumerate(kinds) if k in ("rollover", "fall")]
    falls = 0
    for t, w in zip(*np.nonzero(done), strict=True):
        for i, k in enumerate(kinds):
            counts[k] += int(failed[t, w, i])
        falls += int(failed[t, w, fell].any())
    return counts, falls


def _drive(benv, policy, pstate, state, seconds: float, chunk_s: float = 5.0, log=print):
    env = benv.env
    steps = int(round(chunk_s / env.cfg.control_dt))
    chunk = explore.make_drive_chunk(benv, steps, policy=policy, render=False)
    logs, t0 = [], time.perf_counter()
    for k in range(int(np.ceil(seconds / chunk_s))):
        state, pstate, out = chunk(state, pstate)
        logs.append(jax.device_get({n: out[n] for n in ("pose", "command", "episode", "time", "done", "failed")}))
        log(f"[legged] {(k + 1) * chunk_s:.0f}/{seconds:.0f} s x {benv.num_worlds} worlds, "
            f"{time.perf_counter() - t0:.0f} s wall")
    return {n: np.concatenate([x[n] for x in logs]) for n in logs[0]}, time.perf_counter() - t0


def _summary(log, env, sel, settle_s: float) -> dict:
    sub = {k: v[:, sel] for k, v in log.items()}
    tr = _tracking(sub, env.cfg.control_dt, settle_s)
    fails, falls = _failures(sub, env.schema.failures)
    minutes = float((sub["episode"] >= 0).sum()) * env.cfg.control_dt / 60.0  # time in scored episodes
    rms = lambda e: round(float(np.sqrt(np.mean(e ** 2))), 4) if e.size else None
    mean = lambda e: round(float(e.mean()), 4) if e.size else None
    return {"vx_rms": rms(tr["vx_err"]), "wz_rms": rms(tr["wz_err"]), "vx_mean": mean(tr["vx"]),
            "cmd_v_mean": mean(tr["cmd_v"]), "robot_minutes": round(minutes, 2), "falls": falls,
            "falls_per_minute": round(falls / max(minutes, 1e-9), 3), "failures": fails}


def bench_slopes(angles_deg=(0.0, 10.0, 20.0, 30.0), per_direction: int = 2, speed: float = 0.5,
                 seconds: float = 20.0, settle_s: float = 2.0, seed: int = 0, trot: TrotConfig | None = None,
                 log=print) -> dict:
    """Walkers on every slope and direction in one batch (one compile); ``trot``: the gait (default: the env's)."""
    terrain = slope_terrain(angles_deg)
    far = 1000.0
    dummy = Route("slopes", "slopes", "slopes", ((far, 0.0),), ((0.0, 0.0), (far, 0.0)), seconds)
    world = compile_world(terrain, {"slopes": dummy}, robot="anymal", seed=0)
    starts = slope_starts(angles_deg, per_direction)
    b = len(starts)
    # A failed walker restarts at a random point of the dummy route (y = 0, the flat strip's edge): only the
    # first episode of each world is scored, so the episode limit is the run's length.
    env = RoughTerrainEnv(EnvConfig(robot="anymal", start="slopes", episode_seconds=seconds + 1.0,
                                    trot=trot or TrotConfig()), b, world)
    benv = BatchedEnv(env)
    poses = jnp.asarray([(x, y, yaw) for _, _, x, y, yaw in starts], jnp.float32)
    state = benv.reset_at(jax.random.split(jax.random.key(seed), b), poses, jnp.zeros(b, jnp.int32))
    targets = poses[:, :2] + far * jnp.stack([jnp.cos(poses[:, 2]), jnp.sin(poses[:, 2])], -1)

    def policy(target, st):
        pose = st.obs["pose"]
        v, omega = ctl.pursue_point(pose[:2], pose[5], target, jnp.asarray(speed), env.body.control_cfg)
        return ctl.twist_to_pose_change(v, omega, jnp.asarray(env.cfg.control_dt)), target

    out, wall = _drive(benv, policy, targets, state, seconds, log=log)
    first = out["episode"] == out["episode"][:1]  # only each walker's first episode
    out = {**out, "episode": np.where(first, out["episode"], -1 - np.arange(len(first))[:, None])}
    out["done"] = out["done"] & first
    rows = []
    for a in angles_deg:
        for d in DIRECTIONS:
            sel = np.asarray([i for i, s in enumerate(starts) if s[0] == a and s[1] == d])
            rows.append({"slope_deg": a, "direction": d, "worlds": len(sel),
                         **_summary(out, env, sel, settle_s)})
            log(f"[legged] slope {a:g} deg {d}: {rows[-1]}")
    return {"kind": "slopes", "speed": speed, "seconds": seconds, "worlds": b, "wall_s": round(wall, 1),
            "trot": dataclasses.asdict(env.cfg.trot), "rows": rows}


def bench_routes(routes=("park", "forest"), worlds: int = 8, speed: float = 0.5, seconds: float = 60.0,
                 settle_s: float = 2.0, seed: int = 0, trot: TrotConfig | None = None, log=print) -> dict:
    """The reference-line follower on each route of the offroad map, ``worlds`` robots each."""
    rows = []
    for r in routes:
        env = RoughTerrainEnv(EnvConfig(robot="anymal", start=r, episode_seconds=seconds, trot=trot or TrotConfig()),
                              worlds)
        benv = BatchedEnv(env)
        state = benv.reset_keys(jax.random.key(seed))
        policy = lambda p, st, env=env: explore.reference_action(env, p, st, speed=speed)
        out, wall = _drive(benv, policy, jnp.zeros(worlds), state, seconds, log=log)
        rows.append({"route": r, "worlds": worlds, "wall_s": round(wall, 1),
                     **_summary(out, env, slice(None), settle_s)})
        log(f"[legged] route {r}: {rows[-1]}")
    return {"kind": "routes", "speed": speed, "seconds": seconds, "trot": dataclasses.asdict(trot or TrotConfig()),
            "rows": rows}
