"""The legged comparison (the paper's legged table, for our map): collect legged episodes, build the dataset,
train the three variants on them, and run visual-only vs Feel-WM w/o proprio vs Feel-WM on a smooth and a
rough route set with image goals, the ANYmal-C-class robot under the non-learned trot.

    python experiments/legged.py --collect-episodes 815 --seconds 20 --episodes 20              # the protocol
    python experiments/legged.py --collect-episodes 16 --seconds 5 --train-steps 20 --episodes 2 \\
        --candidates 16 --iterations 1 --preset tiny --encoder patch_dct --out runs/legged_smoke   # minutes

Every stage reuses what a previous run finished: the collection resumes into OUT/episodes (``feelwm
collect``), the dataset is built once into OUT/ds, each variant trains into OUT/models/<variant> (reused when
finished with the same step count), and the report (OUT/report: success, progress, rollover rate, yaw
vibration per route, with the reference controllers) is rewritten after every route, the rough set's first.
The paper's legged experiment: 815 training trajectories; 11 environments, 20 episodes each; smooth routes
SR 52.5 -> 78.3 %, rollovers 33.3 -> 12.5 %; rough 31.0 -> 44.0 %, 51.0 -> 37.0 % (visual-only -> Feel-WM).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    from feelwm_jax import encoders
    from feelwm_jax.cli import UserError
    from feelwm_jax.cli.eval import add_protocol_args, routes_for, start_noise, worlds_mesh
    from feelwm_jax.config import PRESETS, get_preset
    from feelwm_jax.data import collect as collect_mod
    from feelwm_jax.data.dataset import build_dataset
    from feelwm_jax.eval import pipeline, train_jobs
    from feelwm_jax.eval.closed_loop import LoopConfig
    from feelwm_jax.sim.env import EnvConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/legged", help="folder of episodes/, ds/, models/ and report/")
    p.add_argument("--collect-episodes", type=int, default=815, help="legged episodes to collect (paper: 815)")
    p.add_argument("--seconds", type=float, default=20.0, help="time limit of one collected episode")
    p.add_argument("--collect-worlds", type=int, default=32)
    p.add_argument("--encoder", default="patch_conv")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--train-steps", type=int, default=6000)
    p.add_argument("--batch-size", type=int, default=16)
    train_jobs.add_processes_arg(p)
    p.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="ModelConfig overrides for every variant, as in `feelwm train --model` (e.g. depth=2)")
    p.add_argument("--smooth", nargs="+", default=["park"], help="the smooth route set")
    p.add_argument("--rough", nargs="+", default=["forest"], help="the rough route set")
    p.add_argument("--controllers", nargs="*", default=["reference", "straight"],
                   choices=list(pipeline.CONTROLLER_BY_KIND),
                   help="model-free methods run alongside (the true-view oracle renders every candidate: it "
                        "costs more than the three models together here)")
    p.add_argument("--lambda0", action="store_true", help="also run Feel-WM at lambda_fail = 0")
    add_protocol_args(p, candidates=64, iterations=2, episodes=20)  # --episodes: paired, per method and route
    args = p.parse_args(argv)
    if min(args.collect_episodes, args.train_steps, args.episodes) < 1:
        print("error: --collect-episodes, --train-steps and --episodes must be >= 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        mesh = worlds_mesh(args)
        # the rough set first: the comparison's target is on it, and the report is rewritten after every route
        routes = routes_for(args.rough + args.smooth, args.until_goal, args.from_goal)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    collected = collect_mod.collect(out / "episodes", args.collect_episodes, args.seconds, route="all",
                                    robot="anymal", num_worlds=args.collect_worlds, seed=args.seed)
    if not (out / "ds" / "manifest.json").exists():
        options = encoders.options_for(get_preset(args.preset).model) if args.encoder.startswith("patch_") else {}
        build_dataset(out / "episodes", out / "ds", args.encoder, encoder_options=options)
    runs = pipeline.train_variants(out / "ds", out / "models", args.preset, args.train_steps, args.batch_size,
                                   args.seed, model_overrides=tuple(args.model), processes=args.train_processes)
    models = pipeline.load_variants(runs)
    methods, params = pipeline.compared_methods(models, tuple(args.controllers), args.lambda0)
    encoder, stats = pipeline.shared_encoder(models, robot="anymal")
    pcfg = pipeline.planner_for(models["full"].model_cfg, args.candidates, args.iterations)
    summaries = {v: json.loads((r / "summary.json").read_text()) for v, r in runs.items()}
    notes = [f"`python experiments/legged.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
             "robot: anymal (envs/robots/anymal.xml) under the trot of sim/locomotion.py",
             f"data: {collected['episodes']} episodes of up to {args.seconds:g} s on every route "
             f"({json.dumps(collected['end_reasons'])}; failures {json.dumps(collected['failures'])})",
             f"route sets: smooth {', '.join(args.smooth)}; rough {', '.join(args.rough)}",
             f"models: preset {args.preset}{' ' + ' '.join(args.model) if args.model else ''}, "
             f"{args.train_steps} steps each, batch {args.batch_size}; held-out loss: "
             + "; ".join(f"{v} {s['final_loss']:.3f}" for v, s in summaries.items()),
             f"planner: {args.candidates} candidates x {args.iterations} CEM iterations, replanning every "
             f"{args.replan_every} control steps"]
    loop = LoopConfig(replan_every=args.replan_every, goal_radius=args.goal_radius)
    results = pipeline.evaluate_routes(methods, params, encoder, stats, routes, args.episodes,
                                       out / "report", pcfg, loop, seed=args.seed, goal_spacing_m=args.goal_spacing,
                                       goals_dir=args.goals_dir, title="Legged closed-loop navigation",
                                       notes=notes, time_limit_s=args.time_limit, mesh=mesh,
                                       env_cfg=EnvConfig(robot="anymal"), **start_noise(args))
    table = {r.route: {m: {k: a[k]["mean"] for k in ("success", "rollover", "fall", "progress", "yaw_vibration")
                           if k in a} for m, a in r.aggregate.items()} for r in results}
    print(json.dumps({"report": str(out / "report" / "report.md"), "wall_s": round(time.perf_counter() - t0),
                      "sets": {"smooth": args.smooth, "rough": args.rough}, "routes": table}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
