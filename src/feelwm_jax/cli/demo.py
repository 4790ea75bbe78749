"""``feelwm demo``: the main job end to end on the embedded default, small enough for a laptop CPU.

Collect exploratory driving in the MJX offroad world -> build the dataset (frozen patch_dct tokens) ->
train the three variants at the ``cpu`` preset -> record goal images on a rough route -> run the four
model methods and the two reference controllers there -> write the report folder. Every stage prints
where it is; rerunning with the same ``--out`` reuses the stages that finished.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from feelwm_jax import encoders
from feelwm_jax.config import get_preset
from feelwm_jax.data.collect import collect
from feelwm_jax.data.dataset import build_dataset
from feelwm_jax.eval import pipeline, say
from feelwm_jax.eval.goals import GOAL_SPACING_M
from feelwm_jax.eval.report import format_table
from feelwm_jax.sim.routes import load_route, section


@dataclass(frozen=True)
class DemoConfig:
    out: str = "runs/demo"
    preset: str = "cpu"
    encoder: str = "patch_conv"  # encoders.DEFAULT_CPU
    collect_episodes: int = 16
    collect_seconds: float = 20.0
    collect_worlds: int = 16
    # C4's recipe at a demo's length: depth 2 trains 2.3x the samples/s of the preset's 4 layers here
    # (benchmarks/README.md, train_step); C4 took 6,000 steps to navigate park, more than 20 minutes allow.
    train_steps: int = 600
    batch_size: int = 16
    model: tuple[str, ...] = ("depth=2",)  # ModelConfig overrides, as `feelwm train --model`
    train_processes: int = 0  # variants trained side by side (0: pipeline's auto, all three on a <= 3-core CPU)
    route: str = "forest"
    until_goal: int | None = 1  # the forest route's first 20 m (rock detour included), to fit the time budget
    episodes: int = 2  # per method
    candidates: int = 16
    iterations: int = 1
    goal_spacing_m: float = GOAL_SPACING_M
    seed: int = 0


def run_demo(cfg: DemoConfig, log=say) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    t0 = time.perf_counter()
    stages: dict[str, float] = {}

    def stage(name, t):
        stages[name] = round(time.perf_counter() - t, 1)
        log(f"[demo] {name} done in {stages[name]:.0f} s ({time.perf_counter() - t0:.0f} s total)")

    log(f"[demo] 1/5 collect {cfg.collect_episodes} episodes of <= {cfg.collect_seconds:g} s in "
        f"{cfg.collect_worlds} worlds -> {out / 'episodes'}")
    t = time.perf_counter()
    summary = collect(out / "episodes", cfg.collect_episodes, cfg.collect_seconds, num_worlds=cfg.collect_worlds,
                      seed=cfg.seed)
    stage("collect", t)
    ds = out / "dataset"
    log(f"[demo] 2/5 build the dataset ({cfg.encoder} tokens, {cfg.preset} preset) -> {ds}")
    t = time.perf_counter()
    if not (ds / "manifest.json").exists():
        model_cfg = get_preset(cfg.preset).model
        build_dataset(out / "episodes", ds, cfg.encoder, encoder_options=encoders.options_for(model_cfg))
    else:
        log(f"[demo] reusing {ds}")
    stage("dataset", t)
    log(f"[demo] 3/5 train visual / noprop / full, {cfg.train_steps} steps each, batch {cfg.batch_size}, "
        f"{cfg.preset} preset with {' '.join(cfg.model) or 'no overrides'}")
    t = time.perf_counter()
    runs = pipeline.train_variants(ds, out / "runs", cfg.preset, cfg.train_steps, cfg.batch_size, cfg.seed, log=log,
                                   model_overrides=cfg.model, processes=cfg.train_processes)
    stage("train", t)
    models = pipeline.load_variants(runs)
    methods, params = pipeline.compared_methods(models)
    encoder, stats = pipeline.shared_encoder(models)
    pcfg = pipeline.planner_for(models["full"].model_cfg, cfg.candidates, cfg.iterations)
    route = load_route(cfg.route)
    if cfg.until_goal is not None:
        route = section(route, cfg.until_goal)
    log(f"[demo] 4-5/5 goal images on {route.name} ({route.length:.0f} m), then {len(methods)} methods x "
        f"{cfg.episodes} episodes -> {out / 'report'}")
    t = time.perf_counter()
    notes = [f"`feelwm demo`: {summary['episodes']} collected episodes, {cfg.train_steps} training steps per "
             f"variant at batch {cfg.batch_size} ({cfg.preset} preset, {' '.join(cfg.model) or 'as is'}): a very "
             "small run, so the models are weak and the numbers are what they are",
             f"planner: {cfg.candidates} candidates x {cfg.iterations} CEM iteration(s) (paper: 64 x 2)"]
    results = pipeline.evaluate_routes(methods, params, encoder, stats, [route], cfg.episodes, out / "report",
                                       pcfg, seed=cfg.seed, goal_spacing_m=cfg.goal_spacing_m,
                                       goals_dir=out / "goals", title="feelwm demo", notes=notes, log=log)
    stage("evaluate", t)
    total = time.perf_counter() - t0
    result = {"out": str(out), "report": str(out / "report" / "report.md"), "stages_s": stages,
              "total_s": round(total, 1)}
    (out / "demo_summary.json").write_text(json.dumps(result, indent=2))
    log(format_table(results[0]))
    log(f"[demo] finished in {total / 60:.1f} min; report: {out / 'report' / 'report.md'}")
    return result


def cmd_demo(args) -> int:
    fields = {f.name for f in dataclasses.fields(DemoConfig)}
    cfg = DemoConfig(**{k: v for k, v in vars(args).items() if k in fields and v is not None})
    try:
        run_demo(cfg)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def register(add) -> None:
    d = add(('demo',))
    d.add_argument("--out", default=None, help=f"run folder (default {DemoConfig.out}; rerun to reuse stages)")
    d.add_argument("--route", default=None, help=f"route to evaluate on (default {DemoConfig.route})")
    d.add_argument("--episodes", type=int, default=None, help=f"episodes per method (default {DemoConfig.episodes})")
    d.add_argument("--train-steps", type=int, default=None, help=f"default {DemoConfig.train_steps}")
    d.add_argument("--seed", type=int, default=None)
    d.add_argument("--train-processes", type=int, default=None,
                   help="variants trained side by side, single-threaded each (default: all three on a CPU with "
                        "at most 3 cores, else 1)")
    d.set_defaults(func=cmd_demo)
