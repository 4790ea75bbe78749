"""``feelwm build-views``: counterfactual endpoint views of a simulated dataset (what they are and why:
``data.counterfactual``, which also holds the training source that reads them).

Rendering needs the simulator and the dataset's encoder, scoring the render check the planner's goal distance,
and drawing candidates the planner's prior: so the builder lives here, above the data layer.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.config import PLANNER_STEP_DURATIONS_S, ModelConfig
from feelwm_jax.data.counterfactual import FORMAT
from feelwm_jax.data.dataset import DatasetError, load_manifest
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.similarity import goal_distance


def _env_for(manifest: dict, worlds: int):
    from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv

    robot = manifest.get("robot", "husky")
    return RoughTerrainEnv(EnvConfig(robot=robot), num_worlds=worlds)


def build_counterfactual_views(ds, out, model_cfg: ModelConfig, *, anchors: int, candidates: int,
                               risk_candidates: int = 0, max_tilt_deg: float = 30.0, seed: int = 0,
                               schedule=PLANNER_STEP_DURATIONS_S, batch: int = 256, log=print) -> dict:
    """Write ``out`` (a folder: ``views.npz`` + ``summary.json``) with ``anchors`` present frames of ``ds``'s
    training split whose recorded future spans the schedule, ``candidates`` action sequences each (the recorded
    one, then planner-prior draws) and their rendered endpoint tokens. ``risk_candidates`` > 0 adds the risk
    pool: the rendered candidates and that many more prior draws, each with per-step hazard labels
    (``sim.obstacles.StaticHazards``: an obstacle contact, or a resting tilt past ``max_tilt_deg``; 0: contacts
    only)."""
    from feelwm_jax.plan import planner_prior_actions
    from feelwm_jax.sim import control as ctl

    if anchors < 1 or candidates < 1 or risk_candidates < 0:
        raise ValueError(f"need anchors >= 1, candidates >= 1 and risk_candidates >= 0, got {anchors}, "
                         f"{candidates}, {risk_candidates}")
    ds, out = Path(ds), Path(out)
    manifest = load_manifest(ds)
    t0 = time.perf_counter()
    src = DatasetSource(ds, model_cfg, batch_size=1, seed=seed, dts=(), schedules=(tuple(schedule),), prefetch=0)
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

    tokens_at = endpoint_renderer(ds, manifest, batch,
                                  log=lambda m: log(f"{m} ({time.perf_counter() - t0:.0f} s)"))
    end_tokens = tokens_at(ends_xy.reshape(-1, 3)).reshape(anchors, candidates, *src.arrays["tokens"].shape[1:])
    check = render_check(src, present, end, poses, tokens_at)
    risk, risk_summary = {}, {}
    if risk_candidates:
        extra = np.array(planner_prior_actions(jax.random.fold_in(jax.random.key(seed), 1),
                                               jnp.asarray(np.repeat(recorded.actions[:, None], risk_candidates, 1)
                                                           .reshape(anchors * risk_candidates, -1, 4)), t))
        pool = np.concatenate([actions, extra[:, t - 1:].reshape(anchors, risk_candidates, -1, 4)], 1)
        labels, risk_summary = label_risk_pool(_env_for(manifest, 1), poses, pool, recorded, t,
                                               float(manifest.get("label_interval_s", 1.0)), max_tilt_deg)
        risk = {"risk_actions": pool.astype(np.float32), "risk_labels": labels.astype(np.uint8)}
        log(f"risk pool: {pool.shape[1]} candidates per anchor, {risk_summary['candidates_hit']:.3f} hit "
            f"({time.perf_counter() - t0:.0f} s)")
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "views.tmp.npz"
    np.savez(tmp, present=present, end=end, actions=actions.astype(np.float32),
             end_tokens=end_tokens.astype(np.float16), **risk)
    tmp.replace(out / "views.npz")
    summary = {"format": FORMAT, "dataset": str(ds.resolve()), "dataset_created": manifest.get("created"),
               "anchors": anchors, "candidates": candidates, "seed": seed, "schedule": list(schedule),
               "context_frames": t, "render_check": check, "risk_candidates": risk_candidates,
               "risk_pool": risk_summary, "wall_s": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def label_risk_pool(env, poses, pool, recorded, t: int, interval: float,
                    max_tilt_deg: float = 30.0) -> tuple[np.ndarray, dict]:
    """Hazard labels [M, K, H] of the pool's candidates (``sim.obstacles.StaticHazards`` along each kinematic
    path: an obstacle contact or a steep resting tilt) and a summary: hit rates (each kind alone, too), and the
    recorded candidate's labels against the dataset's recorded failure labels on its valid steps (the static
    test counts a rock the wheels would climb, a slope driven slowly)."""
    from feelwm_jax.sim.obstacles import StaticHazards, kinematic_path, labels_from_path

    hazards = StaticHazards(env, max_tilt_deg=max_tilt_deg)
    pool = pool.astype(np.float64)
    path, times = kinematic_path(np.broadcast_to(poses.astype(np.float64)[:, None], (*pool.shape[:2], 3)), pool, 4)
    contact, steep = hazards.contact(path), hazards.steep(path)
    labels, first = labels_from_path(contact | steep, times, pool, interval)
    valid = np.asarray(recorded.valid) > 0.5
    geo_hit = (labels[:, 0] & valid).any(1)
    data_hit = ((np.asarray(recorded.labels) > 0.5) & valid).any(1)
    return labels, {"max_tilt_deg": max_tilt_deg,
                    "candidates_hit": float(np.isfinite(first).mean()), "steps_unsafe": float(labels.mean()),
                    "candidates_contact": float(contact.any(-1).mean()),
                    "candidates_steep": float(steep.any(-1).mean()),
                    "recorded_hazard_hit": int(geo_hit.sum()), "recorded_failure_ahead": int(data_hit.sum()),
                    "recorded_both": int((geo_hit & data_hit).sum())}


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

    sel = np.arange(min(n, len(present)))
    recorded = np.asarray(src.arrays["tokens"][present[sel]], np.float32)
    rendered = tokens_at(poses[sel])
    later = np.minimum(present[sel] + int(round(src.camera_hz)), end[sel] - 1)
    ahead = np.asarray(src.arrays["tokens"][later], np.float32)
    d_render = np.asarray(goal_distance(jnp.asarray(rendered), jnp.asarray(recorded)))
    d_ahead = np.asarray(goal_distance(jnp.asarray(ahead), jnp.asarray(recorded)))
    return {"render_vs_recorded": float(d_render.mean()), "recorded_1s_apart": float(d_ahead.mean()),
            "frames": int(sel.size)}
