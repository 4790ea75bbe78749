"""The fully compiled closed loop: physics, sensors, camera, encoder, CEM planner and controller for B
worlds inside one jitted ``lax.scan`` over control steps (issue 7; the core only, no CLI or report yet).

Every control step: worlds whose episode ended start over (with a fresh context and the first goal); at
every ``replan_every``-th step the world model's CEM plans for all worlds at once (a ``lax.cond`` on the
shared step counter); the current plan step (its first steps are one control period each) goes to the
env's pure-pursuit controller; the new frame is rendered, encoded and pushed into the context; the goal
advances when the privileged position is within ``goal_radius`` of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from feelwm_jax import plan as plan_mod
from feelwm_jax.config import ModelConfig
from feelwm_jax.data.sampler import pose_change
from feelwm_jax.encoders import preprocess
from feelwm_jax.eval.metrics import advance_goal
from feelwm_jax.sim.env import BatchedEnv, State


@dataclass(frozen=True)
class LoopConfig:
    replan_every: int = 4  # control steps between replans (paper)
    lambda_fail: float = 1.0  # (paper)
    goal_radius: float = 1.0  # m: privileged-position rule that advances to the next goal (ours)


class LoopState(NamedTuple):
    env: State  # batched env state
    tokens: jax.Array  # [B, T, N, E] context frames, oldest first, one control period apart
    proprio: jax.Array  # [B, T, W, C] standardized proprio windows of those frames
    poses: jax.Array  # [B, T, 3] (x, y, yaw) of those frames (for the past actions)
    goal_index: jax.Array  # [B]
    plan_rates: jax.Array  # [B, H, 3] the current plan (warm start of the next)
    step: jax.Array  # [] control steps since the loop started
    key: jax.Array


def _pose3(pose6):
    return jnp.stack([pose6[..., 0], pose6[..., 1], pose6[..., 5]], -1)


class ClosedLoop:
    """Bind an env (B worlds), a frozen encoder, a world model and its planner; ``init`` and ``run``.

    goals: tokens [B, G, N, E] and positions [B, G, 2] per world (padded; ``n_goals`` [B] real ones).
    proprio_stats: (mean [C], std [C]) the model was trained with (the dataset manifest's)."""

    def __init__(self, benv: BatchedEnv, encoder, model_cfg: ModelConfig, planner_cfg: plan_mod.PlannerConfig,
                 loop_cfg: LoopConfig, goal_tokens, goal_xy, n_goals, proprio_stats):
        if planner_cfg.step_durations_s[: loop_cfg.replan_every] != (benv.env.cfg.control_dt,) * loop_cfg.replan_every:
            raise ValueError("the plan's first replan_every steps must each last one control period "
                             f"({benv.env.cfg.control_dt} s): {planner_cfg.step_durations_s}")
        self.benv, self.env, self.encoder = benv, benv.env, encoder
        self.mcfg, self.pcfg, self.cfg = model_cfg, planner_cfg, loop_cfg
        self.goal_tokens, self.goal_xy = jnp.asarray(goal_tokens), jnp.asarray(goal_xy)
        self.n_goals = jnp.asarray(n_goals, jnp.int32)
        self.prop_mean = jnp.asarray(proprio_stats[0], jnp.float32)
        self.prop_std = jnp.asarray(proprio_stats[1], jnp.float32)
        self.planner = plan_mod.make_batched_planner(model_cfg, planner_cfg)
        self._rc = self.env.render_context(benv.num_worlds)

    def observe(self, env_state: State):
        """Encoded frames [B, N, E] and standardized proprio windows [B, W, C] of the current states."""
        rgb, depth = self.env.render_batch(env_state.data, self._rc)
        tokens = self.encoder.encode(self.encoder.params, preprocess.rgbd(rgb, depth))
        proprio = (env_state.obs["proprio"] - self.prop_mean) / self.prop_std
        return tokens, proprio

    def _fresh_context(self, tokens, proprio, pose3):
        t = self.mcfg.context_frames
        rep = lambda x: jnp.repeat(x[:, None], t, axis=1)  # noqa: E731
        return rep(tokens), rep(proprio), rep(pose3)

    def init(self, env_state: State, key) -> LoopState:
        tokens, proprio = self.observe(env_state)
        ctx_t, ctx_p, ctx_pose = self._fresh_context(tokens, proprio, _pose3(env_state.obs["pose"]))
        b, h = self.benv.num_worlds, len(self.pcfg.step_durations_s)
        rates = jnp.broadcast_to(jnp.asarray(self.pcfg.prior_mean, jnp.float32), (b, h, 3))
        return LoopState(env_state, ctx_t, ctx_p, ctx_pose, jnp.zeros(b, jnp.int32), rates,
                         jnp.zeros((), jnp.int32), key)

    def _replan(self, params, ls: LoopState, key):
        past = pose_change(ls.poses[:, :-1], ls.poses[:, 1:], xp=jnp)
        dt = jnp.full(past.shape[:-1] + (1,), self.env.cfg.control_dt)
        past = jnp.concatenate([past, dt], -1)
        proprio = ls.proprio if self.mcfg.proprio_input else None
        ctx = jax.vmap(lambda t, p, a: plan_mod.model_context(params, self.mcfg, t, p, a),
                       in_axes=(0, 0 if proprio is not None else None, 0))(ls.tokens, proprio, past)
        b = self.benv.num_worlds
        goal = self.goal_tokens[jnp.arange(b), ls.goal_index]
        warm = jax.vmap(lambda r: plan_mod.shift_plan(r, self.pcfg, self.cfg.replan_every * self.env.cfg.control_dt))
        result = self.planner(params, ctx, goal, jax.random.split(key, b), self.cfg.lambda_fail, warm(ls.plan_rates))
        return result.rates

    def step(self, params, ls: LoopState):
        """One control step for all worlds (the scan body; also callable on its own)."""
        env = self.env
        key, k_plan = jax.random.split(ls.key)
        state = jax.vmap(env.reset_done)(ls.env)
        new_ep = state.info["time"] <= 0.0
        # The restarted worlds' first frame: rendered only when some world restarted this step (rare),
        # otherwise the newest context frame stands in (and is not used).
        tokens, proprio = jax.lax.cond(jnp.any(new_ep), lambda: self.observe(state),
                                       lambda: (ls.tokens[:, -1], ls.proprio[:, -1]))
        fresh_t, fresh_p, fresh_pose = self._fresh_context(tokens, proprio, _pose3(state.obs["pose"]))
        sel = lambda new, old: jnp.where(new_ep.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)  # noqa: E731
        ls = ls._replace(env=state, tokens=sel(fresh_t, ls.tokens), proprio=sel(fresh_p, ls.proprio),
                         poses=sel(fresh_pose, ls.poses), goal_index=jnp.where(new_ep, 0, ls.goal_index))
        k = ls.step % self.cfg.replan_every
        rates = jax.lax.cond(k == 0, lambda: self._replan(params, ls, k_plan), lambda: ls.plan_rates)
        rates = jnp.where(new_ep[:, None, None] & (k != 0), ls.plan_rates, rates)
        action = plan_mod.to_actions(rates, self.pcfg)[:, k]
        state = jax.vmap(env.step)(state, action)
        tokens, proprio = self.observe(state)
        push = lambda hist, x: jnp.concatenate([hist[:, 1:], x[:, None]], axis=1)  # noqa: E731
        pose3 = _pose3(state.obs["pose"])
        goal_index = jax.vmap(lambda g, p, gx, n: advance_goal(g, p, gx, n, self.cfg.goal_radius))(
            ls.goal_index, pose3[:, :2], self.goal_xy, self.n_goals)
        ls = LoopState(state, push(ls.tokens, tokens), push(ls.proprio, proprio), push(ls.poses, pose3),
                       goal_index, rates, ls.step + 1, key)
        log = {"pose": state.obs["pose"], "action": action, "done": state.done, "failed": state.info["failed"],
               "failure_time": state.info["failure_time"], "goal_index": goal_index,
               "acc_z": state.obs["proprio"][:, -env.cfg.substeps:, 2], "episode": state.info["episode"],
               "arrived": state.info["arrived"], "plan_rates": rates}
        return ls, log

    def make_run(self, steps: int):
        """Jitted ``run(params, loop_state) -> (loop_state, log [steps, B, ...])``."""

        @jax.jit
        def run(params, ls: LoopState):
            return jax.lax.scan(lambda c, _: self.step(params, c), ls, None, length=steps)

        return run

