"""The paper's Table 2 for our routes: train (or reuse) the three variants, run every compared method on
park, forest and hill with image goals, and write the report folder.

    python experiments/closed_loop.py --dataset runs/ds --episodes 50            # the paper protocol
    python experiments/closed_loop.py --dataset runs/ds --episodes 4 --candidates 16 --iterations 1   # CPU

Compared: visual-only WM, Feel-WM w/o prop., Feel-WM (lambda_fail = 1), the same Feel-WM at
lambda_fail = 0 (score ablation), the true-view oracle (the same CEM scoring true rendered views: the
ceiling of goal-image following with this encoder), the privileged reference-line follower and
straight-to-goal pursuit of the goal images' positions at the planner's top speed.
Training is ``feelwm train`` per variant into RUNS/<variant> (reused when finished with the same step
count, resumed when interrupted); goal images are recorded once per route and cached in OUT/goals; the
report is rewritten after every route, so an interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    from feelwm_jax.cli import UserError
    from feelwm_jax.cli.eval import add_protocol_args, routes_for, start_noise, worlds_mesh
    from feelwm_jax.config import PRESETS
    from feelwm_jax.eval import pipeline, train_jobs
    from feelwm_jax.eval.closed_loop import LoopConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="dataset folder (feelwm build-dataset) the variants train on")
    p.add_argument("--runs", default="runs/closed_loop/models", help="training runs, one folder per variant")
    p.add_argument("--out", default="runs/closed_loop/report", help="report folder")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--train-steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--routes", nargs="+", default=["park", "forest", "hill"])
    train_jobs.add_processes_arg(p)
    add_protocol_args(p, candidates=64, iterations=2, episodes=50)
    args = p.parse_args(argv)
    if args.episodes < 1 or args.train_steps < 1:
        print("error: --episodes and --train-steps must be >= 1", file=sys.stderr)
        return 2
    try:
        mesh = worlds_mesh(args)  # first: --distributed initializes JAX's multi-process runtime
        routes = routes_for(args.routes, args.until_goal, args.from_goal)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    runs = pipeline.train_variants(args.dataset, args.runs, args.preset, args.train_steps, args.batch_size,
                                   args.seed, processes=args.train_processes)
    models = pipeline.load_variants(runs)
    methods, params = pipeline.compared_methods(models)
    encoder, stats = pipeline.shared_encoder(models)
    pcfg = pipeline.planner_for(models["full"].model_cfg, args.candidates, args.iterations)
    summaries = {v: json.loads((r / "summary.json").read_text()) for v, r in runs.items()}
    notes = [f"`python experiments/closed_loop.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
             f"models: preset {args.preset}, {args.train_steps} training steps each on {args.dataset}; held-out "
             "loss / failure AUC: " + "; ".join(f"{v} {s['final_loss']:.3f}"
                                               + (f" / {s['failure_auc']:.3f}" if s.get("failure_auc") else "")
                                               for v, s in summaries.items()),
             f"planner: {args.candidates} candidates x {args.iterations} CEM iterations, replanning every "
             f"{args.replan_every} control steps (paper: 64 x 2, every 4)"]
    loop = LoopConfig(replan_every=args.replan_every, goal_radius=args.goal_radius)
    results = pipeline.evaluate_routes(methods, params, encoder, stats, routes, args.episodes, args.out, pcfg,
                                       loop, seed=args.seed, goal_spacing_m=args.goal_spacing,
                                       goals_dir=args.goals_dir, title="Closed-loop navigation (Table 2)",
                                       notes=notes, time_limit_s=args.time_limit, mesh=mesh,
                                       **start_noise(args))
    print(json.dumps({"report": str(Path(args.out) / "report.md"), "wall_s": round(time.perf_counter() - t0),
                      "success": {r.route: {m: a["success"]["mean"] for m, a in r.aggregate.items()}
                                  for r in results}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
