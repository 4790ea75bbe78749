"""The goal signal on true views: the first link of the planning chain, measured with no world model.

A world model can only plan toward a goal image if, for the *true* future views, the planner's own goal
similarity prefers the candidate that ends nearest the goal. This measures that on rendered views
(``sim.views.ViewRenderer``), per route and encoder:

* **Arc choice.** From poses on the route's reference line every ``point_spacing_m`` (``perturbations``
  per point, each moved by uniform +-``pose_noise_xy`` m in x and y and turned by +-``pose_noise_yaw``
  rad), the end views of ``arcs`` constant-twist arcs the planner could drive (forward rate
  ``arc_speed``, yaw rates evenly spaced over +-``yaw_rate_max``, for ``arc_seconds``: by default the
  planner's prior speed, its yaw-rate limit and its 3.4 s horizon) are scored against the goal image,
  the view on the line ``d`` metres further along it (facing the point ``goal_lookahead_m`` beyond, as
  the reference follower that records goal images faces its pursuit point), with ``similarity.goal_score``.
  Per goal distance d: ``within_one`` (the best-scored arc is within one arc of the arc whose end is
  nearest the goal), ``regret_m`` (the chosen end's distance to the goal minus the nearest end's) and the
  same for a uniformly random choice (``chance_*``).
* **Heading sweep.** At points every ``sweep_spacing_m`` along the line, the views at ``sweep_headings``
  headings spanning +-``sweep_span_deg`` around the direction to the goal, the line's point
  ``sweep_goal_m`` ahead seen facing that direction; the best-scored heading's error: ``mean_error_deg``
  and ``within_15deg``.
* **Shuffled-patch control.** The same arc choice with the goal's patch tokens in a seeded random order:
  the spatial layout is what carries the signal, so this must score worse than the encoder.

``bench_goal_signal`` runs it for a list of encoders and goal objectives and returns one JSON-able dict
(``feelwm bench goal-signal``). Encoders fitted or trained on views (``patch_pca*``, ``patch_conv``) are
fitted on other terrain seeds than the one they are judged on (``training_views``).

Shapes: P poses, A arcs, D goal distances, N patch tokens, E token dim, G groups.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import encoders, similarity
from feelwm_jax import plan as plan_mod
from feelwm_jax.bench.timing import machine
from feelwm_jax.encoders import conv, patch, preprocess
from feelwm_jax.eval import say
from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.routes import as_route
from feelwm_jax.sim.terrain import load_world_spec
from feelwm_jax.sim.views import ViewRenderer


@dataclass(frozen=True)
class GoalSignalConfig:
    point_spacing_m: float = 1.0  # reference points for the arc choice
    perturbations: int = 2  # perturbed poses per reference point
    pose_noise_xy: float = 0.3  # m, uniform in x and y
    pose_noise_yaw: float = 0.25  # rad
    goal_distances_m: tuple[float, ...] = (3.0, 6.0, 9.0)
    # A goal image faces the point this far ahead on the line, as the reference follower that records the
    # goal images heads for its pure-pursuit point (``eval.goals``; LoopConfig.lookahead).
    goal_lookahead_m: float = 1.2
    arcs: int = 13
    arc_seconds: float = 3.4  # the planner's horizon (PlannerConfig.step_durations_s sums to 3.4 s)
    arc_speed: float = 0.5  # m/s: the planner's prior forward rate
    yaw_rate_max: float = 1.0  # rad/s: the planner's yaw-rate limit
    sweep_spacing_m: float = 2.0
    sweep_goal_m: float = 3.0
    sweep_headings: int = 13
    sweep_span_deg: float = 90.0  # headings from -span to +span around the goal direction
    # Approach choice: arcs at every (speed, yaw rate) of this grid from the same poses, goal this far
    # ahead (the loop's goal spacing): does the similarity also say how far to drive, not only where?
    approach_goal_m: float = 5.0
    approach_speeds: tuple[float, ...] = (0.0, 1 / 3, 2 / 3, 1.0)
    approach_yaw_rates: tuple[float, ...] = (-0.25, 0.0, 0.25)
    seed: int = 0

    @classmethod
    def from_planner(cls, pcfg: plan_mod.PlannerConfig, **kw) -> GoalSignalConfig:
        return cls(arc_seconds=float(sum(pcfg.step_durations_s)), arc_speed=float(pcfg.prior_mean[0]),
                   yaw_rate_max=float(pcfg.rate_high[2]), **kw)

    @property
    def yaw_rates(self) -> np.ndarray:
        return np.linspace(-self.yaw_rate_max, self.yaw_rate_max, self.arcs)

    def approach_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(speeds [A], yaw rates [A]) of the approach candidates, speed-major."""
        v, w = np.meshgrid(np.asarray(self.approach_speeds), np.asarray(self.approach_yaw_rates), indexing="ij")
        return v.ravel(), w.ravel()


# ------------------------------------------------------------------------------------------ geometry


def _line(points) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, np.float64)
    return pts, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def line_pose(points, s, lookahead: float = 1.2) -> np.ndarray:
    """(x, y, heading) at arc lengths s along a polyline, heading toward the point ``lookahead`` further
    along (the pure-pursuit heading: smooth through the vertices; at the line's end, along its last
    stretch). s [...] -> [..., 3]."""
    pts, cum = _line(points)
    s = np.clip(np.asarray(s, np.float64), 0.0, cum[-1])
    at = lambda q: np.stack([np.interp(q, cum, pts[:, 0]), np.interp(q, cum, pts[:, 1])], -1)
    b = at(np.minimum(s + lookahead, cum[-1]))
    a = at(np.minimum(s, cum[-1] - lookahead))
    return np.concatenate([at(s), np.arctan2(b[..., 1] - a[..., 1], b[..., 0] - a[..., 0])[..., None]], -1)


def arc_ends(poses, speed, yaw_rates, seconds: float) -> np.ndarray:
    """End poses [P, A, 3] of constant-twist arcs (speed, yaw rate) driven for ``seconds`` from poses [P, 3];
    ``speed``: one value or one per arc [A]."""
    poses = np.asarray(poses, np.float64)
    w = np.asarray(yaw_rates, np.float64)[None]
    v = np.asarray(speed, np.float64)[None] if np.ndim(speed) else float(speed)
    x, y, h = poses[:, :1], poses[:, 1:2], poses[:, 2:3]
    dpsi = w * seconds
    # chord of the arc: length v T sinc(dpsi / 2), at half the heading change
    chord = v * seconds * np.sinc(dpsi / (2 * np.pi))
    ang = h + dpsi / 2
    return np.stack(np.broadcast_arrays(x + chord * np.cos(ang), y + chord * np.sin(ang), h + dpsi), -1)


@dataclass
class RouteViews:
    """Everything rendered for one route (views as ``preprocess.rgbd`` inputs: rgb uint8 + depth m)."""

    route: str
    poses: np.ndarray  # [P, 3] perturbed start poses
    s: np.ndarray  # [P] their reference arc length
    ends: np.ndarray  # [P, A, 3] arc end poses
    goals: np.ndarray  # [P, D, 3] goal poses (NaN where the line ends before s + d)
    end_rgb: np.ndarray  # [P, A, H, W, 3]
    end_depth: np.ndarray  # [P, A, H, W]
    goal_rgb: np.ndarray  # [P, D, H, W, 3] (zeros where there is no goal)
    goal_depth: np.ndarray
    sweep_points: np.ndarray  # [S, 3] points on the line (heading: direction to the sweep goal)
    sweep_offsets_deg: np.ndarray  # [K]
    sweep_rgb: np.ndarray  # [S, K, H, W, 3]
    sweep_depth: np.ndarray
    sweep_goal_rgb: np.ndarray  # [S, H, W, 3]
    sweep_goal_depth: np.ndarray
    approach_ends: np.ndarray  # [P, A2, 3] ends of the (speed, yaw rate) grid's arcs
    approach_goals: np.ndarray  # [P, 3] goal poses approach_goal_m ahead (NaN past the line's end)
    approach_rgb: np.ndarray  # [P, A2, H, W, 3]
    approach_depth: np.ndarray
    approach_goal_rgb: np.ndarray  # [P, H, W, 3] (zeros where there is no goal)
    approach_goal_depth: np.ndarray


def route_poses(reference, cfg: GoalSignalConfig, rng) -> tuple[np.ndarray, np.ndarray]:
    """``perturbations`` perturbed poses [P, 3] per point every ``point_spacing_m`` on a reference line
    (up to the last point whose nearest goal fits on the line) and their arc lengths [P]."""
    _, cum = _line(reference)
    s = np.arange(0.0, cum[-1] - min(cfg.goal_distances_m) + 1e-9, cfg.point_spacing_m)
    s = np.repeat(s, cfg.perturbations)
    base = line_pose(reference, s, cfg.goal_lookahead_m)
    noise = np.stack([rng.uniform(-cfg.pose_noise_xy, cfg.pose_noise_xy, len(s)),
                      rng.uniform(-cfg.pose_noise_xy, cfg.pose_noise_xy, len(s)),
                      rng.uniform(-cfg.pose_noise_yaw, cfg.pose_noise_yaw, len(s))], -1)
    return base + noise, s


def render_route_views(renderer, route, cfg: GoalSignalConfig) -> RouteViews:
    """Render every view the measurements of one route need (``renderer``: a ``ViewRenderer``)."""
    rng = np.random.default_rng([cfg.seed, sum(map(ord, route.name))])
    ref = route.reference
    _, cum = _line(ref)
    poses, s = route_poses(ref, cfg, rng)
    ends = arc_ends(poses, cfg.arc_speed, cfg.yaw_rates, cfg.arc_seconds)
    d = np.asarray(cfg.goal_distances_m)
    goals = line_pose(ref, s[:, None] + d[None], cfg.goal_lookahead_m)
    goals[(s[:, None] + d[None]) > cum[-1] + 1e-9] = np.nan
    # Sweep: the goal view faces the direction from the sweep point to it (so that "the direction of the
    # goal" is also the direction its image shows; at a bend the line's own heading would differ).
    sweep_s = np.arange(0.0, cum[-1] - cfg.sweep_goal_m + 1e-9, cfg.sweep_spacing_m)
    sweep_at = line_pose(ref, sweep_s)
    sweep_goal = line_pose(ref, sweep_s + cfg.sweep_goal_m)
    toward = np.arctan2(sweep_goal[:, 1] - sweep_at[:, 1], sweep_goal[:, 0] - sweep_at[:, 0])
    sweep_goal[:, 2] = toward
    sweep_points = np.concatenate([sweep_at[:, :2], toward[:, None]], -1)
    offsets = np.linspace(-cfg.sweep_span_deg, cfg.sweep_span_deg, cfg.sweep_headings)
    sweep = np.concatenate([np.repeat(sweep_points[:, None, :2], len(offsets), 1),
                            (toward[:, None] + np.radians(offsets)[None])[..., None]], -1)
    speeds, rates = cfg.approach_grid()
    a_ends = arc_ends(poses, speeds, rates, cfg.arc_seconds)
    a_goals = line_pose(ref, s + cfg.approach_goal_m, cfg.goal_lookahead_m)
    a_goals[s + cfg.approach_goal_m > cum[-1] + 1e-9] = np.nan
    valid_goals = np.nan_to_num(goals, nan=0.0)
    parts = [ends.reshape(-1, 3), valid_goals.reshape(-1, 3), sweep.reshape(-1, 3), sweep_goal,
             a_ends.reshape(-1, 3), np.nan_to_num(a_goals, nan=0.0)]
    rgb, depth = renderer.render_many(np.concatenate(parts))
    split = lambda a: np.split(a, np.cumsum([len(p) for p in parts[:-1]]))
    (er, gr, sr, sgr, ar, agr), (ed, gd, sd, sgd, ad, agd) = split(rgb), split(depth)
    frame = rgb.shape[1:]
    missing = np.isnan(goals[..., 0])
    gr = gr.reshape(*goals.shape[:2], *frame)
    gr[missing] = 0
    agr[np.isnan(a_goals[:, 0])] = 0
    return RouteViews(route.name, poses, s, ends, goals, er.reshape(*ends.shape[:2], *frame),
                      ed.reshape(*ends.shape[:2], *frame[:2]), gr, gd.reshape(*goals.shape[:2], *frame[:2]),
                      sweep_points, offsets, sr.reshape(*sweep.shape[:2], *frame),
                      sd.reshape(*sweep.shape[:2], *frame[:2]),
                      sgr, sgd, a_ends, a_goals, ar.reshape(*a_ends.shape[:2], *frame),
                      ad.reshape(*a_ends.shape[:2], *frame[:2]), agr, agd)


# ------------------------------------------------------------------------------------------ scoring


_JIT: dict[int, object] = {}


def patch_rows(num_tokens: int, row_set: str) -> np.ndarray:
    """Token indices of a square patch grid's rows: ``"all"``, or a comma list of rows (top row 0), e.g.
    ``"2,3"``: scoring only part of the view shows which part carries (or misleads) the goal signal."""
    grid = int(round(np.sqrt(num_tokens)))
    if grid * grid != num_tokens:
        raise ValueError(f"{num_tokens} tokens are not a square patch grid")
    if row_set == "all":
        return np.arange(num_tokens)
    rows = [int(r) for r in row_set.split(",")]
    if not rows or min(rows) < 0 or max(rows) >= grid:
        raise ValueError(f"rows {row_set!r}: the grid has rows 0..{grid - 1}")
    return np.concatenate([np.arange(r * grid, (r + 1) * grid) for r in rows])


def encode_views(encoder, rgb, depth, batch: int = 256) -> np.ndarray:
    """Tokens [..., N, E] of views [..., H, W, 3] + depth [..., H, W]: RGB-D for the patch encoders, RGB
    (ImageNet-normalised at the encoder's size) for DINOv2."""
    lead = rgb.shape[:-3]
    rgb = rgb.reshape(-1, *rgb.shape[-3:])
    depth = depth.reshape(-1, *depth.shape[-2:])
    fn = _JIT.setdefault(id(encoder.encode), jax.jit(encoder.encode))
    out = []
    for i in range(0, len(rgb), batch):
        if encoder.spec.channels == "rgbd":
            x = preprocess.rgbd(jnp.asarray(rgb[i:i + batch]), jnp.asarray(depth[i:i + batch]))
        else:
            x = jnp.asarray(preprocess.imagenet(rgb[i:i + batch], encoder.spec.input_size))
        out.append(np.asarray(fn(encoder.params, x)))
    tokens = np.concatenate(out)
    return tokens.reshape(*lead, *tokens.shape[1:])


@functools.cache
def _scorer(objective: str):
    """Jitted ``similarity.goal_score`` over a leading axis of (candidates [..., A, N, E], goal [..., N, E]) pairs,
    one per objective (built once, shared by every measurement)."""
    return jax.jit(jax.vmap(lambda t, g: similarity.goal_score(t, g, objective)))


def _best(sims: np.ndarray, seed: int = 0) -> np.ndarray:
    """Row-wise argmax, ties broken uniformly at random (seeded): a view set that cannot tell its
    candidates apart scores at chance, not at whichever index comes first."""
    rng = np.random.default_rng(seed)
    return np.asarray([rng.choice(np.flatnonzero(row >= row.max() - 1e-6 * max(1.0, abs(row.max()))))
                       for row in sims])


def arc_choice(views: RouteViews, end_tokens, goal_tokens, distances, objective: str = "cosine",
               shuffle=None) -> dict:
    """Arc-choice metrics per goal distance ``"3m"``, ... end_tokens [P, A, N, E], goal_tokens [P, D, N, E];
    with ``shuffle`` (a permutation of N) the goal's patches are reordered (the control)."""
    score = _scorer(objective)
    out = {}
    for j, d in enumerate(distances):
        ok = np.flatnonzero(~np.isnan(views.goals[:, j, 0]))
        if not ok.size:
            continue
        goal = goal_tokens[ok, j] if shuffle is None else goal_tokens[ok, j][:, shuffle]
        sims = np.asarray(score(jnp.asarray(end_tokens[ok]), jnp.asarray(goal)))  # [P', A]
        dist = np.linalg.norm(views.ends[ok, :, :2] - views.goals[ok, j, None, :2], axis=-1)
        best, near = _best(sims), np.argmin(dist, 1)
        rows = np.arange(len(ok))
        arcs = np.arange(dist.shape[1])[None]
        out[f"{d:g}m"] = {
            "n": int(len(ok)),
            "within_one": float(np.mean(np.abs(best - near) <= 1)),
            "regret_m": float(np.mean(dist[rows, best] - dist[rows, near])),
            "chance_within_one": float(np.mean(np.abs(arcs - near[:, None]) <= 1)),
            "chance_regret_m": float(np.mean(dist - dist[rows, near][:, None])),
        }
    return out


def approach_choice(views: RouteViews, end_tokens, goal_tokens, cfg: GoalSignalConfig,
                    objective: str = "cosine") -> dict:
    """Approach metrics: end_tokens [P, A2, N, E] of the (speed, yaw rate) grid, goal_tokens [P, N, E].
    ``regret_m`` as in the arc choice; ``speed_error`` the |speed| difference (m/s) between the best-scored
    arc and the arc that ends nearest the goal; each with its uniformly random ``chance_*``."""
    ok = np.flatnonzero(~np.isnan(views.approach_goals[:, 0]))
    if not ok.size:
        return {}
    score = _scorer(objective)
    sims = np.asarray(score(jnp.asarray(end_tokens[ok]), jnp.asarray(goal_tokens[ok])))  # [P', A2]
    dist = np.linalg.norm(views.approach_ends[ok, :, :2] - views.approach_goals[ok, None, :2], axis=-1)
    speeds = cfg.approach_grid()[0]
    best, near = _best(sims), np.argmin(dist, 1)
    rows = np.arange(len(ok))
    return {"n": int(len(ok)), "goal_m": cfg.approach_goal_m,
            "regret_m": float(np.mean(dist[rows, best] - dist[rows, near])),
            "chance_regret_m": float(np.mean(dist - dist[rows, near][:, None])),
            "speed_error": float(np.mean(np.abs(speeds[best] - speeds[near]))),
            "chance_speed_error": float(np.mean(np.abs(speeds[None] - speeds[near][:, None])))}


def heading_sweep(views: RouteViews, sweep_tokens, goal_tokens, objective: str = "cosine") -> dict:
    """Best-scored heading per sweep point: sweep_tokens [S, K, N, E], goal_tokens [S, N, E]."""
    sims = np.asarray(_scorer(objective)(jnp.asarray(sweep_tokens), jnp.asarray(goal_tokens)))
    offsets = views.sweep_offsets_deg
    errors = np.abs(offsets[_best(sims)])
    return {"n": int(len(errors)), "mean_error_deg": float(errors.mean()),
            "within_15deg": float(np.mean(errors <= 15.0 + 1e-9)),
            "chance_within_15deg": float(np.mean(np.abs(offsets) <= 15.0 + 1e-9)),
            "chance_mean_error_deg": float(np.mean(np.abs(offsets)))}


def evaluate_encoder(encoder, views: list[RouteViews], cfg: GoalSignalConfig, objective: str = "cosine",
                     control: bool = True) -> dict:
    """Arc choice and heading sweep of one encoder on every route's views (plus the shuffled-patch
    control of the arc choice)."""
    out = {}
    for v in views:
        end = encode_views(encoder, v.end_rgb, v.end_depth)
        goal = encode_views(encoder, v.goal_rgb, v.goal_depth)
        row = {"arc_choice": arc_choice(v, end, goal, cfg.goal_distances_m, objective),
               "heading_sweep": heading_sweep(v, encode_views(encoder, v.sweep_rgb, v.sweep_depth),
                                              encode_views(encoder, v.sweep_goal_rgb, v.sweep_goal_depth), objective),
               "approach_choice": approach_choice(v, encode_views(encoder, v.approach_rgb, v.approach_depth),
                                                  encode_views(encoder, v.approach_goal_rgb, v.approach_goal_depth),
                                                  cfg, objective)}
        if control:
            perm = np.random.default_rng(cfg.seed).permutation(end.shape[-2])
            row["shuffled_patch_control"] = arc_choice(v, end, goal, cfg.goal_distances_m, objective, shuffle=perm)
        out[v.route] = row
    return out


# ------------------------------------------------------------------------------ training / fitting views


def training_views(seeds, repeats: int, routes, env_cfg=None, batch: int = 128, log=say) -> list[RouteViews]:
    """Views for fitting encoders: on each terrain seed (never the evaluation's), ``repeats`` passes over
    every route with their own pose draws, wider pose noise, arc speeds cycling 0.5 / 1.0 / 0.7 m/s and
    approach goals cycling 5 / 3 / 4 m ahead."""

    out, t0 = [], time.perf_counter()
    for seed in seeds:
        env = RoughTerrainEnv(dataclasses.replace(env_cfg or EnvConfig(), terrain_seed=int(seed)), num_worlds=batch)
        renderer = ViewRenderer(env, batch)
        for k in range(repeats):
            cfg = GoalSignalConfig(seed=1000 * int(seed) + k, arc_speed=(0.5, 1.0, 0.7)[k % 3], pose_noise_xy=0.5,
                                   pose_noise_yaw=0.4, approach_goal_m=(5.0, 3.0, 4.0)[k % 3])
            out += [render_route_views(renderer, as_route(r), cfg) for r in routes]
            log(f"[goal-signal] training views: terrain seed {seed}, pass {k + 1}/{repeats} "
                f"({time.perf_counter() - t0:.0f} s)")
    return out


@dataclass
class RankingGroups:
    """Goal views with their candidate end views and distances, from ``RouteViews`` (host arrays)."""

    cand_rgb: np.ndarray  # [G, A, H, W, 3] uint8
    cand_depth: np.ndarray  # [G, A, H, W] float16 metres
    goal_rgb: np.ndarray  # [G, H, W, 3]
    goal_depth: np.ndarray  # [G, H, W]
    distances: np.ndarray  # [G, A] metres from each candidate's end to the goal

    @classmethod
    def from_views(cls, views: list[RouteViews], candidates: str = "arcs") -> RankingGroups:
        """One group per (pose, goal): the fixed-speed ``"arcs"`` and their goals at every distance, or the
        ``"approach"`` grid of speeds and yaw rates and its goal."""
        if candidates not in ("arcs", "approach"):
            raise ValueError(f"candidates must be 'arcs' or 'approach', got {candidates!r}")
        parts = {k: [] for k in ("cr", "cd", "gr", "gd", "d")}

        def add(ok, cand_rgb, cand_depth, goal_rgb, goal_depth, ends, goal):
            parts["cr"].append(cand_rgb[ok])
            parts["cd"].append(cand_depth[ok].astype(np.float16))
            parts["gr"].append(goal_rgb[ok])
            parts["gd"].append(goal_depth[ok].astype(np.float16))
            parts["d"].append(np.linalg.norm(ends[ok, :, :2] - goal[ok, None, :2], axis=-1))

        for v in views:
            if candidates == "approach":
                add(~np.isnan(v.approach_goals[:, 0]), v.approach_rgb, v.approach_depth, v.approach_goal_rgb,
                    v.approach_goal_depth, v.approach_ends, v.approach_goals)
                continue
            for j in range(v.goals.shape[1]):
                add(~np.isnan(v.goals[:, j, 0]), v.end_rgb, v.end_depth, v.goal_rgb[:, j], v.goal_depth[:, j],
                    v.ends, v.goals[:, j])
        cat = {k: np.concatenate(p) for k, p in parts.items()}
        return cls(cat["cr"], cat["cd"], cat["gr"], cat["gd"], cat["d"].astype(np.float32))

    def __len__(self) -> int:
        return len(self.distances)

    def sampler(self, batch: int, seed: int = 0):
        """``sample(step) -> (candidates [b, A, H, W, 4], goals [b, H, W, 4], distances [b, A])``, seeded."""
        def rgbd(rgb, depth):
            return np.concatenate([rgb.astype(np.float32) / 255.0, depth.astype(np.float32)[..., None]], -1)

        def sample(step: int):
            idx = np.random.default_rng([seed, step]).integers(0, len(self), batch)
            return (rgbd(self.cand_rgb[idx], self.cand_depth[idx]), rgbd(self.goal_rgb[idx], self.goal_depth[idx]),
                    self.distances[idx])

        return sample


# ------------------------------------------------------------------------------------------- benchmark

TARGETS = {"within_one": 0.90, "regret_m": 0.15, "within_15deg": 0.80}  # the goal-signal targets


def meets_targets(routes: dict, distance: str = "3m") -> bool:
    """Arc choice at ``distance`` and heading sweep within the targets on every route."""
    return all(r["arc_choice"][distance]["within_one"] >= TARGETS["within_one"]
               and r["arc_choice"][distance]["regret_m"] <= TARGETS["regret_m"]
               and r["heading_sweep"]["within_15deg"] >= TARGETS["within_15deg"] for r in routes.values())


def encoder_rate(encoder, frames: int = 256, reps: int = 5) -> float:
    """Frames/s of a jitted encode on a batch of ``frames`` (compile apart; best of ``reps``)."""
    s = encoder.spec.input_size
    x = jnp.zeros((frames, s[0], s[1], 4 if encoder.spec.channels == "rgbd" else 3), jnp.float32)
    fn = jax.jit(encoder.encode)
    jax.block_until_ready(fn(encoder.params, x))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(encoder.params, x))
        best = min(best, time.perf_counter() - t0)
    return frames / best


def _summary(row: dict) -> str:
    parts = []
    for route, r in row["routes"].items():
        a, h, ap = r["arc_choice"].get("3m", {}), r["heading_sweep"], r.get("approach_choice", {})
        parts.append(f"{route} {a.get('within_one', float('nan')):.2f}/{a.get('regret_m', float('nan')):.2f}m "
                     f"sweep {h['within_15deg']:.2f} approach {ap.get('regret_m', float('nan')):.2f}m "
                     f"(chance {ap.get('chance_regret_m', float('nan')):.2f})")
    for route, r in row.get("basin", {}).items():
        parts.append(f"{route} basin " + " ".join(
            f"{k} {b['heading']['within_15deg']:.2f}/{b['arc_choice']['within_one']:.2f}" for k, b in r.items()))
    return f"{row['encoder']} {row['grid']}x{row['grid']}x{row['dim']} {row['objective']}: " + ", ".join(parts)


def _fitted_pca(kind: str, grid: int, dim: int, views: list[RouteViews], tmpdir) -> object:
    rgb = np.concatenate([v.end_rgb.reshape(-1, *v.end_rgb.shape[-3:]) for v in views])
    depth = np.concatenate([v.end_depth.reshape(-1, *v.end_depth.shape[-2:]) for v in views])
    cfg = patch.PatchConfig(kind=kind, image_size=rgb.shape[1], grid=grid, dim=dim)
    path = f"{tmpdir}/{kind}_{grid}.safetensors"
    patch.save(path, patch.fit_pca(np.asarray(preprocess.rgbd(jnp.asarray(rgb), jnp.asarray(depth))), cfg), cfg)
    return encoders.load(f"patch_{kind}", path)


def bench_goal_signal(encoder_names=("patch_conv", "patch_dct", "patch_pool", "patch_randproj", "patch_pca",
                                     "patch_pca_white"), grids=(4, 8), dim: int = 64,
                      objectives=(plan_mod.PlannerConfig.goal_objective,),
                      routes=("park", "forest", "hill"), cfg: GoalSignalConfig | None = None, eval_seed: int = 0,
                      fit_seeds=(1, 2), fit_repeats: int = 1, conv_weights=None, dinov2_weights=None,
                      env_cfg=None, basin=None, log=say) -> dict:
    """Arc choice, heading sweep and shuffled-patch control of every (encoder, grid, objective) on the
    routes of terrain seed ``eval_seed`` (module docstring); fitted PCAs are fitted on views of
    ``fit_seeds``. ``patch_conv`` is judged at its file's grid (default: the shipped encoder). With
    ``basin`` (a ``goal_basin.BasinBench``: it builds on this module) also the off-line basin of every row."""
    import tempfile

    cfg = cfg or GoalSignalConfig.from_planner(plan_mod.PlannerConfig())
    env_cfg = dataclasses.replace(env_cfg or EnvConfig(), terrain_seed=eval_seed)
    t0 = time.perf_counter()
    renderer = ViewRenderer(RoughTerrainEnv(env_cfg, num_worlds=128), 128)
    views = [render_route_views(renderer, as_route(r), cfg) for r in routes]
    if basin:
        basin.render(renderer, routes, cfg)
    render_s = time.perf_counter() - t0
    log(f"[goal-signal] rendered {sum(v.end_rgb[..., 0, 0, 0].size + v.sweep_rgb[..., 0, 0, 0].size for v in views)} "
        f"views{' and the basin views' if basin else ''} on terrain seed {eval_seed} in {render_s:.0f} s")
    fit_views = None
    if any(n in ("patch_pca", "patch_pca_white") for n in encoder_names):
        fit_views = training_views(fit_seeds, fit_repeats, routes, env_cfg, log=log)
    rows, skipped = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name in encoder_names:
            for grid in grids:
                try:
                    if name == encoders.CONV:
                        enc = encoders.load(name, conv_weights)
                        if enc.spec.grid[0] != grid:
                            continue
                    elif name in ("patch_pca", "patch_pca_white"):
                        enc = _fitted_pca(name.removeprefix("patch_"), grid, dim, fit_views, tmp)
                    else:
                        enc = encoders.load(name, grid=grid, dim=dim)
                except (FileNotFoundError, ValueError) as err:
                    skipped.append({"encoder": name, "grid": grid, "why": str(err)})
                    continue
                rate = encoder_rate(enc)
                for objective in objectives:
                    t1 = time.perf_counter()
                    result = evaluate_encoder(enc, views, cfg, objective)
                    row = {"encoder": name, "grid": grid, "dim": enc.spec.token_dim, "objective": objective,
                           "weights": enc.spec.weights, "frames_per_s": round(rate, 1), "routes": result,
                           "meets_targets": meets_targets(result)}
                    if basin:
                        row.update(basin.evaluate(enc, objective))
                    row["eval_s"] = round(time.perf_counter() - t1, 1)
                    rows.append(row)
                    log(f"[goal-signal] {_summary(row)}")
    if dinov2_weights:
        enc = encoders.load("dinov2", dinov2_weights)
        big = dataclasses.replace(env_cfg, camera_size=enc.spec.input_size)
        r224 = ViewRenderer(RoughTerrainEnv(big, num_worlds=32), 32)
        log("[goal-signal] DINOv2: rendering the views at 224 px (slow on CPU)")
        dviews = [render_route_views(r224, as_route(r), cfg) for r in routes]
        for objective in objectives:
            result = evaluate_encoder(enc, dviews, cfg, objective)
            rows.append({"encoder": "dinov2", "grid": enc.spec.grid[0], "dim": enc.spec.token_dim,
                         "objective": objective, "weights": str(dinov2_weights), "routes": result,
                         "meets_targets": meets_targets(result)})
            log(f"[goal-signal] {_summary(rows[-1])}")
    return {"benchmark": "goal_signal", "machine": machine(), "config": dataclasses.asdict(cfg),
            "eval_terrain_seed": eval_seed, "fit_terrain_seeds": list(fit_seeds), "targets": TARGETS,
            "camera": {"size": list(env_cfg.camera_size), "mount": env_cfg.camera_mount},
            "poses": {v.route: int(len(v.poses)) for v in views},
            "render_s": round(render_s, 1), "rows": rows, "skipped": skipped,
            "basin": dataclasses.asdict(basin.cfg) if basin else None,
            "meeting_targets": [f"{r['encoder']} {r['grid']}x{r['grid']} {r['objective']}" for r in rows
                                if r["meets_targets"]]}


def train_conv_encoder(out, seeds=(1, 2, 3), repeats: int = 3, routes=("park", "forest", "hill"), conv_cfg=None,
                       fit_cfg=None, env_cfg=None, approach: bool = False, basin_groups=None, log=say) -> dict:
    """Render ranking groups on ``seeds``, train ``patch_conv`` on them and save it to ``out`` with how it
    was made (seeds, world spec hash, steps, final loss) in the file's metadata; returns that summary.
    Steps cycle through the arc groups and, with ``approach``, approach groups (speed x yaw-rate arcs) and,
    with ``basin_groups`` (``RankingGroups``, e.g. ``goal_basin.ranking_groups``), the arcs from poses beside
    the line (the shipped encoder: neither)."""
    import hashlib
    import json

    conv_cfg, fit_cfg = conv_cfg or conv.ConvConfig(), fit_cfg or conv.FitConfig()
    env_cfg = env_cfg or EnvConfig()
    if env_cfg.camera_size != (conv_cfg.image_size, conv_cfg.image_size):
        raise ValueError(f"the camera renders {env_cfg.camera_size}, the encoder takes {conv_cfg.image_size} px")
    t0 = time.perf_counter()
    views = training_views(seeds, repeats, routes, env_cfg, log=log)
    arcs = RankingGroups.from_views(views, "arcs")
    groups = RankingGroups.from_views(views, "approach") if approach else None
    del views
    render_s = time.perf_counter() - t0
    extra = f" and {len(groups)} approach groups of {groups.distances.shape[1]}" if approach else ""
    extra += f" and {len(basin_groups)} off-line (basin) groups" if basin_groups is not None else ""
    log(f"[fit-encoder] {len(arcs)} arc groups of {arcs.distances.shape[1]} candidates{extra} from terrain seeds "
        f"{list(seeds)} in {render_s:.0f} s; training {fit_cfg.steps} steps")
    # Steps cycle: where to turn (arcs), how far to drive (approach), how to get back to the line (basin).
    samplers = [g.sampler(fit_cfg.batch, fit_cfg.seed + k)
                for k, g in enumerate([arcs, groups, basin_groups]) if g is not None]
    sample = lambda i: samplers[i % len(samplers)](i // len(samplers))
    params, losses = conv.fit(sample, conv_cfg, fit_cfg, log=log)
    spec, _ = load_world_spec(env_cfg.world)
    meta = {"terrain_seeds": [int(s) for s in seeds], "repeats": repeats, "routes": list(routes),
            "world": env_cfg.world,
            "world_spec_sha256": hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest(),
            "camera_mount": env_cfg.camera_mount, "groups": len(arcs),
            "approach_groups": len(groups) if approach else 0,
            "basin_groups": 0 if basin_groups is None else len(basin_groups),
            "fit": dataclasses.asdict(fit_cfg),
            "final_loss": float(np.mean(losses[-fit_cfg.log_every:])), "render_s": round(render_s, 1),
            "train_s": round(time.perf_counter() - t0 - render_s, 1)}
    conv.save(out, params, conv_cfg, meta)
    log(f"[fit-encoder] wrote {out}")
    return {"out": str(out), **meta}
