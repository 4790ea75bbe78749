"""The fully compiled closed loop: physics, sensors, camera, encoder, CEM planner and controller for B
worlds inside one jitted ``lax.scan`` over control steps.

The B worlds are split between *methods* that share one physics batch (physics costs the same for 1 or
100 worlds on this CPU, so comparing six controllers in one batch costs about what one does):

* ``model``: a world model plans with the CEM (its own parameters, variant flags and ``lambda_fail``);
* ``oracle``: the same CEM, goals, goal advance and controller, but every candidate is scored on the true
  view at its kinematic endpoint (its pose changes composed from the robot's privileged pose, the robot
  placed resting there and rendered; no physics on the way, so it is terrain-blind like a visual-only
  model): the ceiling of goal-image following with the loop's encoder;
* ``reference``: the privileged reference-line follower (pure pursuit along the route's safe line);
* ``straight``: pure pursuit of the current goal image's recorded position at the planner's top speed,
  with the same goal advance (a terrain-blind tracker of the goal images: it cuts the reference line's
  bends between goals and takes every hazard near them at full speed).

Every control step: worlds whose episode ended start over (with a fresh context and the first goal); at
every ``replan_every``-th step each model method plans for its worlds (one ``lax.cond`` on the shared step
counter); a model world executes the current step of its plan (the plan's first steps last one control
period each), the reference controllers act from the privileged pose; the new frame is rendered, encoded
and pushed into the context; the goal advances when the privileged position is strictly within
``goal_radius`` of it or has passed it (``eval.metrics.advance_goal``; one goal per step).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from feelwm_jax import parallel, planner_model
from feelwm_jax import plan as plan_mod
from feelwm_jax.config import ModelConfig
from feelwm_jax.encoders import preprocess
from feelwm_jax.eval.metrics import advance_goal
from feelwm_jax.geometry import pose_change
from feelwm_jax.schema import PROPRIO_CHANNELS
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim.env import BatchedEnv, State
from feelwm_jax.sim.explore import reference_action, reference_speed
from feelwm_jax.sim.views import ViewRenderer

METHOD_KINDS = ("model", "reference", "straight", "oracle")
PLANNED = ("model", "oracle")  # kinds that execute a CEM plan
# What each world's current plan expected (logged per step, for diagnosis): its final elites' mean predicted
# goal similarity and failure risk, and the std of the risk over the final iteration's candidates.
PLAN_INFO = ("plan_goal_similarity", "plan_risk", "plan_risk_spread")


def plan_info(plan: plan_mod.Plan) -> jax.Array:
    """PLAN_INFO [B, 3] of a batched Plan (its last iteration)."""
    return jnp.stack([plan.elite_goal_similarity[:, -1].mean(-1), plan.elite_risk[:, -1].mean(-1),
                      plan.risk_spread[:, -1]], -1)

_ACC_Z = PROPRIO_CHANNELS.index("acc_z")


@dataclass(frozen=True)
class Method:
    """One compared controller. ``model_cfg`` and ``lambda_fail`` apply to kind ``model`` only (the oracle
    scores goal similarity alone)."""

    name: str
    kind: str = "model"
    model_cfg: ModelConfig | None = None
    lambda_fail: float = 1.0

    def __post_init__(self):
        if self.kind not in METHOD_KINDS:
            raise ValueError(f"method {self.name!r}: kind must be one of {METHOD_KINDS}, got {self.kind!r}")
        if (self.kind == "model") != (self.model_cfg is not None):
            raise ValueError(f"method {self.name!r}: a model_cfg is needed for kind 'model' and only for it")


@dataclass(frozen=True)
class LoopConfig:
    replan_every: int = 4  # control steps between replans (paper)
    goal_radius: float = 1.0  # m: privileged-position rule that advances to the next goal (ours)
    pass_corridor: float = 3.0  # m: ... or once the goal is passed within this distance (0: radius only)
    baseline_speed: float | None = None  # m/s of the reference-line follower; None: the robot's reference speed
    lookahead: float = 1.2  # m: the reference-line follower's pursuit point
    straight_speed: float | None = None  # m/s of straight-to-goal; None: the planner's top speed
    # Warm start: each replan's CEM mean starts at prior + keep x (previous plan shifted by its age - prior),
    # one keep for all rates or one per rate (dx/dt, dy/dt, dpsi/dt): 1 keeps the previous plan, 0 restarts
    # from the action prior (the paper names only the prior). The endpoint view selects heading, hardly
    # speed: under a full warm start the unselected speed random-walks between its clip limits (the oracle
    # executed ~0.39 m/s whatever the prior mean); the default restarts speed from the prior each replan and
    # keeps the heading plan (park to goal 2: 36.9 s to the goal vs 43.8 s; README).
    warm_start_keep: float | tuple[float, float, float] = (0.0, 1.0, 1.0)

    def __post_init__(self):
        keep = np.broadcast_to(np.asarray(self.warm_start_keep, np.float64), (3,))
        if np.any(keep < 0) or np.any(keep > 1):
            raise ValueError(f"warm_start_keep must lie in [0, 1] (one value or one per rate), "
                             f"got {self.warm_start_keep}")


class LoopState(NamedTuple):
    env: State  # batched env state
    tokens: jax.Array  # [B, T, N, E] context frames, oldest first, one control period apart
    proprio: jax.Array  # [B, T, W, C] standardized proprio windows of those frames
    poses: jax.Array  # [B, T, 3] (x, y, yaw) of those frames (for the past actions)
    goal_index: jax.Array  # [B]
    plan_rates: jax.Array  # [B, H, 3] the current plan (warm start of the next)
    plan_step: jax.Array  # [B] control steps since that world's plan was made (the plan step it executes)
    plan_info: jax.Array  # [B, 3] that plan's PLAN_INFO (zeros for a controller)
    step: jax.Array  # [] control steps since the loop started
    key: jax.Array


def endpoint_views(views: ViewRenderer, encoder, poses, actions) -> plan_mod.Rollout:
    """Candidates' true endpoint views as tokens: poses [n, 3], actions [n, K, H, 4] -> Rollout(tokens [n, K,
    N, E], None); ``views`` renders n K poses at once."""
    n, k = actions.shape[:2]
    ends = ctl.compose_pose_changes(jnp.repeat(poses[:, None], k, axis=1), actions)  # [n, K, 3]
    rgb, depth = views.render(ends.reshape(n * k, 3))
    tokens = encoder.encode(encoder.params, preprocess.rgbd(rgb, depth))
    return plan_mod.Rollout(tokens.reshape(n, k, *tokens.shape[1:]), None)


def warm_start(plan_rates, plan_step, new_ep, pcfg: plan_mod.PlannerConfig, keep, control_dt: float):
    """The CEM's initial mean [B, H, 3] for each world's next plan: its current plan [B, H, 3] shifted by its
    age (``plan_step`` [B] control steps), pulled toward the action prior by ``keep`` (``LoopConfig.
    warm_start_keep``); the prior itself for a world whose episode starts now (``new_ep`` [B])."""
    shifted = jax.vmap(lambda r, age: plan_mod.shift_plan(r, pcfg, age * control_dt))(plan_rates, plan_step)
    prior = jnp.broadcast_to(jnp.asarray(pcfg.prior_mean, shifted.dtype), shifted.shape)
    keep = jnp.broadcast_to(jnp.asarray(keep, shifted.dtype), (3,))
    return jnp.where(new_ep[:, None, None], prior, prior + keep * (shifted - prior))


def pose3(pose6):
    """(x, y, yaw) of env poses (x, y, z, roll, pitch, yaw) [..., 6]."""
    return jnp.stack([pose6[..., 0], pose6[..., 1], pose6[..., 5]], -1)


def _context_shape(methods: Sequence[Method], encoder):
    """(context frames, tokens, dim) shared by every model method (they share the context buffers)."""
    shapes = {(m.model_cfg.context_frames, m.model_cfg.num_tokens, m.model_cfg.token_dim, m.model_cfg.proprio_window,
               m.model_cfg.proprio_channels) for m in methods if m.kind == "model"}
    if len(shapes) > 1:
        raise ValueError(f"model methods disagree on (context frames, tokens, dim, window, channels): {shapes}")
    spec = encoder.spec
    t, n, e = (shapes.pop()[:3] if shapes else (1, spec.tokens_per_frame, spec.token_dim))
    if (n, e) != (spec.tokens_per_frame, spec.token_dim):
        raise ValueError(f"encoder {spec.name} gives {spec.tokens_per_frame} x {spec.token_dim} tokens, the models "
                         f"expect {n} x {e}")
    if spec.channels != "rgbd":
        raise ValueError(f"the closed loop encodes in-graph with preprocess.rgbd; encoder {spec.name} takes "
                         f"{spec.channels!r} input (use a patch encoder)")
    return t


class ClosedLoop:
    """Bind an env (B worlds), a frozen encoder and the compared methods; ``init``, ``step``, ``make_run``.

    methods / worlds: which method drives how many worlds (contiguous blocks, in order; sum = B).
    goals: per route, tokens [R, G, N, E] and positions [R, G, 2] (padded; ``n_goals`` [R] real ones), and
    ``goal_route`` [B]: the route each world follows (default: every world route 0, R = 1). The tables are
    stored once per route, not copied per world.
    proprio_stats: (mean [C], std [C]) the models were trained with (the dataset manifest's).
    video_worlds: worlds whose camera frames go into the log (``rgb`` [steps, K, H, W, 3]).
    context_frames: frames of context to keep when no model method sets it (default 1).
    mesh: split the worlds over its devices (``place``, ``parallel.make_mesh(N, "worlds")``): the encoder,
    the CEM and the bookkeeping run sharded; MJX-Warp's physics and rendering run whole on every device
    (``_on_every_device``). Results match the one-device loop to float tolerance.
    ``params`` passed to ``step``/``run``: a tuple with one entry per method (None for the controllers).
    """

    def __init__(self, benv: BatchedEnv, encoder, methods: Sequence[Method], worlds: Sequence[int],
                 planner_cfg: plan_mod.PlannerConfig, loop_cfg: LoopConfig, goal_tokens, goal_xy, n_goals,
                 proprio_stats, video_worlds: Sequence[int] = (), context_frames: int | None = None, mesh=None,
                 goal_route=None):
        dt = benv.env.cfg.control_dt
        if len(methods) != len(worlds) or sum(worlds) != benv.num_worlds or min(worlds) < 1:
            raise ValueError(f"worlds per method {tuple(worlds)} must be positive and sum to the env's "
                             f"{benv.num_worlds} worlds, one entry per method ({len(methods)})")
        if len({m.name for m in methods}) != len(methods):
            raise ValueError(f"method names must be unique: {[m.name for m in methods]}")
        if planner_cfg.step_durations_s[: loop_cfg.replan_every] != (dt,) * loop_cfg.replan_every:
            raise ValueError("the plan's first replan_every steps must each last one control period "
                             f"({dt} s): {planner_cfg.step_durations_s}")
        self.context_frames = _context_shape(methods, encoder)
        if context_frames is not None:  # controllers only, keeping a model's context (eval.candidate_fidelity)
            if any(m.kind == "model" for m in methods) and context_frames != self.context_frames:
                raise ValueError(f"context_frames {context_frames} != the models' {self.context_frames}")
            self.context_frames = int(context_frames)
        self.benv, self.env, self.encoder = benv, benv.env, encoder
        self.methods, self.worlds = tuple(methods), tuple(int(w) for w in worlds)
        starts = np.concatenate([[0], np.cumsum(self.worlds)])
        self.slices = tuple(slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:], strict=True))
        self.kind_id = jnp.asarray(np.repeat([METHOD_KINDS.index(m.kind) for m in methods], self.worlds), jnp.int32)
        self.planned = jnp.asarray(np.repeat([m.kind in PLANNED for m in methods], self.worlds))
        self.pcfg, self.cfg = planner_cfg, loop_cfg
        self.goal_tokens, self.goal_xy = jnp.asarray(goal_tokens), jnp.asarray(goal_xy)
        self.n_goals = jnp.asarray(n_goals, jnp.int32).reshape(-1)
        r = self.goal_tokens.shape[0]
        if self.goal_tokens.ndim != 4 or self.goal_xy.shape[:2] != self.goal_tokens.shape[:2] or \
                self.n_goals.shape != (r,):
            raise ValueError(f"goals per route: tokens [R, G, N, E], positions [R, G, 2], counts [R]; got "
                             f"{self.goal_tokens.shape}, {self.goal_xy.shape}, {self.n_goals.shape}")
        route = np.zeros(benv.num_worlds, np.int32) if goal_route is None else np.asarray(goal_route, np.int32)
        if route.shape != (benv.num_worlds,) or route.min() < 0 or route.max() >= r:
            raise ValueError(f"goal_route must give each of the {benv.num_worlds} worlds one of the {r} goal "
                             f"routes, got {route.tolist()}")
        self.goal_route = jnp.asarray(route)
        self.prop_mean = jnp.asarray(proprio_stats[0], jnp.float32)
        self.prop_std = jnp.asarray(proprio_stats[1], jnp.float32)
        self.planners = tuple(
            planner_model.make_batched_planner(m.model_cfg, planner_cfg) if m.kind == "model" else None
            for m in methods)
        self.video_worlds = tuple(int(w) for w in video_worlds)
        self._rc = self.env.render_context(benv.num_worlds)
        # The oracle renders every oracle world's candidates in one call (Warp fixes the world count).
        self._oracle_slice = [sl for m, sl in zip(self.methods, self.slices, strict=True) if m.kind == "oracle"]
        if len(self._oracle_slice) > 1:
            raise ValueError("at most one oracle method per loop (they would score the same views)")
        n_oracle = sum(self.worlds[i] for i, m in enumerate(self.methods) if m.kind == "oracle")
        self.oracle_views = ViewRenderer(self.env, n_oracle * planner_cfg.num_candidates) if n_oracle else None
        speed = planner_cfg.rate_high[0] if loop_cfg.straight_speed is None else loop_cfg.straight_speed
        self.straight_speed = float(speed)
        self.baseline_speed = float(reference_speed(self.env.cfg.robot) if loop_cfg.baseline_speed is None
                                    else loop_cfg.baseline_speed)
        self.mesh = self._fit(mesh)

    def current_goal_tokens(self, goal_index, sl: slice = slice(None)):
        """The goal image tokens [n, N, E] worlds ``sl`` follow now (``goal_index`` [n]: theirs)."""
        return self.goal_tokens[self.goal_route[sl], goal_index]

    def method_of_world(self) -> list[str]:
        return [m.name for m, n in zip(self.methods, self.worlds, strict=True) for _ in range(n)]

    def encode_views(self, env_state: State):
        """Encoded camera frames [B, N, E], standardized proprio windows [B, W, C] and the RGB frames."""
        rgb, depth = self._on_every_device(lambda d: self.env.render_batch(d, self._rc))(env_state.data)
        tokens = self.encoder.encode(self.encoder.params, preprocess.rgbd(rgb, depth))
        proprio = (env_state.obs["proprio"] - self.prop_mean) / self.prop_std
        return tokens, proprio, rgb

    def _fresh_context(self, tokens, proprio, poses):
        rep = lambda x: jnp.repeat(x[:, None], self.context_frames, axis=1)
        return rep(tokens), rep(proprio), rep(poses)

    def init(self, env_state: State, key) -> LoopState:
        """The loop state at the envs' current states (jitted: an eagerly built state would make the first
        ``run`` call compile a second time)."""
        if not hasattr(self, "_init_jit"):
            self._init_jit = jax.jit(self._init)
        return self._init_jit(env_state, key)

    def _init(self, env_state: State, key) -> LoopState:
        tokens, proprio, _ = self.encode_views(env_state)
        ctx_t, ctx_p, ctx_pose = self._fresh_context(tokens, proprio, pose3(env_state.obs["pose"]))
        b, h = self.benv.num_worlds, len(self.pcfg.step_durations_s)
        rates = jnp.broadcast_to(jnp.asarray(self.pcfg.prior_mean, jnp.float32), (b, h, 3))
        return LoopState(env_state, ctx_t, ctx_p, ctx_pose, jnp.zeros(b, jnp.int32), rates,
                         jnp.zeros(b, jnp.int32), jnp.zeros((b, len(PLAN_INFO)), jnp.float32),
                         jnp.zeros((), jnp.int32), key)

    def model_contexts(self, params, mcfg: ModelConfig, ls: LoopState, sl: slice = slice(None)):
        """The planner's encoded context (``planner_model.ModelContext`` [n...]) of worlds ``sl`` for one model."""
        poses = ls.poses[sl]
        past = pose_change(poses[:, :-1], poses[:, 1:], xp=jnp)
        past = jnp.concatenate([past, jnp.full(past.shape[:-1] + (1,), self.env.cfg.control_dt)], -1)
        proprio = ls.proprio[sl] if mcfg.proprio_input else None
        return jax.vmap(lambda t, p, a: planner_model.model_context(params, mcfg, t, p, a),
                        in_axes=(0, 0 if proprio is not None else None, 0))(ls.tokens[sl], proprio, past)

    def _replan_method(self, i: int, params, ls: LoopState, key, warm):
        """New plan rates [n, H, 3] for method i's worlds."""
        m, sl = self.methods[i], self.slices[i]
        ctx = self.model_contexts(params, m.model_cfg, ls, sl)
        n = self.worlds[i]
        goal = self.current_goal_tokens(ls.goal_index[sl], sl)
        result = self.planners[i](params, ctx, goal, jax.random.split(key, n), m.lambda_fail, warm[sl])
        return result.rates, plan_info(result)

    def _oracle_rollout(self, poses, actions):
        return self._on_every_device(lambda p, a: endpoint_views(self.oracle_views, self.encoder, p, a))(poses, actions)

    def _replan_oracle(self, i: int, ls: LoopState, key, warm):
        sl, n = self.slices[i], self.worlds[i]
        goal = self.current_goal_tokens(ls.goal_index[sl], sl)
        pose = pose3(ls.env.obs["pose"][sl])
        result = plan_mod.plan_batch(self._oracle_rollout, pose, goal, jax.random.split(key, n), 0.0, self.pcfg,
                                     warm[sl])
        return result.rates, plan_info(result)

    def _replan(self, params, ls: LoopState, key, new_ep):
        """Fresh plans [B, H, 3] and their PLAN_INFO [B, 3] for every planned world, warm started by
        ``warm_start`` (a world whose episode starts now starts from the action prior: its old plan is
        another episode's)."""
        warm = warm_start(ls.plan_rates, ls.plan_step, new_ep, self.pcfg, self.cfg.warm_start_keep,
                          self.env.cfg.control_dt)
        rates, info = ls.plan_rates, ls.plan_info
        keys = jax.random.split(key, len(self.methods))
        for i, m in enumerate(self.methods):
            if m.kind in PLANNED:
                r, inf = (self._replan_method(i, params[i], ls, keys[i], warm) if m.kind == "model"
                          else self._replan_oracle(i, ls, keys[i], warm))
                rates, info = rates.at[self.slices[i]].set(r), info.at[self.slices[i]].set(inf)
        return rates, info

    def _controller_actions(self, state: State, goal_index):
        """Actions [B, 4] of the reference-line follower and of straight-to-goal, for every world."""
        env, cfg = self.env, self.cfg
        ref = jax.vmap(lambda s: reference_action(env, None, s, self.baseline_speed, cfg.lookahead)[0])(state)

        def straight(s, target):
            pose = s.obs["pose"]
            v, omega = ctl.pursue_point(pose[:2], pose[5], target, jnp.asarray(self.straight_speed), env.cfg.control)
            return ctl.twist_to_pose_change(v, omega, jnp.asarray(env.cfg.control_dt))

        targets = self.goal_xy[self.goal_route, goal_index]
        return ref, jax.vmap(straight)(state, targets)

    def step(self, params, ls: LoopState):
        """One control step for all worlds (the scan body; also callable on its own): ``restart`` the worlds
        whose episode ended, ``act`` (plan or control, then advance the physics), ``observe`` the result."""
        key, k_plan = jax.random.split(ls.key)
        ls, new_ep = self.restart(ls)
        state, action, rates, plan_step, info = self.act(params, ls, new_ep, k_plan)
        return self.observe(ls, state, action, rates, plan_step, info, key)

    def restart(self, ls: LoopState):
        """Worlds whose last step ended an episode start the next one (``env.reset_done``, the one place
        episodes restart) with a context of their first frame and goal 0. Returns (loop state, new_ep [B])."""
        state = self._on_every_device(jax.vmap(self.env.reset_done))(ls.env)
        new_ep = state.info["time"] <= 0.0
        # The restarted worlds' first frame: rendered only when some world restarted this step (rare),
        # otherwise the newest context frame stands in (and is not used).
        tokens, proprio = jax.lax.cond(jnp.any(new_ep), lambda: self.encode_views(state)[:2],
                                       lambda: (ls.tokens[:, -1], ls.proprio[:, -1]))
        fresh_t, fresh_p, fresh_pose = self._fresh_context(tokens, proprio, pose3(state.obs["pose"]))
        sel = lambda new, old: jnp.where(new_ep.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)
        ls = ls._replace(env=state, tokens=sel(fresh_t, ls.tokens), proprio=sel(fresh_p, ls.proprio),
                         poses=sel(fresh_pose, ls.poses), goal_index=jnp.where(new_ep, 0, ls.goal_index))
        return ls, new_ep

    def act(self, params, ls: LoopState, new_ep, key):
        """Each world's action (its method's plan step or controller) and the physics advanced by it.
        Returns (env state, action [B, 4], plan rates [B, H, 3], plan step [B], plan info [B, 3])."""
        state = ls.env
        # Every world replans every replan_every steps; a world restarted between two replans gets its own
        # plan at once (the whole batch is replanned and only it takes the result; restarts are rare) and
        # executes it from its first step until the next common replan.
        k = ls.step % self.cfg.replan_every
        take = (k == 0) | (new_ep & self.planned)  # a restarted controller world needs no plan
        if any(m.kind in PLANNED for m in self.methods):
            fresh, fresh_info = jax.lax.cond(jnp.any(take), lambda: self._replan(params, ls, key, new_ep),
                                             lambda: (ls.plan_rates, ls.plan_info))
        else:
            fresh, fresh_info = ls.plan_rates, ls.plan_info
        rates = jnp.where(take[:, None, None], fresh, ls.plan_rates)
        info = jnp.where(take[:, None], fresh_info, ls.plan_info)
        plan_step = jnp.where(take, 0, ls.plan_step)
        planned = plan_mod.to_actions(rates, self.pcfg)[jnp.arange(self.benv.num_worlds), plan_step]
        action = planned
        if any(m.kind not in PLANNED for m in self.methods):  # static: no controller work for planner batches
            ref, straight = self._controller_actions(state, ls.goal_index)
            kid = self.kind_id[:, None]
            reference, straight_id = METHOD_KINDS.index("reference"), METHOD_KINDS.index("straight")
            action = jnp.where(kid == reference, ref, jnp.where(kid == straight_id, straight, planned))
        state = self._on_every_device(jax.vmap(self.env.advance))(state, action)
        return state, action, rates, plan_step, info

    def observe(self, ls: LoopState, state: State, action, rates, plan_step, info, key):
        """The new frame into every context, goals advanced, and the step's log. Returns (loop state, log)."""
        env = self.env
        tokens, proprio, rgb = self.encode_views(state)
        push = lambda hist, x: jnp.concatenate([hist[:, 1:], x[:, None]], axis=1)
        xy_yaw = pose3(state.obs["pose"])
        goal_index = jax.vmap(lambda g, p, gx, n: advance_goal(g, p, gx, n, self.cfg.goal_radius,
                                                                self.cfg.pass_corridor))(
            ls.goal_index, xy_yaw[:, :2], self.goal_xy[self.goal_route], self.n_goals[self.goal_route])
        ls = LoopState(state, push(ls.tokens, tokens), push(ls.proprio, proprio), push(ls.poses, xy_yaw),
                       goal_index, rates, plan_step + 1, info, ls.step + 1, key)
        log = {"pose": state.obs["pose"], "action": action, "done": state.done, "failed": state.info["failed"],
               "failure_time": state.info["failure_time"], "goal_index": goal_index,
               "acc_z": state.obs["proprio"][:, -env.cfg.substeps:, _ACC_Z], "episode": state.info["episode"],
               "arrived": state.info["arrived"], "time": state.info["time"], "plan_rates": rates,
               **{name: info[:, j] for j, name in enumerate(PLAN_INFO)}}
        if self.video_worlds:
            log["rgb"] = rgb[jnp.asarray(self.video_worlds)]
        return ls, log

    def _on_every_device(self, fn):
        """``fn`` as is on one device; with a mesh, run whole on every device (replicated in and out).

        MJX-Warp's kernels are side-effecting custom calls without a sharding rule: XLA's SPMD partitioner
        stops at them ("Side-effect HLO must have sharding"), and under ``shard_map`` its Data cannot be
        split either (one contact buffer and counter for the whole batch, ``nworld`` and ``naconmax`` fixed
        in the pytree). So the physics state stays replicated and each device steps and renders all
        worlds; what follows (encoder, CEM) takes its own worlds' slice."""
        if self.mesh is None:
            return fn
        return jax.shard_map(fn, mesh=self.mesh, in_specs=P(), out_specs=P(), check_vma=False)

    def place(self, params, ls: LoopState):
        """With a mesh: the loop state's per-world arrays split over its worlds axis (the physics state
        replicated, see ``_on_every_device``) and the parameters replicated; ``run`` follows that placement."""
        if self.mesh is None:
            return params, ls
        ls = parallel.shard_worlds(ls, self.mesh, self.benv.num_worlds)
        return parallel.replicate(params, self.mesh), ls._replace(env=parallel.replicate(ls.env, self.mesh))

    def with_mesh(self, mesh):
        """The same loop with its worlds split over ``mesh`` (compiled functions are not shared)."""
        other = copy.copy(self)
        other.__dict__.pop("_init_jit", None)
        other.mesh = self._fit(mesh)
        return other

    def _fit(self, mesh):
        """``mesh`` once it is checked to split this loop's worlds evenly (None stays None)."""
        if mesh is not None:
            parallel.check_divisible(self.benv.num_worlds, mesh, "worlds (methods x episodes)")
        return mesh

    def make_run(self, steps: int):
        """Jitted ``run(params, loop_state) -> (loop_state, log [steps, B, ...])``."""

        @jax.jit
        def run(params, ls: LoopState):
            return jax.lax.scan(lambda c, _: self.step(params, c), ls, None, length=steps)

        return run
