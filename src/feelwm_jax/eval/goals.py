"""Goal images from a reference traversal (the paper's single human-driven pass).

The privileged reference-line follower (``sim.explore.reference_action``) drives each route's safe line
once from the route start; the camera frame is kept at equal steps of driven path no longer than ``spacing_m``,
ending with the frame where the traversal reached the final goal. The traversal drives on until it is within
``ARRIVAL_M`` of the final goal, not the episodes' 1 m success radius: the last goal image is the view
at the goal, as a human driver records it, not one taken up to a metre short of it (which left a
robot that matched that view 0.9 m from the goal on park, right at the success boundary). Episodes
then follow these goals in order (``eval.metrics.advance_goal``: the next goal once the robot is within
the loop's goal radius of the current one's recorded position).

All routes are driven at once, one world each, in compiled chunks. A traversal that fails (the reference
line is meant to be safe) or runs out of time raises: its goals would be wrong.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.encoders import preprocess
from feelwm_jax.eval import say
from feelwm_jax.eval.first_episodes import drive_first_episodes
from feelwm_jax.paths import envs_dir
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.explore import make_drive_chunk, reference_action, reference_speed
from feelwm_jax.sim.routes import as_route
from feelwm_jax.sim.terrain import load_world_spec
from feelwm_jax.sim.world import build_world, with_routes

# Goal images at most 5 m apart along the reference traversal (equal gaps): at this spacing the straight
# lines between goal positions cut the reference line's bends by up to ~1.4 m, which is where the forest and
# hill hazards lie (benchmarks/README.md, closed loop); at 3 m they stayed within ~0.8 m of it.
GOAL_SPACING_M = 5.0
# The recording traversal ends this close to the final goal (the env's arrival rule with this radius).
ARRIVAL_M = 0.25


@dataclass
class GoalSet:
    """The goals of one route: positions, headings and the camera frames taken there."""

    route: str
    xy: np.ndarray  # [G, 2] recorded positions (the goal-advance rule uses these)
    yaw: np.ndarray  # [G]
    rgb: np.ndarray  # [G, H, W, 3] uint8
    depth: np.ndarray  # [G, H, W] float32 metres
    arc_m: np.ndarray  # [G] driven distance at each goal
    spacing_m: float
    traversal_xy: np.ndarray  # [T, 2] the whole reference traversal
    traversal_s: float  # its duration
    fingerprint: str = ""  # what the frames depend on (``world_fingerprint``): a stale cache is re-recorded

    def tokens(self, encoder) -> np.ndarray:
        """Encoded goal frames [G, N, E]."""
        return np.asarray(encoder.encode(encoder.params, preprocess.rgbd(jnp.asarray(self.rgb),
                                                                          jnp.asarray(self.depth))))

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(tmp, route=self.route, xy=self.xy, yaw=self.yaw, rgb=self.rgb, depth=self.depth,
                            arc_m=self.arc_m, spacing_m=self.spacing_m, traversal_xy=self.traversal_xy,
                            traversal_s=self.traversal_s, fingerprint=self.fingerprint)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path) -> GoalSet:
        with np.load(path) as z:
            return cls(str(z["route"]), z["xy"], z["yaw"], z["rgb"], z["depth"], z["arc_m"], float(z["spacing_m"]),
                       z["traversal_xy"], float(z["traversal_s"]), str(z["fingerprint"]) if "fingerprint" in z else "")


def world_fingerprint(route, env_cfg: EnvConfig, spacing_m: float, speed: float) -> str:
    """SHA-256 of everything a route's goal frames depend on: the world spec, the route, the robot model,
    the env settings (terrain seed, camera, control) and the recording's spacing and speed."""
    import hashlib
    import json

    spec, _ = load_world_spec(env_cfg.world)
    robot = (envs_dir() / "robots" / f"{env_cfg.robot}.xml").read_bytes()
    payload = json.dumps({"world": spec, "goals": route.goals, "reference": route.reference,
                          "env": dataclasses.asdict(env_cfg), "spacing_m": spacing_m, "speed": speed,
                          "arrival_m": ARRIVAL_M, "frames": "even"},
                         sort_keys=True, default=str).encode()
    return hashlib.sha256(payload + robot).hexdigest()


def select_goal_frames(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of goal frames along ``xy`` [T, 2] evenly spaced in driven path, at most ``spacing_m`` apart,
    ending with the last frame: the fewest equal gaps no longer than the spacing. Equal gaps, not a goal
    every ``spacing_m`` plus a remainder: with the remainder the last gap could reach 1.5 spacings (6.9 m on
    park), and that is where Feel-WM C5 lost park's final goal (README, "C5 fails where its last goal image
    is 7 m away": 30 % with a 6.9 m last gap, 80 % with 4.9 m, same starts)."""
    if spacing_m <= 0:
        raise ValueError(f"goal spacing must be positive, got {spacing_m}")
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    gaps = max(1, int(np.ceil(arc[-1] / spacing_m - 1e-6)))
    marks = arc[-1] * np.arange(1, gaps) / gaps
    idx = np.abs(arc[None, :] - marks[:, None]).argmin(axis=1)  # the frame nearest each mark
    return np.concatenate([idx, [len(xy) - 1]]).astype(np.int64)


def record_goals(routes, spacing_m: float = GOAL_SPACING_M, speed: float | None = None,
                 env_cfg: EnvConfig | None = None, chunk_steps: int = 50, log=say) -> dict[str, GoalSet]:
    """Drive every route's reference line once (one world per route) and keep its goal frames. ``speed``: m/s
    asked of the follower (None: the robot's ``explore.reference_speed``)."""

    rs = [as_route(r) for r in routes]
    routes = [r.name for r in rs]
    limit = max(r.time_limit_s for r in rs)
    env_cfg = env_cfg or EnvConfig()
    speed = reference_speed(env_cfg.robot) if speed is None else speed
    cfg = dataclasses.replace(env_cfg, start="all", episode_seconds=limit,
                              goal_radius=min(ARRIVAL_M, env_cfg.goal_radius))
    world = with_routes(build_world(cfg.world, cfg.terrain_seed, cfg.robot), *rs)
    env = RoughTerrainEnv(cfg, num_worlds=len(routes), world=world)
    missing = [r for r in routes if r not in env.route_names]
    if missing:
        raise ValueError(f"routes {missing} are not in world {cfg.world} ({', '.join(env.route_names)})")
    benv = BatchedEnv(env)
    poses = jnp.asarray([r.start_pose for r in rs], jnp.float32)
    route_ids = jnp.asarray([env.route_names.index(r) for r in routes], jnp.int32)
    state = benv.reset_at(jax.random.split(jax.random.key(0), len(routes)), poses, route_ids)
    policy = lambda p, s: reference_action(env, p, s, speed)
    chunk = make_drive_chunk(benv, chunk_steps, policy=policy, render=True)
    pstate = jnp.zeros(len(routes))
    rgb0, depth0 = (np.asarray(a) for a in benv.render(state))
    frames = {"rgb": [rgb0[None]], "depth": [depth0[None]], "pose": [np.asarray(state.obs["pose"])[None]]}
    failed_at = [None] * len(routes)
    t0 = time.perf_counter()
    max_steps = int(np.ceil(limit / cfg.control_dt))

    def drive(carry):
        state, pstate, out = chunk(*carry)
        return (state, pstate), out

    routes_done = [0]

    def progress(steps: int, out: dict, ended: list[tuple[int, int]]) -> None:
        for k in ("rgb", "depth", "pose"):
            frames[k].append(out[k])
        for w, i in ended:
            if out["failed"][i, w].any():
                failed_at[w] = [env.schema.failures[j] for j in np.flatnonzero(out["failed"][i, w])]
            elif not out["arrived"][i, w]:
                failed_at[w] = ["did not reach the final goal (time limit or map edge)"]
        routes_done[0] += len(ended)
        log(f"[goals] reference traversal {steps * cfg.control_dt:5.1f} s simulated, "
            f"{routes_done[0]}/{len(routes)} routes done, {time.perf_counter() - t0:.0f} s wall")

    _, _, end_step, _, _ = drive_first_episodes(drive, (state, pstate), len(routes), max_steps, progress)
    end = [None if e < 0 else int(e) + 1 for e in end_step]  # index into frames (frame 0 is the start)
    cat = {k: np.concatenate(v) for k, v in frames.items()}
    out_sets = {}
    for w, name in enumerate(routes):
        if end[w] is None or failed_at[w]:
            why = failed_at[w] or ["time limit"]
            raise RuntimeError(f"the reference traversal of route {name} failed ({', '.join(why)}): its goal frames "
                               "would be wrong; check the route's reference line")
        xy = cat["pose"][: end[w] + 1, w, :2]
        idx = select_goal_frames(xy, spacing_m)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        out_sets[name] = GoalSet(name, xy[idx].astype(np.float32), cat["pose"][idx, w, 5].astype(np.float32),
                                 cat["rgb"][idx, w], cat["depth"][idx, w].astype(np.float32),
                                 arc[idx].astype(np.float32), float(spacing_m), xy.astype(np.float32),
                                 float(end[w] * cfg.control_dt),
                                 world_fingerprint(rs[w], env_cfg, spacing_m, speed))
        log(f"[goals] {name}: {len(idx)} goals {arc[-1] / len(idx):.2f} m apart (at most {spacing_m:g}) over "
            f"{arc[-1]:.1f} m driven "
            f"in {end[w] * cfg.control_dt:.1f} s")
    return out_sets


def load_or_record_goals(cache_dir, routes, spacing_m: float = GOAL_SPACING_M, speed: float | None = None,
                         env_cfg: EnvConfig | None = None, log=say) -> dict[str, GoalSet]:
    """Goal sets from ``cache_dir/goals_{route}_{spacing}m.npz``, recording (and saving) the missing ones
    and those recorded in another world (``world_fingerprint``). ``routes``: names or Route objects (e.g.
    ``routes.section``s); the result is keyed by route name."""

    by_name = {r.name: r for r in (as_route(x) for x in routes)}
    routes = list(by_name)
    speed = reference_speed((env_cfg or EnvConfig()).robot) if speed is None else speed
    cache_dir = Path(cache_dir)
    path = lambda r: cache_dir / f"goals_{r}_{spacing_m:g}m.npz"
    have = {}
    for r in routes:
        if path(r).exists():
            gs = GoalSet.load(path(r))
            if gs.fingerprint == world_fingerprint(by_name[r], env_cfg or EnvConfig(), spacing_m, speed):
                have[r] = gs
            else:
                log(f"[goals] {path(r)} was recorded in another world (spec, route, robot or camera changed): "
                    "recording it again")
    todo = [r for r in routes if r not in have]
    if todo:
        for name, gs in record_goals([by_name[r] for r in todo], spacing_m, speed, env_cfg, log=log).items():
            gs.save(path(name))
            have[name] = gs
    return {r: have[r] for r in routes}
