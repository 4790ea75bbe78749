"""Counterfactual endpoint views (ours, simulation only): what the camera would have seen had the robot driven
another action sequence from a recorded moment.

Recorded driving holds one future per moment; the planner asks the model about 64 candidate futures from every
state it meets. Where the data never turned away from its line, the model's views of large turns are guesses
(README: "Hill's timeouts"). In simulation the truth of any candidate's endpoint view is one render away: the
view at its kinematic endpoint, exactly what the true-view oracle and the fidelity benchmark's ranking score.

``build_counterfactual_views`` draws present frames of a dataset's training split (with the context and
schedule of the planner's rollouts), candidates as the planner's first CEM iteration draws them
(``train.planner_prior_actions``; candidate 0 is the recorded future), renders each endpoint in the dataset's
world (``sim.views``) and encodes it with the dataset's own encoder. ``CounterfactualSource`` wraps the
training source and adds a ``Views`` batch to every training batch; the train step fits the model's
autoregressive endpoint under those actions to the rendered view (``TrainConfig.counterfactual_weight``).

A render at a recorded pose differs from the recorded frame (the body rests on the terrain instead of
pitching with the drive; depth is not quantised to millimetres): ``render_check`` in the summary measures that
gap in the planner's goal distance against the gap between frames 1 s apart, so a wrong world shows.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.batch import Views
from feelwm_jax.config import PLANNER_STEP_DURATIONS_S, ModelConfig
from feelwm_jax.data.dataset import DatasetError, load_manifest

FORMAT = "feelwm-counterfactual-views-1"


def _env_for(manifest: dict, worlds: int):
    from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv

    robot = manifest.get("robot", "husky")
    return RoughTerrainEnv(EnvConfig(robot=robot), num_worlds=worlds)


def _schedule_source(ds, model_cfg: ModelConfig, schedule, seed: int):
    from feelwm_jax.data.sampler import DatasetSource

    src = DatasetSource(ds, model_cfg, batch_size=1, seed=seed, dts=(), schedules=(tuple(schedule),), prefetch=0)
    return src


def build_counterfactual_views(ds, out, model_cfg: ModelConfig, *, anchors: int, candidates: int, seed: int = 0,
                               schedule=PLANNER_STEP_DURATIONS_S, batch: int = 256, log=print) -> dict:
    """Write ``out`` (a folder: ``views.npz`` + ``summary.json``) with ``anchors`` present frames of ``ds``'s
    training split whose recorded future spans the schedule, ``candidates`` action sequences each (the recorded
    one, then planner-prior draws) and their rendered endpoint tokens."""
    from feelwm_jax.sim import control as ctl
    from feelwm_jax.train import planner_prior_actions

    if anchors < 1 or candidates < 1:
        raise ValueError(f"need anchors >= 1 and candidates >= 1, got {anchors}, {candidates}")
    ds, out = Path(ds), Path(out)
    manifest = load_manifest(ds)
    t0 = time.perf_counter()
    src = _schedule_source(ds, model_cfg, schedule, seed)
    pool, ends = src.present_frames("train", 0)
    full = pool + src.offsets[0, -1] < ends  # the recorded future spans the whole horizon (candidate 0)
    pool, ends = pool[full], ends[full]
    if not pool.size:
        raise DatasetError(f"{ds}: no training frame has the context and a whole future for the schedule {schedule}")
    rng = np.random.default_rng([seed, 7])
    pick = rng.choice(pool.size, size=anchors, replace=pool.size < anchors)
    present, end = pool[pick], ends[pick]
    t = model_cfg.context_frames
    recorded = src.assemble(np.zeros(anchors, np.int64), present, end)
    past = np.repeat(recorded.actions[:, None], candidates, 1).reshape(anchors * candidates, -1, 4)
    actions = np.array(planner_prior_actions(jax.random.key(seed), jnp.asarray(past), t))[:, t - 1:]
    actions = actions.reshape(anchors, candidates, -1, 4)
    # Candidate 0 is the recorded future, rendered like the others: so a rendered target is not a sign that the
    # actions were not the driver's (the model could tell those apart from the context's motion).
    actions[:, 0] = recorded.actions[:, t - 1:]
    poses = np.asarray(src.arrays["poses"][present], np.float32)  # [M, 3] the present frame's (x, y, yaw)
    ends_xy = np.asarray(ctl.compose_pose_changes(jnp.repeat(jnp.asarray(poses)[:, None], candidates, 1),
                                                  jnp.asarray(actions)))  # [M, K, 3]

    tokens_at = endpoint_renderer(ds, manifest, batch, log=lambda m: log(f"{m} ({time.perf_counter() - t0:.0f} s)"))
    end_tokens = tokens_at(ends_xy.reshape(-1, 3)).reshape(anchors, candidates, *src.arrays["tokens"].shape[1:])
    check = render_check(src, present, end, poses, tokens_at)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "views.tmp.npz"
    np.savez(tmp, present=present, end=end, actions=actions.astype(np.float32),
             end_tokens=end_tokens.astype(np.float16))
    tmp.replace(out / "views.npz")
    summary = {"format": FORMAT, "dataset": str(ds), "dataset_created": manifest.get("created"),
               "anchors": anchors, "candidates": candidates, "seed": seed, "schedule": list(schedule),
               "context_frames": t, "render_check": check, "wall_s": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def endpoint_renderer(ds, manifest: dict, batch: int = 256, log=None):
    """``tokens_at(poses [P, 3]) -> tokens [P, N, E]`` (float32): the view at each (x, y, yaw) of the dataset's
    world, rendered in batches of ``batch`` and encoded with the dataset's own encoder."""
    from feelwm_jax.encoders import preprocess
    from feelwm_jax.eval.models import encoder_from_manifest
    from feelwm_jax.sim.views import ViewRenderer

    encoder = encoder_from_manifest(Path(ds), manifest)
    renderer = ViewRenderer(_env_for(manifest, batch), batch)
    encode = jax.jit(lambda rgb, depth: encoder.encode(encoder.params, preprocess.rgbd(rgb, depth)))

    def tokens_at(poses):
        poses = np.asarray(poses, np.float32).reshape(-1, 3)
        result = []
        for s in range(0, len(poses), batch):
            rgb, depth = renderer.render_many(poses[s:s + batch])
            result.append(np.asarray(encode(rgb, depth), np.float32))
            done = min(s + batch, len(poses))
            if log is not None and ((s // batch) % 10 == 0 or done == len(poses)):
                log(f"[counterfactual] {done}/{len(poses)} views rendered and encoded")
        return np.concatenate(result)

    return tokens_at


def render_check(src, present, end, poses, tokens_at, n: int = 256) -> dict:
    """Goal distance (neg_l1's) between the recorded frame and a render at its recorded pose, against the
    distance between recorded frames 1 s apart, on up to ``n`` of the anchors."""
    from feelwm_jax.losses import goal_distance

    sel = np.arange(min(n, len(present)))
    recorded = np.asarray(src.arrays["tokens"][present[sel]], np.float32)
    rendered = tokens_at(poses[sel])
    later = np.minimum(present[sel] + int(round(src.camera_hz)), end[sel] - 1)
    ahead = np.asarray(src.arrays["tokens"][later], np.float32)
    d_render = np.asarray(goal_distance(jnp.asarray(rendered), jnp.asarray(recorded)))
    d_ahead = np.asarray(goal_distance(jnp.asarray(ahead), jnp.asarray(recorded)))
    return {"render_vs_recorded": float(d_render.mean()), "recorded_1s_apart": float(d_ahead.mean()),
            "frames": int(sel.size)}


class CounterfactualSource:
    """A training source with counterfactual views: ``iterate`` yields the base source's batches, each with
    ``views`` (a ``Views`` of ``per_batch`` anchors drawn afresh every step, one candidate each).
    Held-out batches (``batch(i, stream=1)``) are the base source's, unchanged."""

    def __init__(self, base, path, per_batch: int):
        path = Path(path)
        summary_file = path / "summary.json"
        if not summary_file.exists():
            raise DatasetError(f"{path}: no summary.json; build it with feelwm build-views")
        self.summary = json.loads(summary_file.read_text())
        if self.summary.get("format") != FORMAT:
            raise DatasetError(f"{path}: not a counterfactual-views folder ({self.summary.get('format')!r})")
        if Path(self.summary["dataset"]).resolve() != Path(base.path).resolve():
            raise DatasetError(f"{path} was built from {self.summary['dataset']}, the run trains on {base.path}")
        if self.summary.get("dataset_created") != base.manifest.get("created"):
            raise DatasetError(f"{path} was built from another build of {base.path} (created "
                               f"{self.summary.get('dataset_created')}, now {base.manifest.get('created')})")
        sched = tuple(self.summary["schedule"])
        if sched not in [tuple(s) for s in base.schedules]:
            raise DatasetError(f"{path}: its schedule {sched} is not one the run samples ({base.schedules})")
        if per_batch < 1:
            raise ValueError(f"per_batch must be >= 1, got {per_batch}")
        self.base, self.path, self.per_batch = base, path, int(per_batch)
        self.pattern = len(base.dts) + [tuple(s) for s in base.schedules].index(sched)
        with np.load(path / "views.npz") as z:
            self.present, self.end = z["present"], z["end"]
            self.actions, self.end_tokens = z["actions"], z["end_tokens"]
        self.positive_fraction = base.positive_fraction

    def describe(self) -> dict:
        return {**self.base.describe(), "counterfactual_views": str(self.path), "views_per_batch": self.per_batch,
                "views_anchors": int(len(self.present)), "views_candidates": int(self.actions.shape[1])}

    def batch(self, step: int, *, stream: int = 0):
        return self.base.batch(step, stream=stream)

    def views(self, step: int) -> Views:
        rng = np.random.default_rng([self.base.seed, 3, step])
        i = rng.integers(len(self.present), size=self.per_batch)
        j = rng.integers(self.actions.shape[1], size=self.per_batch)
        rec = self.base.assemble(np.full(self.per_batch, self.pattern), self.present[i], self.end[i])
        t = self.base.model_cfg.context_frames
        actions = np.concatenate([rec.actions[:, :t - 1], self.actions[i, j]], axis=1)
        return Views(rec.tokens, rec.proprio, np.ascontiguousarray(actions, np.float32),
                     np.ascontiguousarray(self.end_tokens[i, j], np.float32))

    def iterate(self, start_step: int = 0):
        for step, b in enumerate(self.base.iterate(start_step), start=start_step):
            yield b._replace(views=self.views(step))
