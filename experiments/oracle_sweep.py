"""The true-view oracle on a route section under different CEM sampling-noise correlation times: does
smooth (AR(1)) noise along the horizon steer better than the paper's independent per-step noise?

    python experiments/planner_noise.py --route park --until-goal 2 --tau 0 2 1000 --episodes 4

tau = 0 is independent noise (the default); tau = 1000 s is close to constant rates over the horizon.
Prints one line per tau (success, progress, yaw vibration, time to goal) and writes them as JSON to --out.
Each tau runs the same paired episodes (same starts, same keys) with the paper's planner (64 x 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    import numpy as np

    from feelwm_jax import encoders
    from feelwm_jax import plan as plan_mod
    from feelwm_jax.eval.closed_loop import Method
    from feelwm_jax.eval.episodes import run_route
    from feelwm_jax.eval.goals import load_or_record_goals
    from feelwm_jax.sim.env import PROPRIO_CHANNELS
    from feelwm_jax.sim.routes import load_route, section

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--route", default="park")
    p.add_argument("--until-goal", type=int, default=2, help="drive the route only up to this route goal (0: all)")
    p.add_argument("--tau", type=float, nargs="+", default=[0.0, 2.0, 1000.0], help="noise correlation times (s)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--candidates", type=int, default=64)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--goals-dir", default="runs/planner_noise/goals")
    p.add_argument("--out", default="runs/planner_noise/results.json")
    args = p.parse_args(argv)
    if args.episodes < 1 or any(t < 0 for t in args.tau):
        print("error: --episodes must be >= 1 and every --tau >= 0", file=sys.stderr)
        return 2

    route = load_route(args.route)
    if args.until_goal:
        route = section(route, args.until_goal)
    goals = load_or_record_goals(args.goals_dir, [route])[route.name]
    enc = encoders.load(encoders.DEFAULT_CPU)
    # The oracle uses no proprio input; identity statistics keep the loop's normalisation a no-op.
    stats = (np.zeros(len(PROPRIO_CHANNELS)), np.ones(len(PROPRIO_CHANNELS)))
    rows = []
    for tau in args.tau:
        cfg = dataclasses.replace(plan_mod.PlannerConfig(), num_candidates=args.candidates,
                                  iterations=args.iterations, noise_correlation_s=tau)
        t0 = time.time()
        res = run_route(route, [Method("True-view oracle", "oracle")], (None,), enc, stats, goals, args.episodes,
                        cfg, chunk_steps=40, video_episode=None)
        agg = res.aggregate["True-view oracle"]
        row = {"tau_s": tau, "success": agg["success"]["mean"], "progress": agg["progress"]["mean"],
               "yaw_vibration": agg["yaw_vibration"]["mean"],
               "time_to_goal": None if np.isnan(agg["time_to_goal"]["mean"]) else agg["time_to_goal"]["mean"],
               "ends": [t.end for t in res.traces], "time_limit_s": route.time_limit_s,
               "wall_s": round(time.time() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"route": route.name, "episodes": args.episodes, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
