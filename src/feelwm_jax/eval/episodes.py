"""Run closed-loop episodes of several methods on one route and measure them (host side).

Each method drives ``episodes`` worlds of one physics batch; episode e of every method starts from the
same perturbed start pose (route start + uniform lateral offset and heading error drawn from the seed and
e), so episodes are paired across methods. The compiled loop runs in chunks; the host reads each chunk's
log for progress and keeps every world's first episode (worlds that finish early restart and are ignored).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import parallel
from feelwm_jax import plan as plan_mod
from feelwm_jax.eval import say
from feelwm_jax.eval.closed_loop import PLAN_INFO, ClosedLoop, LoopConfig
from feelwm_jax.eval.first_episodes import drive_first_episodes
from feelwm_jax.eval.goals import GoalSet
from feelwm_jax.eval.metrics import aggregate, episode_metrics
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.routes import Route, as_route
from feelwm_jax.sim.world import build_world, with_routes


@dataclass
class EpisodeTrace:
    """One world's first episode: what happened, step by step (post-step poses at t = dt, 2 dt, ...)."""

    method: str
    episode: int
    world: int
    start_pose: np.ndarray  # [3] (x, y, yaw)
    poses: np.ndarray  # [T, 6]
    acc_z: np.ndarray  # [T * substeps] 100 Hz vertical acceleration
    goal_index: np.ndarray  # [T]
    actions: np.ndarray  # [T, 4]
    end: str  # "arrived", "failure", "timeout", "left_map" or "unfinished"
    failure: dict | None  # {"kind", "time", "x", "y"} of the first failure
    metrics: dict
    frames: np.ndarray | None = None  # [T, H, W, 3] for the video worlds
    plan_info: np.ndarray | None = None  # [T, 3] closed_loop.PLAN_INFO of the plan executed at each step


@dataclass
class RouteResult:
    route: str
    methods: list[dict]
    episodes: int
    traces: list[EpisodeTrace]
    aggregate: dict  # method name -> metrics.aggregate(...)
    goals: GoalSet
    info: dict = field(default_factory=dict)
    route_spec: Route | None = None  # the route driven (a section's reference and goals are not in a file)

    def to_json(self) -> dict:
        spec = {} if self.route_spec is None else {
            "reference": [list(p) for p in self.route_spec.reference],
            "route_goals": [list(p) for p in self.route_spec.goals],
            "time_limit_s": self.route_spec.time_limit_s, "length_m": self.route_spec.length}
        return {"route": self.route, **spec, "episodes": self.episodes, "methods": self.methods, "info": self.info,
                "aggregate": self.aggregate,
                # first_failure: the metrics' own "failure" (a bool) would overwrite the dict under that key
                "per_episode": [{"method": t.method, "episode": t.episode, "world": t.world, "end": t.end,
                                 "start_pose": [float(v) for v in t.start_pose], **t.metrics,
                                 "first_failure": t.failure} for t in self.traces]}


def start_poses(route, episodes: int, seed: int, lateral_m: float, yaw_rad: float) -> np.ndarray:
    """[E, 3] start poses: the route start shifted sideways and turned by seeded uniform noise."""
    x, y, yaw = route.start_pose
    out = []
    for e in range(episodes):
        rng = np.random.default_rng([seed, e])
        lat, dyaw = rng.uniform(-1, 1) * lateral_m, rng.uniform(-1, 1) * yaw_rad
        out.append([x - np.sin(yaw) * lat, y + np.cos(yaw) * lat, yaw + dyaw])
    return np.asarray(out, np.float32)


def _end_of(out, i, w, kinds) -> tuple[str, dict | None]:
    failed = out["failed"][i, w]
    if failed.any():
        j = int(np.argmin(np.where(out["failure_time"][i, w] >= 0, out["failure_time"][i, w], np.inf)))
        p = out["pose"][i, w]
        return "failure", {"kind": kinds[j], "time": float(out["failure_time"][i, w, j]), "x": float(p[0]),
                           "y": float(p[1])}
    if out["arrived"][i, w]:
        return "arrived", None
    return "timeout", None


def run_route(route, methods, params, encoder, proprio_stats, goals: GoalSet, episodes: int,
              planner_cfg: plan_mod.PlannerConfig, loop_cfg: LoopConfig | None = None, seed: int = 0,
              start_lateral_m: float = 0.3, start_yaw_rad: float = 0.1, chunk_steps: int = 20,
              video_episode: int | None = 0, env_cfg: EnvConfig | None = None, time_limit_s: float | None = None,
              mesh=None, log=say) -> RouteResult:
    """``episodes`` paired episodes of every method (``params``: one entry per method, None for the
    reference controllers) on one route; returns traces, per-episode metrics and their aggregates.
    ``route``: a name or a Route (e.g. a ``routes.section``). ``time_limit_s`` overrides the route's time
    limit (episodes end there; success must come before). ``mesh`` (``parallel.make_mesh(N, "worlds")``):
    the worlds split over its devices (``ClosedLoop.place``); methods x episodes must divide evenly."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    methods = list(methods)
    loop_cfg = loop_cfg or LoopConfig()
    route = as_route(route)
    route_name = route.name
    if time_limit_s is not None:
        route = dataclasses.replace(route, time_limit_s=float(time_limit_s))
    cfg = dataclasses.replace(env_cfg or EnvConfig(), start=route_name, start_mode="route_start",
                              episode_seconds=float(route.time_limit_s))
    b = len(methods) * episodes
    if mesh is not None:
        parallel.check_divisible(b, mesh, f"worlds ({len(methods)} methods x {episodes} episodes)")
    t_setup = time.perf_counter()
    world = with_routes(build_world(cfg.world, cfg.terrain_seed, cfg.robot), route)
    env = RoughTerrainEnv(cfg, num_worlds=b, world=world)
    benv = BatchedEnv(env)
    dt = cfg.control_dt
    starts = start_poses(route, episodes, seed, start_lateral_m, start_yaw_rad)
    world_starts = np.tile(starts, (len(methods), 1))
    route_id = env.route_names.index(route_name)
    state = benv.reset_at(jax.random.split(jax.random.key(seed), b), jnp.asarray(world_starts),
                          jnp.full(b, route_id, jnp.int32))
    tokens = goals.tokens(encoder)
    g = len(goals.xy)
    video = [] if video_episode is None else [m * episodes + video_episode for m in range(len(methods))]
    loop = ClosedLoop(benv, encoder, methods, [episodes] * len(methods), planner_cfg, loop_cfg,
                      tokens[None], goals.xy[None], [g], proprio_stats, video_worlds=video, mesh=mesh)
    if mesh is not None:
        state = parallel.replicate(state, mesh)  # the physics state lives whole on every device
    ls = loop.init(state, jax.random.key(seed + 1))
    params, ls = loop.place(params, ls)
    run = loop.make_run(chunk_steps)
    names = loop.method_of_world()
    max_steps = int(np.ceil(route.time_limit_s / dt)) + 1
    ends = {"arrived": 0, "failure": 0, "timeout": 0, "ended": 0}
    t0 = time.perf_counter()
    log(f"[eval {route_name}] {len(methods)} methods x {episodes} episodes = {b} worlds, "
        f"{planner_cfg.num_candidates} candidates x {planner_cfg.iterations} iterations, replan every "
        f"{loop_cfg.replan_every} steps; up to {route.time_limit_s:g} s simulated")
    tc = [t0]

    def progress(steps: int, out: dict, ended: list[tuple[int, int]]) -> None:
        for w, i in ended:
            ends[_end_of(out, i, w, env.schema.failures)[0]] += 1
        ends["ended"] += len(ended)
        now = time.perf_counter()
        log(f"[eval {route_name}] t={steps * dt:5.1f} s  episodes ended {ends['ended']}/{b} "
            f"({ends['arrived']} at the goal, {ends['failure']} failed)  "
            f"({now - t0:.0f} s wall, {now - tc[0]:.1f} s this chunk)")
        tc[0] = now

    ls, logs, end_step, steps, chunk_s = drive_first_episodes(lambda c: run(params, c), ls, b, max_steps, progress)
    compile_s = chunk_s[0] if chunk_s else None
    cat = {k: np.concatenate([o[k] for o in logs]) for k in logs[0]}
    traces = []
    for w in range(b):
        m_i, e = divmod(w, episodes)
        t_end = end_step[w] if end_step[w] >= 0 else len(cat["pose"]) - 1
        sl = slice(0, t_end + 1)
        end, failure = _end_of(cat, t_end, w, env.schema.failures) if end_step[w] >= 0 else ("unfinished", None)
        if end == "timeout" and cat["time"][t_end, w] < route.time_limit_s - dt:
            end = "left_map"  # the env also ends an episode at the map's edge
        ftimes = None
        if failure:  # every kind that fired, with its time
            ftimes = {k: float(cat["failure_time"][t_end, w, j]) for j, k in enumerate(env.schema.failures)
                      if cat["failed"][t_end, w, j]}
        metrics = episode_metrics(cat["pose"][sl, w], cat["acc_z"][sl, w].reshape(-1), route, ftimes, dt=dt,
                                  success_radius=cfg.goal_radius, t0=dt, failure_kinds=env.schema.failures)
        frames = None
        if w in video:
            frames = cat["rgb"][sl, video.index(w)]
        plan_info = np.stack([cat[k][sl, w] for k in PLAN_INFO], -1)
        traces.append(EpisodeTrace(names[w], e, w, world_starts[w], cat["pose"][sl, w], cat["acc_z"][sl, w].reshape(-1),
                                   cat["goal_index"][sl, w], cat["action"][sl, w], end, failure, metrics, frames,
                                   plan_info))
    agg = {m.name: aggregate([t.metrics for t in traces if t.method == m.name]) for m in methods}
    wall = time.perf_counter() - t0
    info = {"worlds": b, "control_steps": steps, "wall_s": round(wall, 1), "compile_s": round(compile_s or 0, 1),
            "setup_s": round(t0 - t_setup, 1), "env_steps_per_s": round(steps * b / wall, 1),
            "devices": parallel.describe(mesh),
            "planner": dataclasses.asdict(planner_cfg), "loop": dataclasses.asdict(loop_cfg),
            "start_noise": {"lateral_m": start_lateral_m, "yaw_rad": start_yaw_rad}, "seed": seed,
            "time_limit_s": route.time_limit_s,
            "goals": {"count": g, "spacing_m": goals.spacing_m,
                      "rule": f"next goal when the privileged position is within {loop_cfg.goal_radius:g} m "
                              "of the current goal's recorded position, or past it (beyond its cross-line) within "
                              f"{loop_cfg.pass_corridor:g} m of it (one per control step)"}}
    scored = lambda m: m.kind == "model" and m.model_cfg.physical_heads
    mdesc = [{"name": m.name, "kind": m.kind, "lambda_fail": m.lambda_fail if scored(m) else None,
              "variant": m.model_cfg.variant if m.model_cfg else None} for m in methods]
    return RouteResult(route_name, mdesc, episodes, traces, agg, goals, info, route)
