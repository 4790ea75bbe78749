"""Exploratory driving for data collection, and the chunked, compiled drive loop that records it.

The policy drives in segments of a few seconds. Most segments follow the route's safe reference line at a
moderate speed; "risky" segments head straight for the next goal at full speed, which is exactly where the
hazards lie (rock fields, the side slope, the ditch); "wander" segments steer off at random; "plan"
segments drive open loop with the rates the planner samples (forward speed -0.2 .. 1 m/s, yaw rate
-1 .. 1 rad/s), so that a world model sees what the candidates it must rank do, reversing and turning on
the spot included. With ``line_offset`` > 0, follow and wander segments track the reference line shifted
sideways by a per-segment offset, so the data also holds the off-line states (and their views along the
route) that a world model's own closed loop drives into. Within a segment speed and heading (or yaw rate)
drift smoothly (Ornstein-Uhlenbeck), so commands are smooth but varied. The failure rate this gives is
measured by ``feelwm sim`` (see benchmarks/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from feelwm_jax import geometry as geo
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim.env import BatchedEnv, RoughTerrainEnv, State

MODES = ("follow", "risky", "wander", "plan")


@dataclass(frozen=True)
class ExploreConfig:
    mode_probs: tuple[float, ...] = (0.3, 0.35, 0.1, 0.25)  # follow, risky, wander, plan (MODES)
    segment_seconds: tuple[float, float] = (2.0, 6.0)
    speed_range: tuple[float, float] = (0.3, 0.9)  # follow / wander target speeds
    risky_speed: float = 1.0
    lookahead: float = 1.5  # m along the line being followed
    heading_noise: float = 0.3  # rad, stationary std of the heading offset (follow / risky)
    wander_noise: float = 1.0  # rad, ... while wandering
    noise_tau: float = 1.5  # s, correlation time of the speed and heading drift
    plan_speed_range: tuple[float, float] = (-0.2, 1.0)  # m/s: the planner's rate limits (plan.PlannerConfig)
    plan_yaw_rate: float = 1.0  # rad/s: ... and its yaw-rate limit
    line_offset: float = 0.0  # m: follow / wander track the line shifted sideways by U(-this, this) per segment

    def __post_init__(self):
        if len(self.mode_probs) != len(MODES) or min(self.mode_probs) < 0 or abs(sum(self.mode_probs) - 1) > 1e-6:
            raise ValueError(f"mode_probs must give {len(MODES)} probabilities ({', '.join(MODES)}) summing to 1, "
                             f"got {self.mode_probs}")
        if self.line_offset < 0:
            raise ValueError(f"line_offset must be >= 0 m, got {self.line_offset}")


def init_policy(key) -> dict:
    """Per-world policy state (vmap over keys)."""
    return {"key": key, "mode": jnp.zeros((), jnp.int32), "timer": jnp.zeros(()), "speed": jnp.full((), 0.5),
            "heading": jnp.zeros(()), "speed_target": jnp.full((), 0.5), "yaw_rate": jnp.zeros(()),
            "yaw_rate_target": jnp.zeros(()), "offset": jnp.zeros(())}


def explore_action(env: RoughTerrainEnv, cfg: ExploreConfig, pstate: dict, state: State):
    """One world's next action (dx, dy, dpsi, dt) and policy state."""
    dt = env.cfg.control_dt
    key, k_mode, k_len, k_speed, k_h, k_s, k_pv, k_pw, k_w = jax.random.split(pstate["key"], 9)
    k_off = jax.random.fold_in(k_mode, 1)  # not a 10-way split: line_offset = 0 keeps the earlier random stream
    new_segment = (pstate["timer"] <= 0.0) | (state.info["time"] <= 0.0)  # timer ran out, or a new episode
    mode = jnp.where(new_segment, jax.random.choice(k_mode, len(MODES), p=jnp.asarray(cfg.mode_probs)),
                     pstate["mode"])
    plan = mode == MODES.index("plan")
    timer = jnp.where(new_segment, jax.random.uniform(k_len, (), minval=cfg.segment_seconds[0],
                                                      maxval=cfg.segment_seconds[1]), pstate["timer"]) - dt
    target = jax.random.uniform(k_speed, (), minval=cfg.speed_range[0], maxval=cfg.speed_range[1])
    plan_target = jax.random.uniform(k_pv, (), minval=cfg.plan_speed_range[0], maxval=cfg.plan_speed_range[1])
    target = jnp.where(mode == 1, cfg.risky_speed, jnp.where(plan, plan_target, target))
    speed_target = jnp.where(new_segment, target, pstate["speed_target"])
    yaw_rate_target = jnp.where(new_segment, jax.random.uniform(k_pw, (), minval=-cfg.plan_yaw_rate,
                                                                maxval=cfg.plan_yaw_rate), pstate["yaw_rate_target"])
    # Ornstein-Uhlenbeck drift of speed and heading offset (plan segments: of speed and yaw rate).
    a = dt / cfg.noise_tau
    sigma = jnp.where(mode == 2, cfg.wander_noise, cfg.heading_noise)
    heading = pstate["heading"] * (1 - a) + sigma * jnp.sqrt(2 * a) * jax.random.normal(k_h)
    speed = pstate["speed"] + (speed_target - pstate["speed"]) * a * 2 + 0.1 * jnp.sqrt(a) * jax.random.normal(k_s)
    speed = jnp.clip(speed, jnp.where(plan, cfg.plan_speed_range[0], 0.1), env.body.control_cfg.v_max)
    yaw_rate = pstate["yaw_rate"] + (yaw_rate_target - pstate["yaw_rate"]) * a * 2 \
        + 0.2 * jnp.sqrt(a) * jax.random.normal(k_w)
    yaw_rate = jnp.clip(yaw_rate, -cfg.plan_yaw_rate, cfg.plan_yaw_rate)

    pose = state.obs["pose"]
    xy, yaw = pose[:2], pose[5]
    route = state.info["route"]
    ref, nref = env.ref_points[route], env.ref_counts[route]
    goals, ngoals = env.goal_points[route], env.goal_counts[route]
    s_ref, _, _ = geo.project_on_polyline(ref, xy, nref, jnp)
    s_goal, _, _ = geo.project_on_polyline(goals, xy, ngoals, jnp)
    offset = jnp.where(new_segment, jax.random.uniform(k_off, (), minval=-1.0, maxval=1.0) * cfg.line_offset,
                       pstate["offset"])
    p_ref, ref_heading = geo.point_at_arclength(ref, s_ref + cfg.lookahead, nref, jnp)
    # The followed point moves sideways (left of the line's direction for offset > 0).
    p_ref = p_ref + offset * jnp.stack([-jnp.sin(ref_heading), jnp.cos(ref_heading)])
    p_goal, _ = geo.point_at_arclength(goals, s_goal + cfg.lookahead, ngoals, jnp)
    target_xy = jnp.where(mode == 1, p_goal, p_ref)
    # Rotate the line of sight to the target by the heading offset.
    rel = target_xy - xy
    c, s = jnp.cos(heading), jnp.sin(heading)
    target_xy = xy + jnp.stack([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    v, omega = ctl.pursue_point(xy, yaw, target_xy, speed, env.body.control_cfg)
    v, omega = jnp.where(plan, speed, v), jnp.where(plan, yaw_rate, omega)  # plan: open loop
    action = ctl.twist_to_pose_change(v, omega, jnp.asarray(dt))
    new = {"key": key, "mode": mode, "timer": timer, "speed": speed, "heading": heading,
           "speed_target": speed_target, "yaw_rate": yaw_rate, "yaw_rate_target": yaw_rate_target, "offset": offset}
    return action, new


def make_drive_chunk(benv: BatchedEnv, steps: int, policy=None, render: bool = True):
    """A jitted function driving all worlds for ``steps`` control steps:
    ``(state, pstate) -> (state, pstate, log)`` where log holds, per step [steps, B, ...]: the action, the
    pose, the 100 Hz proprio samples of the step, failure flags and times, done, episode index, time,
    command and (when ``render``) the camera frame taken after the step.

    ``policy(pstate, state) -> (action, pstate)`` acts for one world; the exploratory policy by default."""
    env = benv.env
    if policy is None:
        cfg = ExploreConfig()
        policy = lambda p, s: explore_action(env, cfg, p, s)
    rc = env.render_context(benv.num_worlds) if render else None
    n = env.cfg.substeps

    def body(carry, _):
        state, pstate = carry
        # Reset finished worlds first, so the first action of an episode is chosen from its own start.
        state = jax.vmap(env.reset_done)(state)
        action, pstate = jax.vmap(policy)(pstate, state)
        state = jax.vmap(env.step)(state, action)
        log = {"action": action, "pose": state.obs["pose"], "samples": state.obs["proprio"][:, -n:],
               "failed": state.info["failed"], "failure_time": state.info["failure_time"], "done": state.done,
               "episode": state.info["episode"], "time": state.info["time"], "command": state.info["command"],
               "route": state.info["route"], "arrived": state.info["arrived"],
               "substep_xyz": state.info["substep_xyz"]}
        if render:
            log["rgb"], log["depth"] = env.render_batch(state.data, rc)
        return (state, pstate), log

    @jax.jit
    def chunk(state, pstate):
        (state, pstate), log = jax.lax.scan(body, (state, pstate), None, length=steps)
        return state, pstate, log

    return chunk


def init_policy_batch(key, num_worlds: int) -> dict:
    return jax.vmap(init_policy)(jax.random.split(key, num_worlds))


def pursue_polyline(env: RoughTerrainEnv, points, n, state: State, speed: float, lookahead: float):
    """Pure pursuit of the point ``lookahead`` metres past the closest point of a (padded) polyline, at a
    constant speed: one world's action (dx, dy, dpsi, dt)."""
    pose = state.obs["pose"]
    s, _, _ = geo.project_on_polyline(points, pose[:2], n, jnp)
    target, _ = geo.point_at_arclength(points, s + lookahead, n, jnp)
    v, omega = ctl.pursue_point(pose[:2], pose[5], target, jnp.asarray(speed), env.body.control_cfg)
    return ctl.twist_to_pose_change(v, omega, jnp.asarray(env.cfg.control_dt))


# m/s asked of the privileged reference-line follower (goal recording, the closed loop's baseline) per robot. The
# legged trot, which walks the asked speed since its forward-speed integral, rolled over on the forest's line at
# 0.6 and on the hill's at 0.45 (it walked those lines at 0.44-0.47 m/s before, asked 0.6).
REFERENCE_SPEED = {"husky": 0.6, "anymal": 0.45}


def reference_speed(robot: str) -> float:
    if robot not in REFERENCE_SPEED:
        raise ValueError(f"no reference speed for robot {robot!r}; known: {', '.join(REFERENCE_SPEED)}")
    return REFERENCE_SPEED[robot]


def reference_action(env: RoughTerrainEnv, pstate, state: State, speed: float | None = None, lookahead: float = 1.2):
    """The privileged reference-line follower: pure pursuit along the route's safe reference line (no
    noise) at ``speed`` (default: the robot's ``reference_speed``). ``pstate`` is passed through."""
    speed = reference_speed(env.cfg.robot) if speed is None else speed
    route = state.info["route"]
    return pursue_polyline(env, env.ref_points[route], env.ref_counts[route], state, speed, lookahead), pstate
