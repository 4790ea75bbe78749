"""``feelwm eval closed-loop``, and the protocol flags it shares with ``experiments/closed_loop.py``."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def cmd_eval_closed_loop(args) -> int:
    from feelwm_jax.eval.closed_loop import LoopConfig, Method
    from feelwm_jax.eval.models import load_model
    from feelwm_jax.eval.pipeline import CONTROLLERS, evaluate_routes, planner_for, shared_encoder

    if args.episodes < 1:
        print("error: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        models = [load_model(c, args.dataset) for c in args.ckpt]
        encoder, stats = shared_encoder(models)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    methods, params = [], []
    for c, m in zip(args.ckpt, models, strict=True):
        label = Path(c).name if not (Path(c) / "meta.json").exists() else Path(c).parent.parent.name
        lambdas = args.lambda_fail if m.model_cfg.physical_heads else [0.0]
        for lam in lambdas:
            name = f"{label} ({m.model_cfg.variant})" + (f" lambda={lam:g}" if m.model_cfg.physical_heads else "")
            methods.append(Method(name, "model", m.model_cfg, float(lam)))
            params.append(m.params)
    by_name = {c.kind: c for c in CONTROLLERS}
    for kind in args.controllers:
        methods.append(by_name[kind])
        params.append(None)
    loop = LoopConfig(replan_every=args.replan_every, goal_radius=args.goal_radius)
    pcfg = planner_for(models[0].model_cfg, args.candidates, args.iterations)
    notes = [f"checkpoints: {', '.join(str(m.checkpoint) for m in models)}",
             f"encoder: {models[0].encoder.spec.name}; dataset {models[0].dataset}"]
    results = evaluate_routes(methods, tuple(params), encoder, stats,
                              routes_for(args.route, args.until_goal),
                              args.episodes, args.out, pcfg, loop, seed=args.seed, goal_spacing_m=args.goal_spacing,
                              goals_dir=args.goals_dir, notes=notes,
                              time_limit_s=args.time_limit)
    print(json.dumps({"out": args.out, "report": str(Path(args.out) / "report.md"),
                      "success": {r.route: {m: a["success"]["mean"] for m, a in r.aggregate.items()}
                                  for r in results}}))
    return 0


def routes_for(names, until_goal: int | None):
    """Routes by name, or their sections up to route goal ``until_goal``."""
    from feelwm_jax.sim.routes import load_route, section

    try:
        routes = [load_route(n) for n in names]
        return routes if until_goal is None else [section(r, until_goal) for r in routes]
    except ValueError as e:  # SpecError is a ValueError
        raise SystemExit(f"error: {e}") from e


def add_protocol_args(p, candidates: int, iterations: int, episodes: int) -> None:
    p.add_argument("--episodes", type=int, default=episodes, help="episodes per method per route")
    p.add_argument("--candidates", type=int, default=candidates, help="CEM candidates per iteration (paper: 64)")
    p.add_argument("--iterations", type=int, default=iterations, help="CEM iterations (paper: 2)")
    p.add_argument("--replan-every", type=int, default=4, help="control steps between replans (paper: 4)")
    p.add_argument("--goal-radius", type=float, default=1.0, help="m: advance to the next goal within this")
    p.add_argument("--goal-spacing", type=float, default=3.0, help="m of reference traversal between goal images")
    p.add_argument("--goals-dir", default=None, help="cache of recorded goal sets (default OUT/goals)")
    p.add_argument("--time-limit", type=float, default=None, help="s: override the routes' time limits")
    p.add_argument("--until-goal", type=int, default=None, help="drive each route only up to this route goal "
                   "(routes.section: its reference line and goals up to there, time limit scaled by length)")
    p.add_argument("--seed", type=int, default=0)


def register(sub) -> None:
    e = sub.add_parser("eval", help="evaluations")
    esub = e.add_subparsers(dest="eval", required=True)
    c = esub.add_parser("closed-loop", help="closed-loop navigation on the sim routes with image goals")
    c.add_argument("--ckpt", nargs="+", required=True, help="checkpoint folders or training run folders")
    c.add_argument("--dataset", default=None, help="the dataset the checkpoints were trained on (default: the one "
                   "recorded in the checkpoint)")
    c.add_argument("--route", nargs="+", default=["forest"], help="park, forest, hill")
    c.add_argument("--lambda-fail", type=float, nargs="+", default=[1.0], help="risk weight(s) of the score")
    c.add_argument("--controllers", nargs="*", default=["reference", "straight"], choices=["reference", "straight"],
                   help="reference controllers to run alongside (none: --controllers)")
    c.add_argument("--out", required=True, help="report folder (report.md, metrics.json, figures, video)")
    add_protocol_args(c, candidates=64, iterations=2, episodes=10)
    c.set_defaults(func=cmd_eval_closed_loop)
