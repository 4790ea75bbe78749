"""Candidate-ranking fidelity: does a world model rank the planner's candidates the way the world does?

The number that decides planning. From held-out simulator states (the privileged reference follower drives
each route from perturbed starts; every ``snapshot_every_s`` its worlds' states, with the context the
closed loop would hold, are taken), the planner's first CEM iteration is drawn (K candidates from the
action prior). With ``driver`` naming one of the models, that model drives instead, planning in closed loop
exactly as ``feelwm eval closed-loop`` does, so the states are those its own closed loop visits (off the
reference line, with its own past actions in the context). For each candidate:

* the predicted endpoint goal similarity (the model's rollout against the loop's current goal image) vs
  the true one: the view rendered at the candidate's kinematic endpoint, as the true-view oracle scores it;
* the predicted failure risk (the score's r_fail: mean over the rollout) vs what the simulator gives when
  the candidate is actually driven from that state (the physics of every candidate at once, as worlds).

Reported per route and model: the Spearman correlation of predicted and true similarity over each state's
candidates (averaged over states), how many of the true top-10 % the predicted top-10 % holds, the heading
bias (how far, in total heading change, the predicted top-10 % turns left of the true top-10 %: a model that
ranks well on average can still steer the CEM consistently to one side), and the ROC AUC of predicted risk
for failing vs safe candidates (None when one class is missing, with the counts). The same states also score
a sweep of K constant arcs (the prior's forward speed, yaw rates evenly over the planner's range), V-JEPA
2-AC's "energy landscape": the yaw rate the model's similarity peaks at against the one the true views
peak at, per state ("arcs"). With ``start_state`` the
episode's first state is scored too, separately ("start"): the closed loop's first plans are made there, from
a context of the start frame repeated with zero past actions, which driving states never show.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import plan as plan_mod
from feelwm_jax import planner_model, similarity
from feelwm_jax.eval import say
from feelwm_jax.eval.closed_loop import ClosedLoop, LoopConfig, LoopState, Method, endpoint_views, pose3
from feelwm_jax.eval.episodes import start_poses
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv, State
from feelwm_jax.sim.routes import as_route
from feelwm_jax.sim.views import ViewRenderer
from feelwm_jax.sim.world import build_world, with_routes
from feelwm_jax.stats import roc_auc, spearman


@dataclass(frozen=True)
class CandidateFidelityConfig:
    worlds: int = 8  # reference-follower drives per route (perturbed starts, as the closed loop's episodes)
    snapshots: int = 4  # states taken per drive
    snapshot_every_s: float = 4.0  # s of driving before each state (the first after one interval)
    start_lateral_m: float = 0.3
    start_yaw_rad: float = 0.1
    seed: int = 1  # the closed loop's episodes use seed 0: these states are not its starts
    start_state: bool = True  # also score the drives' first state (reported apart as "start")
    driver: str = "reference"  # who drives between states: the reference follower, or a model's name
    driver_iterations: int = 2  # CEM iterations of a model driver (the closed loop's; paper: 2)
    # The score's risk weight: the model driver plans with it, and "score" ranks the planner's whole predicted
    # score S = z(s_goal) - lambda z(r_fail) (what the CEM selects by) against the true similarity.
    lambda_fail: float = 1.0
    # Also write every candidate's endpoint tokens (true and each model's predicted) and the goal tokens into
    # ranking_ROUTE.npz (float16), so other goal terms can be scored on the same states without a rerun.
    save_tokens: bool = False

    def __post_init__(self):
        if self.worlds < 1 or self.snapshots < 1 or self.snapshot_every_s <= 0:
            raise ValueError(f"worlds and snapshots must be >= 1 and snapshot_every_s > 0, got {self}")
        if self.driver_iterations < 1:
            raise ValueError(f"driver_iterations must be >= 1, got {self.driver_iterations}")
        if self.start_lateral_m < 0 or not 0 <= self.start_yaw_rad <= np.pi:
            raise ValueError(f"start_lateral_m must be >= 0 and start_yaw_rad in [0, pi], got {self}")


def first_iteration_rates(key, pcfg: plan_mod.PlannerConfig, n: int) -> jax.Array:
    """[n, K, H, 3] candidate rates as the CEM's first iteration draws them from the action prior."""
    noise = jax.vmap(lambda k: plan_mod.sampling_noise(k, pcfg)[0])(jax.random.split(key, n))
    mean, std = jnp.asarray(pcfg.prior_mean), jnp.asarray(pcfg.prior_std)
    return jnp.clip(mean + std * noise, jnp.asarray(pcfg.rate_low), jnp.asarray(pcfg.rate_high))


def arc_rates(pcfg: plan_mod.PlannerConfig) -> jax.Array:
    """[K, H, 3] constant arcs: the prior's forward speed, no sideways rate, K yaw rates evenly spaced over
    the planner's range (right turns first)."""
    yaw = jnp.linspace(pcfg.rate_low[2], pcfg.rate_high[2], pcfg.num_candidates)
    one = jnp.stack([jnp.full_like(yaw, pcfg.prior_mean[0]), jnp.zeros_like(yaw), yaw], -1)  # [K, 3]
    return jnp.broadcast_to(one[:, None], (pcfg.num_candidates, pcfg.horizon, 3))


def arc_summary(pred_sim: np.ndarray, true_sim: np.ndarray, yaw_rates: np.ndarray) -> dict:
    """Per state [S, K] over the arc sweep: the yaw rate where predicted and true similarity peak, their
    signed difference (rad/s, positive: the model prefers turning further left), the Spearman, and the mean
    z-scored curves (for the plot). ``peak_fit``: the least-squares line best_pred = gain * best_true + offset
    over states, which tells two failures apart that a mean bias mixes: gain > 1 is a model that turns the
    view too little per yaw rate (it over-steers every correction, left and right alike), an offset is a
    one-sided pull that a closed loop integrates into drift (None with fewer than 2 states or no spread)."""
    z = lambda x: (x - x.mean(1, keepdims=True)) / (x.std(1, keepdims=True) + 1e-9)
    best_p, best_t = yaw_rates[np.argmax(pred_sim, 1)], yaw_rates[np.argmax(true_sim, 1)]
    rho = np.array([spearman(p, t) for p, t in zip(pred_sim, true_sim, strict=True)])
    rho = rho[np.isfinite(rho)]
    fit = None
    if best_t.size >= 2 and np.ptp(best_t) > 0:
        gain, offset = np.polyfit(best_t, best_p, 1)
        fit = {"gain": float(gain), "offset_rad_s": float(offset)}
    return {"yaw_rates": [round(float(w), 4) for w in yaw_rates],
            "best_yaw_rate_pred": [round(float(w), 3) for w in best_p],
            "best_yaw_rate_true": [round(float(w), 3) for w in best_t],
            "bias_rad_s": float(np.mean(best_p - best_t)), "abs_error_rad_s": float(np.mean(np.abs(best_p - best_t))),
            "peak_fit": fit,
            "spearman": float(rho.mean()) if rho.size else None,
            "curve_pred_z": [round(float(v), 3) for v in z(pred_sim).mean(0)],
            "curve_true_z": [round(float(v), 3) for v in z(true_sim).mean(0)]}


def control_actions(rates, pcfg: plan_mod.PlannerConfig, control_dt: float) -> jax.Array:
    """Rates [..., H, 3] -> the per-control-step pose-change actions [..., S, 4] that execute the whole plan."""
    ends = np.cumsum(pcfg.step_durations_s)
    steps = int(round(ends[-1] / control_dt))
    idx = np.minimum(np.searchsorted(ends, (np.arange(steps) + 0.5) * control_dt, side="right"), len(ends) - 1)
    r = rates[..., idx, :] * control_dt
    return jnp.concatenate([r, jnp.full(r.shape[:-1] + (1,), control_dt, r.dtype)], -1)


# What carries a world's physical state from one step to the next (``RoughTerrainEnv.reset_done`` selects the
# same fields): the rest of MJX's Data is recomputed by the next step.
_DATA_STATE = ("qpos", "qvel", "ctrl", "time", "qacc_warmstart", "act")


def replicate_states(base: State, states: State, k: int) -> State:
    """Each of n worlds' states k times, in the Data of an env built for n k worlds (``base``: any of its
    states; Warp sizes its Data by the world count, so a plain ``jnp.repeat`` of the Data would not step)."""
    rep = lambda x: jnp.repeat(x, k, axis=0)
    data = base.data.replace(**{f: rep(getattr(states.data, f)) for f in _DATA_STATE})
    return State(data, *(jax.tree.map(rep, x) for x in (states.obs, states.reward, states.done, states.metrics,
                                                         states.info)))


def drive_candidates(env: RoughTerrainEnv, base: State, states: State, actions) -> tuple[jax.Array, jax.Array]:
    """Physics of every candidate: states [n] (env States), actions [n, K, S, 4] -> (failed [n, K]: the episode
    ended in a failure before the plan's end, a world that ends otherwise counts as safe; end [n, K, 3]: the
    pose (x, y, yaw) where it ended or the plan did). ``env`` and ``base`` hold n K worlds
    (``replicate_states``)."""
    n, k = actions.shape[:2]

    def body(carry, a):
        st, ended, failed, end = carry
        st = jax.vmap(env.step)(st, a)
        newly = st.done & ~ended
        end = jnp.where(ended[:, None], end, pose3(st.obs["pose"]))  # frozen at the step that ended it
        return (st, ended | st.done, failed | (newly & jnp.any(st.info["failed"], -1)), end), None

    flat = jnp.moveaxis(actions.reshape(n * k, *actions.shape[2:]), 1, 0)  # [S, n K, 4]
    zeros = jnp.zeros(n * k, bool)
    rep = replicate_states(base, states, k)
    (_, _, failed, end), _ = jax.lax.scan(body, (rep, zeros, zeros, pose3(rep.obs["pose"])), flat)
    return failed.reshape(n, k), end.reshape(n, k, 3)


class _Route:
    """One route's reference drives, goal images, renderer and jitted pieces."""

    def __init__(self, route, goals, encoder, proprio_stats, pcfg, context_frames: int,
                 cfg: CandidateFidelityConfig, env_cfg: EnvConfig | None, driver: Method):
        self.route, self.cfg, self.pcfg = as_route(route), cfg, pcfg
        drive_s = cfg.snapshots * cfg.snapshot_every_s + 10 * sum(pcfg.step_durations_s)  # no timeout meanwhile
        ecfg = dataclasses.replace(env_cfg or EnvConfig(), start=self.route.name, start_mode="route_start",
                                   episode_seconds=float(drive_s))
        world = with_routes(build_world(ecfg.world, ecfg.terrain_seed, ecfg.robot), self.route)
        self.env = RoughTerrainEnv(ecfg, num_worlds=cfg.worlds, world=world)
        benv = BatchedEnv(self.env)
        starts = start_poses(self.route, cfg.worlds, cfg.seed, cfg.start_lateral_m, cfg.start_yaw_rad)
        rid = self.env.route_names.index(self.route.name)
        self.state0 = benv.reset_at(jax.random.split(jax.random.key(cfg.seed), cfg.worlds), jnp.asarray(starts),
                                    jnp.full(cfg.worlds, rid, jnp.int32))
        tokens = goals.tokens(encoder)
        g = len(goals.xy)
        loop_pcfg = pcfg if driver.kind != "model" else dataclasses.replace(pcfg, iterations=cfg.driver_iterations)
        self.loop = ClosedLoop(benv, encoder, [driver], [cfg.worlds], loop_pcfg,
                               LoopConfig(), tokens[None], goals.xy[None], [g], proprio_stats,
                               context_frames=context_frames)
        self.run = self.loop.make_run(int(round(cfg.snapshot_every_s / ecfg.control_dt)))
        nk = cfg.worlds * pcfg.num_candidates
        self.views = ViewRenderer(self.env, nk)
        self.physics = RoughTerrainEnv(ecfg, num_worlds=nk, world=world)  # one world per candidate
        self.physics_base = BatchedEnv(self.physics).reset_at(
            jax.random.split(jax.random.key(cfg.seed), nk), jnp.asarray(np.repeat(starts, pcfg.num_candidates, 0)),
            jnp.full(nk, rid, jnp.int32))
        self.encoder = encoder
        self.truth = jax.jit(self._truth)
        self.true_similarity = jax.jit(self._true_similarity)

    def _true_similarity(self, ls: LoopState, actions):
        """True endpoint similarity [n, K] of candidates ``actions`` [n, K, H, 4] (views only, no physics)."""
        return self._true_views(ls, actions)[0]

    def _true_views(self, ls: LoopState, actions):
        """(true endpoint similarity [n, K], the endpoint tokens [n, K, N, E])."""
        goal = self.loop.current_goal_tokens(ls.goal_index)
        views = endpoint_views(self.views, self.encoder, pose3(ls.env.obs["pose"]), actions)
        sim = jax.vmap(lambda f, g: similarity.goal_score(f, g, self.pcfg.goal_objective))(views.final_tokens, goal)
        return sim, views.final_tokens

    def _truth(self, ls: LoopState, actions, rates):
        """Every world's candidates [n, K]: true endpoint similarity, physics failure, how far the physics
        ended from the kinematic endpoint (m; the controller's tracking over the plan), and the true endpoint
        tokens [n, K, N, E] with the goal tokens [n, N, E]."""
        sim, tokens = self._true_views(ls, actions)
        pose = pose3(ls.env.obs["pose"])
        failed, end = drive_candidates(self.physics, self.physics_base, ls.env,
                                       control_actions(rates, self.pcfg, self.env.cfg.control_dt))
        kin = ctl.compose_pose_changes(jnp.repeat(pose[:, None], actions.shape[1], axis=1), actions)
        goal = self.loop.current_goal_tokens(ls.goal_index)
        return sim, failed, jnp.linalg.norm(end[..., :2] - kin[..., :2], axis=-1), tokens, goal


def _predictor(loop: ClosedLoop, mcfg, pcfg):
    def predict(params, ls: LoopState, actions):
        ctx = loop.model_contexts(params, mcfg, ls)
        tokens, risk = jax.vmap(planner_model.rollout_steps(params, mcfg))(ctx, actions)  # [n, K, H, N, E]
        goal = loop.current_goal_tokens(ls.goal_index)
        score = lambda f, g: similarity.goal_score(f, g, pcfg.goal_objective)
        # the goal term at every horizon step [n, K, H]; its last step is the planner's s_goal
        step_sim = jax.vmap(jax.vmap(score, in_axes=(1, None), out_axes=1))(tokens, goal)
        # risk per horizon step [n, K, H] (the score's r_fail is its mean); predicted endpoint tokens [n, K, N, E]
        return step_sim[..., -1], risk, tokens[:, :, -1], step_sim

    return jax.jit(predict)


def _mean_risk(pred: tuple) -> tuple:
    """(similarity, per-step risk [n, K, H] | None, ...) -> (similarity, the score's r_fail [n, K] | None)."""
    sim, risk = pred[:2]
    return sim, None if risk is None else risk.mean(-1)


def planner_score(sim: np.ndarray, risk: np.ndarray, lambda_fail: float, risk_std_floor: float = 0.0) -> np.ndarray:
    """The CEM's score S [S, K] of each state's candidates from predicted similarity and mean risk [S, K]."""
    fn = jax.vmap(lambda s, r: plan_mod.combine(s, r, lambda_fail, risk_std_floor))
    return np.asarray(fn(jnp.asarray(sim), jnp.asarray(risk)))


def _mean(x) -> float | None:
    return float(np.mean(x)) if np.size(x) else None


def mean_finite(x) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def ranking_summary(pred_sim: np.ndarray, true_sim: np.ndarray, elite_fraction: float = 0.1,
                    turn: np.ndarray | None = None) -> dict:
    """Spearman per state and the overlap of the predicted and true elite sets: [S, K] arrays. ``turn`` [S, K]:
    each candidate's total heading change (rad, left positive), for the heading bias of the predicted elites
    (mean turn of the predicted top minus that of the true top, per state)."""
    rho = np.array([spearman(p, t) for p, t in zip(pred_sim, true_sim, strict=True)])
    m = max(1, int(round(elite_fraction * pred_sim.shape[1])))
    top_p, top_t = np.argsort(-pred_sim, axis=1)[:, :m], np.argsort(-true_sim, axis=1)[:, :m]
    overlap = [len(set(p) & set(t)) / m for p, t in zip(top_p, top_t, strict=True)]
    finite = rho[np.isfinite(rho)]
    out = {"spearman": mean_finite(rho),
           "spearman_median": float(np.median(finite)) if finite.size else None,
           "spearman_per_state": [None if not np.isfinite(r) else round(float(r), 4) for r in rho],
           "elite_overlap": float(np.mean(overlap)), "elite_overlap_chance": m / pred_sim.shape[1]}
    if turn is not None and len(turn):
        rows = np.arange(len(turn))[:, None]
        bias = turn[rows, top_p].mean(1) - turn[rows, top_t].mean(1)
        out |= {"heading_bias_rad": float(bias.mean()), "heading_bias_abs_rad": float(np.abs(bias).mean()),
                "heading_bias_per_state": [round(float(b), 3) for b in bias]}
    return out


def _finite(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def risk_summary(step_risk: np.ndarray | None, failed: np.ndarray) -> dict:
    """AUCs of predicted risk for failing vs safe candidates. step_risk [S, K, H] (per horizon step), failed [S, K].

    ``risk_auc``: the score's r_fail (the mean over the rollout), pooled over states. ``risk_auc_within_state``:
    the mean AUC over the states that hold both classes, with the pool's mean risk level removed: what ranks the
    candidates inside one CEM pool. ``risk_auc_per_step``: pooled, each horizon step's risk alone."""
    counts = {"failing": int(failed.sum()), "safe": int((~failed).sum())}
    if step_risk is None:
        return {"risk_auc": None, "risk_counts": counts}
    mean = step_risk.mean(-1)
    mixed = [s for s in range(len(failed)) if 0 < failed[s].sum() < failed[s].size]
    within = [roc_auc(failed[s], mean[s]) for s in mixed]
    return {"risk_auc": _finite(roc_auc(failed.ravel(), mean.ravel())), "risk_counts": counts,
            "risk_auc_within_state": mean_finite(within) if within else None, "risk_states_mixed": len(mixed),
            # each mixed state: (index, failing candidates, AUC, the risk's spread there: what z(r_fail) divides)
            "risk_mixed_states": [(s, int(failed[s].sum()), round(float(a), 3), round(float(np.std(mean[s])), 4))
                                  for s, a in zip(mixed, within, strict=True)],
            "risk_auc_per_step": [_finite(roc_auc(failed.ravel(), step_risk[..., h].ravel()))
                                  for h in range(step_risk.shape[-1])]}


def _summaries(sim, risk, true_sim, turn, arc_sim, arc_risk, arc_true, yaw_rates, elite_fraction,
               lambda_fail, risk_std_floor: float = 0.0) -> dict:
    """ranking_summary + "arcs" of the predicted similarity, and the same under "score" for the planner's score
    (with the risk's spread: std over each state's candidates, mean over states; whether the risk prefers a side:
    ``risk_turn_spearman``, the mean over states of Spearman(predicted risk, candidate's heading change), and
    ``arcs_risk``, the mean predicted risk of each constant-twist arc, in ``arcs``' yaw-rate order)."""
    out = {**ranking_summary(sim, true_sim, elite_fraction, turn), "arcs": arc_summary(arc_sim, arc_true, yaw_rates)}
    if risk is not None:
        score = lambda s, r: planner_score(s, r, lambda_fail, risk_std_floor)
        out["score"] = {**ranking_summary(score(sim, risk), true_sim, elite_fraction, turn),
                        "lambda_fail": lambda_fail, "risk_std_floor": risk_std_floor,
                        "risk_mean": float(np.mean(risk)), "risk_spread": float(np.mean(np.std(risk, axis=1))),
                        "risk_turn_spearman": None if turn is None else mean_finite(
                            [spearman(r, t) for r, t in zip(risk, turn, strict=True)]),
                        "arcs_risk": [round(float(x), 5) for x in np.mean(arc_risk, axis=0)],
                        "arcs": arc_summary(score(arc_sim, arc_risk), arc_true, yaw_rates)}
    return out


def candidate_fidelity(models: dict, routes, goals: dict, encoder, proprio_stats, pcfg: plan_mod.PlannerConfig,
                       cfg: CandidateFidelityConfig = CandidateFidelityConfig(), env_cfg: EnvConfig | None = None,
                       log=say, arrays_out=None) -> dict:
    """Ranking fidelity of every model in ``models`` (name -> (params, ModelConfig)) on each route
    (``goals``: route name -> GoalSet, as the closed loop records them). Returns {route: {"states",
    "true_spread", "failure_rate", "models": {name: ranking_summary | risk_summary}}}. ``arrays_out``: a folder
    that also gets ``ranking_ROUTE.npz``, every state's candidates (true similarity, physics failure, heading
    change; each model's predicted similarity, its goal term at every horizon step and its per-step risk, in
    ``names`` order), for analysis without a rerun."""
    frames = {m.context_frames for _, m in models.values()}
    if len(frames) != 1:
        raise ValueError(f"the models disagree on context frames: {sorted(frames)}")
    context_frames = frames.pop()
    if cfg.driver == "reference":
        driver, driver_params = Method("Reference follower", "reference"), (None,)
    elif cfg.driver in models:
        params, mcfg = models[cfg.driver]
        driver, driver_params = Method(cfg.driver, "model", mcfg, cfg.lambda_fail), (params,)
    else:
        raise ValueError(f"driver {cfg.driver!r} is neither 'reference' nor one of the models {sorted(models)}")
    out = {}
    for route in routes:
        t0 = time.perf_counter()
        r = _Route(route, goals[as_route(route).name], encoder, proprio_stats, pcfg, context_frames, cfg, env_cfg,
                   driver)
        predictors = {name: _predictor(r.loop, mcfg, pcfg) for name, (_, mcfg) in models.items()}
        ls = r.loop.init(r.state0, jax.random.key(cfg.seed + 1))
        key = jax.random.key(cfg.seed + 2)
        true_sim, failed, tracking, turns, pred = [], [], [], [], {name: ([], []) for name in models}
        step_sims = {name: [] for name in models}
        tokens = {"true_tokens": [], "goal_tokens": [], **{f"tokens_{i}": [] for i in range(len(models))}}
        where = []  # each scored state's (x, y, yaw) and the goal image it plans toward
        start = {}
        sweep = arc_rates(pcfg)
        arcs = jnp.broadcast_to(plan_mod.to_actions(sweep, pcfg), (cfg.worlds,) + sweep.shape[:-1] + (4,))
        yaw_rates = np.asarray(sweep[:, 0, 2])
        arc_true, arc_pred = [], {name: [] for name in models}
        for snap in range(-1 if cfg.start_state else 0, cfg.snapshots):
            if snap >= 0:
                ls, _ = r.run(driver_params, ls)
            key, sub = jax.random.split(key)
            rates = first_iteration_rates(sub, pcfg, cfg.worlds)
            actions = plan_mod.to_actions(rates, pcfg)
            sim, fail, gap, true_tok, goal_tok = jax.device_get(r.truth(ls, actions, rates))
            turn = np.asarray(jax.device_get(jnp.sum(actions[..., 2], -1)))
            live = ~np.asarray(jax.device_get(ls.env.done)) & (np.asarray(ls.env.info["episode"]) == 0)
            keep = lambda x, live=live: None if x is None else np.asarray(x)[live]
            preds, a_pred = {}, {}
            for name, (params, _) in models.items():
                preds[name] = tuple(map(keep, jax.device_get(predictors[name](params, ls, actions))))
                a_pred[name] = tuple(map(keep, jax.device_get(predictors[name](params, ls, arcs))))
            a_true = keep(jax.device_get(r.true_similarity(ls, arcs)))
            if snap < 0:  # the episode's first state: reported apart, not pooled with the driving states
                start = {name: _summaries(*_mean_risk(preds[name]), keep(sim), keep(turn), *_mean_risk(a_pred[name]),
                                          a_true, yaw_rates,
                                          pcfg.elite_fraction, cfg.lambda_fail, pcfg.risk_std_floor)
                         for name in models}
                log(f"[fidelity {r.route.name}] start state: {int(live.sum())} worlds "
                    f"({time.perf_counter() - t0:.0f} s)")
                continue
            pose, goal = (np.asarray(jax.device_get(x)) for x in (ls.poses[:, -1], ls.goal_index))
            where += [[round(float(a), 3) for a in p] + [int(g)] for p, g in zip(pose[live], goal[live], strict=True)]
            true_sim.append(sim[live])
            failed.append(fail[live])
            tracking.append(gap[live][~fail[live]])
            turns.append(turn[live])
            arc_true.append(a_true)
            if cfg.save_tokens:
                tokens["true_tokens"].append(np.asarray(true_tok)[live].astype(np.float16))
                tokens["goal_tokens"].append(np.asarray(goal_tok)[live].astype(np.float16))
                for i, name in enumerate(models):
                    tokens[f"tokens_{i}"].append(preds[name][2].astype(np.float16))
            for name, (s, risk, _, steps) in preds.items():
                step_sims[name].append(steps)
                arc_pred[name].append(a_pred[name])
                pred[name][0].append(s)
                pred[name][1].append(risk)
            log(f"[fidelity {r.route.name}] state {snap + 1}/{cfg.snapshots}: {int(live.sum())} worlds, "
                f"{int(fail[live].sum())}/{fail[live].size} candidates fail in physics "
                f"({time.perf_counter() - t0:.0f} s)")
        ts, fl, tn = np.concatenate(true_sim), np.concatenate(failed), np.concatenate(turns)
        per_model = {}
        for name, (sims, risks) in pred.items():
            ps = np.concatenate(sims)
            rk_steps = None if risks[0] is None else np.concatenate(risks)
            rk = None if rk_steps is None else rk_steps.mean(-1)
            a_s = np.concatenate([a[0] for a in arc_pred[name]])
            a_r = None if rk is None else np.concatenate([a[1] for a in arc_pred[name]]).mean(-1)
            per_model[name] = {**_summaries(ps, rk, ts, tn, a_s, a_r, np.concatenate(arc_true), yaw_rates,
                                            pcfg.elite_fraction, cfg.lambda_fail, pcfg.risk_std_floor),
                               **risk_summary(rk_steps, fl)}
            if name in start:
                per_model[name]["start"] = start[name]
        if arrays_out is not None:
            arrays = {"names": np.array(list(pred)), "state_poses": np.array(where, np.float32).reshape(-1, 4),
                      "true_similarity": ts, "failed": fl, "turn": tn}
            for i, (name, (sims, risks)) in enumerate(pred.items()):
                arrays[f"similarity_{i}"] = np.concatenate(sims)
                arrays[f"similarity_steps_{i}"] = np.concatenate(step_sims[name])  # [S, K, H]
                if risks[0] is not None:
                    arrays[f"risk_steps_{i}"] = np.concatenate(risks)
            if cfg.save_tokens:
                arrays.update({k: np.concatenate(v) for k, v in tokens.items()})
            np.savez_compressed(Path(arrays_out) / f"ranking_{r.route.name}.npz", **arrays)
        out[r.route.name] = {"states": int(len(ts)), "candidates": pcfg.num_candidates, "driver": driver.name,
                             "true_spread": float(np.mean(np.std(ts, axis=1))) if len(ts) else None,
                             "failure_rate": float(fl.mean()) if fl.size else None,
                             "physics_vs_kinematic_end_m": _mean(np.concatenate(tracking)),
                             "state_poses": where, "state_poses_fields": ["x", "y", "yaw", "goal_index"],
                             "models": per_model,
                             "wall_s": round(time.perf_counter() - t0, 1)}
    return out
