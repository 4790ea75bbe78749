"""The closed-loop experiment as steps a script or the demo chains: train (or reuse) the three model
variants on a dataset, record goal images, run every compared method on each route, write the report.

Compared methods (the paper's Table 2 plus our ablation and three methods that need no model):

* ``Visual-only WM`` -- goal similarity alone (it has no failure-risk head);
* ``Feel-WM w/o prop.`` -- risk and proprio heads, no proprio input, lambda_fail = 1;
* ``Feel-WM`` -- lambda_fail = 1;
* ``Feel-WM (lambda_fail=0)`` -- the same Feel-WM checkpoint scoring goal similarity alone;
* ``Reference follower`` -- privileged pure pursuit along the route's safe line (an upper bound);
* ``Straight to goal`` -- pure pursuit of the current goal image's position at the planner's top speed
  (a terrain-blind tracker of the same goal images: it cuts the reference line's bends, where hazards lie);
* ``True-view oracle`` -- the CEM scoring each candidate on the true view at its kinematic endpoint: the
  ceiling of goal-image following with the loop's encoder (terrain-blind like a visual-only model).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from feelwm_jax import checkpoint, encoders, planner_model, train
from feelwm_jax import plan as plan_mod
from feelwm_jax.config import Config, build_config, config_diff
from feelwm_jax.data.dataset import load_manifest, model_shape
from feelwm_jax.data.sources import open_source
from feelwm_jax.eval import say, train_jobs
from feelwm_jax.eval.closed_loop import LoopConfig, Method
from feelwm_jax.eval.episodes import run_route
from feelwm_jax.eval.goals import GOAL_SPACING_M, load_or_record_goals
from feelwm_jax.eval.models import LoadedModel, load_model
from feelwm_jax.eval.report import format_table, write_report
from feelwm_jax.schema import robot_schema
from feelwm_jax.sim.routes import as_route
from feelwm_jax.sim.world import build_world

VARIANT_ORDER = ("visual", "noprop", "full")
CONTROLLERS = (Method("Reference follower", "reference"), Method("Straight to goal", "straight"),
               Method("True-view oracle", "oracle"))
CONTROLLER_BY_KIND = {c.kind: c for c in CONTROLLERS}  # what --controllers names


def train_variants(dataset, runs_dir, preset: str, steps: int, batch_size: int | None = None, seed: int = 0,
                   variants=VARIANT_ORDER, log=say, model_overrides: tuple[str, ...] = (),
                   processes: int = 1) -> dict[str, Path]:
    """Train each variant on ``dataset`` into ``runs_dir/<variant>`` (``train.run_training``, as ``feelwm
    train`` does; ``model_overrides`` are ModelConfig ``FIELD=VALUE`` items), reusing a run that already
    finished with the same step count and resuming one that was interrupted. ``processes`` > 1: that many
    single-threaded ``feelwm train`` processes side by side (``train_jobs``; faster on a CPU with few cores),
    same configs and runs; 0: ``train_jobs.auto_processes``."""
    runs_dir = Path(runs_dir)
    out, todo = {}, []
    for v in variants:
        run = runs_dir / v
        cfg = run_config(dataset, preset, v, batch_size, seed, model_overrides)
        check_run_config(run, cfg)
        out[v] = run
        summary = run / "summary.json"
        if summary.exists() and json.loads(summary.read_text()).get("steps") == steps:
            log(f"[train] reusing {run} ({steps} steps)")
        else:
            todo.append((v, run, cfg, checkpoint.latest_checkpoint(run / "checkpoints") is not None))
    log_every, checkpoint_every = max(1, steps // 10), max(1, steps // 4)
    processes = train_jobs.auto_processes(len(todo)) if processes == 0 else processes
    if processes > 1 and len(todo) > 1:
        jobs = []
        for v, run, _, resume in todo:
            args = ["--dataset", str(dataset), "--preset", preset, "--variant", v, "--steps", str(steps),
                    "--log-every", str(log_every), "--checkpoint-every", str(checkpoint_every), "--eval-batches", "2"]
            args += ["--batch-size", str(batch_size)] if batch_size is not None else []
            args += ["--seed", str(seed)] if seed is not None else []
            args += ["--model", *model_overrides] if model_overrides else []
            jobs.append(train_jobs.TrainJob(v, run, tuple(args + (["--resume"] if resume else []))))
        log(f"[train] {', '.join(v for v, *_ in todo)}: {steps} steps each at preset {preset}, {processes} "
            f"single-threaded processes side by side -> {runs_dir}")
        train_jobs.run_side_by_side(jobs, processes, log=log)
        return out
    for v, run, cfg, resume in todo:
        t0 = time.perf_counter()
        log(f"[train] {v}: {steps} steps at preset {preset} -> {run}")
        train.run_training(cfg, open_source(cfg, dataset), run, steps=steps, resume=resume, log_every=log_every,
                           checkpoint_every=checkpoint_every, eval_batches=2, log=log)
        log(f"[train] {v} done in {time.perf_counter() - t0:.0f} s")
    return out


def run_config(dataset, preset: str, variant: str, batch_size: int | None, seed: int | None,
               model_overrides: tuple[str, ...] = ()) -> Config:
    """The Config ``feelwm train --dataset D --preset P --variant V ...`` builds."""
    shape = None if dataset is None else model_shape(load_manifest(dataset))
    return build_config(preset, variant, batch_size=batch_size, seed=seed, model_overrides=model_overrides,
                        data_shape=shape)


def check_run_config(run, want: Config) -> None:
    """Refuse a run folder whose checkpoints hold another configuration than ``want`` (a changed default or
    preset), instead of silently reusing or resuming a different model."""
    latest = checkpoint.latest_checkpoint(Path(run) / "checkpoints")
    if latest is None:
        return
    diff = [line for line in config_diff(checkpoint.load_config(latest).to_dict(), want.to_dict())
            if not line.startswith("name:")]
    if diff:
        raise RuntimeError(f"{run} was trained with another configuration than preset {want.name} gives now; "
                           "move it away or choose another runs folder:\n  " + "\n  ".join(diff))


def compared_methods(models: dict[str, LoadedModel], controllers=tuple(CONTROLLER_BY_KIND),
                     lambda0: bool = True):
    """(methods, params) in the table's order, from loaded models keyed by variant: each variant, Feel-WM at
    lambda_fail = 0 when ``lambda0`` (the risk-term ablation), then the model-free ``controllers`` (kinds of
    CONTROLLERS)."""
    unknown = [k for k in controllers if k not in CONTROLLER_BY_KIND]
    if unknown:
        raise ValueError(f"unknown controllers {unknown}; valid: {', '.join(CONTROLLER_BY_KIND)}")
    methods, params = [], []
    names = {"visual": "Visual-only WM", "noprop": "Feel-WM w/o prop.", "full": "Feel-WM"}
    for v in VARIANT_ORDER:
        if v in models:
            m = models[v]
            methods.append(Method(names[v], "model", m.model_cfg, 1.0))
            params.append(m.params)
    if lambda0 and "full" in models:
        methods.append(Method("Feel-WM (lambda_fail=0)", "model", models["full"].model_cfg, 0.0))
        params.append(models["full"].params)
    methods += [CONTROLLER_BY_KIND[k] for k in controllers]
    params += [None] * len(controllers)
    return methods, tuple(params)


def shared_encoder(models, robot: str = "husky"):
    """The one encoder and proprio statistics every model (a dict or a list of LoadedModel) was trained
    with: the loop encodes each camera frame once for all methods and standardizes proprio once. Models
    whose encoders differ in any parameter, or whose datasets' proprio statistics differ, are refused
    (evaluating them together would feed some of them tokens or inputs they were not trained on), and so
    are models whose proprio input is not the simulated ``robot``'s."""

    models = list(models.values()) if isinstance(models, dict) else list(models)
    if not models:
        raise ValueError("no models given")
    first = models[0]

    channels = len(robot_schema(robot).proprio_channels)
    for m in models:
        if m.model_cfg.proprio_channels != channels:
            raise ValueError(f"{m.checkpoint} takes {m.model_cfg.proprio_channels} proprio channels (its dataset "
                             f"{m.dataset}: another robot, or a log lacking some), the simulated {robot} gives "
                             f"{channels}: it cannot drive in this simulated loop")
    prints = [encoders.fingerprint(m.encoder) for m in models]
    for m, fp in zip(models[1:], prints[1:], strict=True):
        if fp != prints[0]:
            raise ValueError(f"{m.checkpoint} was trained with another encoder ({m.encoder.spec.name}, dataset "
                             f"{m.dataset}) than {first.checkpoint} ({first.encoder.spec.name}, dataset "
                             f"{first.dataset}): the loop shares one encoder; evaluate them separately")
        same_stats = all(np.array_equal(np.asarray(a), np.asarray(b))
                         for a, b in zip(m.proprio_stats, first.proprio_stats, strict=True))
        if not same_stats:
            raise ValueError(f"{m.checkpoint} was trained with other proprio statistics (dataset {m.dataset}) "
                             f"than {first.checkpoint} (dataset {first.dataset}): the loop standardizes "
                             "proprio once for all methods; evaluate them separately")
    return first.encoder, first.proprio_stats


def evaluate_routes(methods, params, encoder, proprio_stats, routes, episodes: int, out,
                    planner_cfg: plan_mod.PlannerConfig, loop_cfg: LoopConfig | None = None, seed: int = 0,
                    goal_spacing_m: float = GOAL_SPACING_M, goals_dir=None, title: str = "Closed-loop navigation",
                    notes=(), time_limit_s: float | None = None, mesh=None, env_cfg=None,
                    start_lateral_m: float = 0.3, start_yaw_rad: float = 0.1, log=say):
    """Run every method on every route and write the report folder ``out``; returns the RouteResults.
    ``mesh``: split each route's worlds over its devices (``episodes.run_route``); ``env_cfg``: the world
    and robot (default: ``EnvConfig()``, the Husky); episodes start up to ``start_lateral_m`` beside the
    route start and turned by up to ``start_yaw_rad`` (``episodes.start_poses``)."""

    routes = [as_route(r) for r in routes]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    goals = load_or_record_goals(goals_dir or out / "goals", routes, goal_spacing_m, env_cfg=env_cfg, log=log)
    results = []
    for r in routes:
        res = run_route(r, methods, params, encoder, proprio_stats, goals[r.name], episodes, planner_cfg, loop_cfg,
                        seed=seed, start_lateral_m=start_lateral_m, start_yaw_rad=start_yaw_rad,
                        time_limit_s=time_limit_s, mesh=mesh, env_cfg=env_cfg, log=log)
        results.append(res)
        # Written after every route, so a crash later keeps what was measured.
        write_report(out, results, build_world().terrain, title=title, notes=list(notes))
        log(format_table(res))
    return results


def load_variants(runs: dict[str, Path]) -> dict[str, LoadedModel]:
    return {v: load_model(p) for v, p in runs.items()}


def planner_for(model_cfg, candidates: int, iterations: int) -> plan_mod.PlannerConfig:
    pcfg = dataclasses.replace(plan_mod.PlannerConfig(), num_candidates=candidates, iterations=iterations)
    planner_model.check_planner_matches_model(pcfg, model_cfg)
    return pcfg
