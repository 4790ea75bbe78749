"""The goal signal OFF the reference line: does the true view bring a robot that drifted sideways back?

The goal-signal benchmark (``goal_signal``) scores poses within +-0.3 m of the line. A closed loop drifts
further (C5 on park passed its last goal 3-6 m to the side), and there the last goal image oriented the robot
parallel to the line instead of back toward the goal (README, issue 13). This is the measurement of that
basin, per route and encoder, from poses moved sideways by each of ``offsets_m`` (left positive) from
points every ``spacing_m`` on the reference line, against the goal image ``goal_m`` further along the line
(the closed loop's goal spacing), recorded as ``goal_signal.line_pose`` faces it:

* **Heading sweep.** Views at ``headings`` headings spanning +-``span_deg`` around the direction from the
  offset pose to the goal; the best-scored heading's error against that direction: ``within_15deg``,
  ``abs_error_deg``, and ``toward_parallel_deg`` (the error's component toward the line's own heading,
  which a goal image that orients without localizing picks; ``parallel_deg`` is where that heading is).
* **Arc choice.** From the offset pose facing along the line (the heading a drift leaves it with), the
  planner's constant-twist arcs (``GoalSignalConfig``): ``within_one`` and ``regret_m`` as on the line.

Targets (``TARGETS``): at every offset the heading sweep within 15 deg in >= 80 % of poses and the arc choice
within one arc in >= 90 %, with <= 0.15 m regret, as the on-line benchmark asks.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from feelwm_jax.bench import goal_signal as gs
from feelwm_jax.bench.goal_signal import TARGETS, GoalSignalConfig, RankingGroups, arc_ends, encode_views, line_pose
from feelwm_jax.eval import say
from feelwm_jax.geometry import wrap_angle
from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.routes import as_route
from feelwm_jax.sim.views import ViewRenderer


@dataclass(frozen=True)
class BasinConfig:
    offsets_m: tuple[float, ...] = (-3.0, -1.5, 1.5, 3.0)  # sideways from the line, left positive
    spacing_m: float = 2.0  # between line points
    start_m: float = 0.0  # arc length of the first line point
    goal_m: float = 5.0  # the goal image this far along the line (the loop's goal spacing, eval.goals)
    headings: int = 25
    span_deg: float = 90.0

    def __post_init__(self):
        if (not self.offsets_m or self.spacing_m <= 0 or self.goal_m <= 0 or self.headings < 2 or self.span_deg <= 0
                or self.start_m < 0):
            raise ValueError(f"BasinConfig needs offsets, spacing_m > 0, goal_m > 0, headings >= 2, span_deg > 0, "
                             f"start_m >= 0: {self}")


@dataclass
class BasinViews:
    """Views of one route's basin measurement. O offsets, S line points, K headings, A arcs."""

    route: str
    offsets_m: np.ndarray  # [O]
    points: np.ndarray  # [S, 3] line points (x, y, line heading)
    goals: np.ndarray  # [S, 3] goal poses
    starts: np.ndarray  # [O, S, 3] offset poses facing along the line
    to_goal: np.ndarray  # [O, S] direction from the offset pose to the goal
    sweep_deg: np.ndarray  # [K] heading offsets around to_goal
    ends: np.ndarray  # [O, S, A, 3] arc end poses from the starts
    sweep_rgb: np.ndarray  # [O, S, K, H, W, 3]
    sweep_depth: np.ndarray
    end_rgb: np.ndarray  # [O, S, A, H, W, 3]
    end_depth: np.ndarray
    goal_rgb: np.ndarray  # [S, H, W, 3]
    goal_depth: np.ndarray


def basin_geometry(reference, bcfg: BasinConfig, gcfg: GoalSignalConfig) -> dict:
    """Line points, goals, offset starts, goal directions, swept and arc-end poses (no rendering)."""
    _, cum = gs._line(reference)
    s = np.arange(bcfg.start_m, cum[-1] - bcfg.goal_m + 1e-9, bcfg.spacing_m)
    if not s.size:
        raise ValueError(f"the reference line ({cum[-1]:.1f} m) is shorter than goal_m = {bcfg.goal_m} m")
    points = line_pose(reference, s, gcfg.goal_lookahead_m)
    goals = line_pose(reference, s + bcfg.goal_m, gcfg.goal_lookahead_m)
    off = np.asarray(bcfg.offsets_m, np.float64)
    normal = np.stack([-np.sin(points[:, 2]), np.cos(points[:, 2])], -1)  # left of the line
    xy = points[None, :, :2] + off[:, None, None] * normal[None]
    starts = np.concatenate([xy, np.broadcast_to(points[None, :, 2:], xy.shape[:2] + (1,))], -1)
    to_goal = np.arctan2(goals[None, :, 1] - xy[..., 1], goals[None, :, 0] - xy[..., 0])
    sweep_deg = np.linspace(-bcfg.span_deg, bcfg.span_deg, bcfg.headings)
    yaw = to_goal[..., None] + np.radians(sweep_deg)
    swept = np.concatenate([np.broadcast_to(xy[:, :, None], yaw.shape + (2,)), yaw[..., None]], -1)
    ends = arc_ends(starts.reshape(-1, 3), gcfg.arc_speed, gcfg.yaw_rates, gcfg.arc_seconds)
    return {"offsets_m": off, "points": points, "goals": goals, "starts": starts, "to_goal": to_goal,
            "sweep_deg": sweep_deg, "swept": swept, "ends": ends.reshape(*starts.shape[:2], -1, 3)}


def render_basin_views(renderer, route, bcfg: BasinConfig, gcfg: GoalSignalConfig, sweep: bool = True) -> BasinViews:
    """Render one route's basin views (``renderer``: a ``sim.views.ViewRenderer``); without ``sweep`` only the
    arc ends and goals (what training needs: the swept views are then empty, K = 0)."""
    g = basin_geometry(route.reference, bcfg, gcfg)
    if not sweep:
        g["swept"], g["sweep_deg"] = g["swept"][:, :, :0], g["sweep_deg"][:0]
    parts = [g["swept"].reshape(-1, 3), g["ends"].reshape(-1, 3), g["goals"]]
    rgb, depth = renderer.render_many(np.concatenate(parts))
    cut = np.cumsum([len(p) for p in parts[:-1]])
    (sr, er, gr), (sd, ed, gd) = np.split(rgb, cut), np.split(depth, cut)
    frame = rgb.shape[1:]
    return BasinViews(route.name, g["offsets_m"], g["points"], g["goals"], g["starts"], g["to_goal"],
                      g["sweep_deg"], g["ends"], sr.reshape(*g["swept"].shape[:3], *frame),
                      sd.reshape(*g["swept"].shape[:3], *frame[:2]), er.reshape(*g["ends"].shape[:3], *frame),
                      ed.reshape(*g["ends"].shape[:3], *frame[:2]), gr, gd)


def basin_metrics(views: BasinViews, sweep_tokens, end_tokens, goal_tokens, objective: str = "cosine") -> dict:
    """Per offset ("+1.5m", ...): heading-sweep and arc-choice metrics (module docstring) from tokens
    sweep [O, S, K, N, E], ends [O, S, A, N, E], goals [S, N, E]; ``"all"`` pools every offset."""
    score = gs._scorer(objective)
    sd = views.sweep_deg
    rows, pooled = {}, {k: [] for k in ("err", "toward", "par", "within", "regret", "chance_within", "chance_regret")}
    for i, off in enumerate(views.offsets_m):
        sims = np.asarray(score(jnp.asarray(sweep_tokens[i]), jnp.asarray(goal_tokens)))  # [S, K]
        err = sd[gs._best(sims)]
        parallel = np.degrees(wrap_angle(views.points[:, 2] - views.to_goal[i]))
        toward = err * np.sign(parallel)  # > 0: turned toward the line's own heading, away from the goal
        asims = np.asarray(score(jnp.asarray(end_tokens[i]), jnp.asarray(goal_tokens)))  # [S, A]
        dist = np.linalg.norm(views.ends[i, :, :, :2] - views.goals[:, None, :2], axis=-1)
        best, near = gs._best(asims), np.argmin(dist, 1)
        idx, arcs = np.arange(len(best)), np.arange(dist.shape[1])[None]
        within = np.abs(best - near) <= 1
        regret = dist[idx, best] - dist[idx, near]
        chance_within = np.mean(np.abs(arcs - near[:, None]) <= 1, 1)
        chance_regret = np.mean(dist - dist[idx, near][:, None], 1)
        for k, v in zip(pooled, (err, toward, np.abs(parallel), within, regret, chance_within, chance_regret),
                        strict=True):
            pooled[k].append(v)
        rows[f"{off:+g}m"] = _row(err, toward, np.abs(parallel), within, regret, chance_within, chance_regret, sd)
    rows["all"] = _row(*(np.concatenate(v) for v in pooled.values()), sd)
    return rows


def _row(err, toward, parallel, within, regret, chance_within, chance_regret, sweep_deg) -> dict:
    return {"n": int(err.size),
            "heading": {"within_15deg": round(float(np.mean(np.abs(err) <= 15.0 + 1e-9)), 3),
                        "abs_error_deg": round(float(np.abs(err).mean()), 1),
                        "toward_parallel_deg": round(float(toward.mean()), 1),
                        "parallel_deg": round(float(parallel.mean()), 1),
                        "chance_within_15deg": round(float(np.mean(np.abs(sweep_deg) <= 15.0 + 1e-9)), 3)},
            "arc_choice": {"within_one": round(float(within.mean()), 3), "regret_m": round(float(regret.mean()), 3),
                           "chance_within_one": round(float(chance_within.mean()), 3),
                           "chance_regret_m": round(float(chance_regret.mean()), 3)}}


def evaluate_basin(encoder, views: list[BasinViews], objective: str = "cosine") -> dict:
    """``basin_metrics`` of one encoder on every route's basin views."""
    return {v.route: basin_metrics(v, encode_views(encoder, v.sweep_rgb, v.sweep_depth),
                                   encode_views(encoder, v.end_rgb, v.end_depth),
                                   encode_views(encoder, v.goal_rgb, v.goal_depth), objective) for v in views}


@dataclass
class BasinBench:
    """The basin as part of ``goal_signal.bench_goal_signal``: views rendered once, scored per encoder."""

    cfg: BasinConfig
    views: list = dataclasses.field(default_factory=list)

    def render(self, renderer, routes, gcfg: GoalSignalConfig) -> None:
        self.views = [render_basin_views(renderer, as_route(r), self.cfg, gcfg) for r in routes]

    def evaluate(self, encoder, objective: str) -> dict:
        result = evaluate_basin(encoder, self.views, objective)
        return {"basin": result, "meets_basin_targets": meets_basin_targets(result)}


def meets_basin_targets(routes: dict) -> bool:
    """Every route's every offset within the targets (module docstring)."""
    return all(r["heading"]["within_15deg"] >= TARGETS["within_15deg"]
               and r["arc_choice"]["within_one"] >= TARGETS["within_one"]
               and r["arc_choice"]["regret_m"] <= TARGETS["regret_m"]
               for route in routes.values() for key, r in route.items() if key != "all")


# ------------------------------------------------------------------------------------------ training


def ranking_groups(views: list[BasinViews]) -> RankingGroups:
    """One group per (offset, line point): the arcs from the offset start, scored against the goal image,
    with each end's distance to the goal (what ``encoders.conv.fit`` learns to rank)."""
    def cat(f):
        return np.concatenate([f(v) for v in views])

    def per_start(a):  # [S, ...] goal arrays repeated for every offset
        return lambda v: np.broadcast_to(a(v)[None], (len(v.offsets_m), *a(v).shape)).reshape(-1, *a(v).shape[1:])

    dist = cat(lambda v: np.linalg.norm(v.ends[..., :2] - v.goals[None, :, None, :2], axis=-1).reshape(
        -1, v.ends.shape[2]))
    return RankingGroups(cat(lambda v: v.end_rgb.reshape(-1, *v.end_rgb.shape[2:])),
                         cat(lambda v: v.end_depth.reshape(-1, *v.end_depth.shape[2:]).astype(np.float16)),
                         cat(per_start(lambda v: v.goal_rgb)),
                         cat(per_start(lambda v: v.goal_depth.astype(np.float16))), dist.astype(np.float32))


def training_basin_views(seeds, repeats: int, routes, env_cfg=None, batch: int = 128, log=say) -> list[BasinViews]:
    """Basin views for fitting encoders on terrain seeds other than the evaluation's: ``repeats`` passes over
    every route, each with its own line points (a shifted start), offsets (+-0.75 .. +-3 m, shifted by a
    third of the step per pass), arc speed (0.5 / 1.0 / 0.7 m/s) and goal distance (5 / 3 / 4 m)."""
    out, t0 = [], time.perf_counter()
    for seed in seeds:
        env = RoughTerrainEnv(dataclasses.replace(env_cfg or EnvConfig(), terrain_seed=int(seed)), num_worlds=batch)
        renderer = ViewRenderer(env, batch)
        for k in range(repeats):
            step = 0.75 * (1 + (k % 3) / 3)
            offsets = tuple(float(sgn * step * j) for j in range(1, 5) for sgn in (-1, 1) if step * j <= 3.0 + 1e-9)
            bcfg = BasinConfig(offsets_m=offsets, spacing_m=1.5, start_m=0.5 * (k % 3), goal_m=(5.0, 3.0, 4.0)[k % 3])
            gcfg = GoalSignalConfig(arc_speed=(0.5, 1.0, 0.7)[k % 3])
            out += [render_basin_views(renderer, as_route(r), bcfg, gcfg, sweep=False) for r in routes]
            log(f"[goal-basin] training views: terrain seed {seed}, pass {k + 1}/{repeats} "
                f"({time.perf_counter() - t0:.0f} s)")
    return out
