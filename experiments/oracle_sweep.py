"""The true-view oracle on a route (or a section of it) under one planner or loop setting at several values:
which knob closes the gap between the oracle and the reference follower?

    python experiments/oracle_sweep.py --route park --knob goal_radius --values 1 2 3 --episodes 4
    python experiments/oracle_sweep.py --route park --until-goal 2 --knob noise_correlation_s --values 0 2 1000
    python experiments/oracle_sweep.py --route park --knob prior_mean --values 0.5,0,0 0.8,0,0 \
        --set warm_start_keep=0,1,1

``--knob`` names a field of ``plan.PlannerConfig`` (num_candidates, goal_objective, noise_correlation_s,
prior_mean ...; tuples as comma lists, e.g. ``--values 0.5,0,0 0.8,0,0`` or, per rate, ``--knob
noise_correlation_s --values 1000,0,0``) or of ``closed_loop.LoopConfig``
(goal_radius, pass_corridor, replan_every, warm_start_keep); ``--set FIELD=VALUE`` fixes other fields of
either for every row. Every value runs the same paired episodes (same starts, same keys) with the paper's
planner (64 x 2) otherwise. Prints one JSON line per value (success, progress, yaw vibration, time to goal,
executed speed, path length, closest approach to the final goal, cross-track error, how each episode ended)
and writes them all to --out after every value (a crash loses nothing already measured).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path


def parse_value(text: str, current):
    """A command-line value in the type of the field's default (bool, int, float, str), or a tuple of floats
    when it is a comma list (``0.5,0,0``)."""
    if isinstance(current, tuple) or "," in text:
        return tuple(float(v) for v in text.split(","))
    if isinstance(current, bool):
        return text.lower() in ("1", "true", "yes")
    if isinstance(current, int):
        return int(text)
    if isinstance(current, float) or current is None:
        return float(text)
    return text


def main(argv=None) -> int:
    import numpy as np

    from feelwm_jax import encoders
    from feelwm_jax import plan as plan_mod
    from feelwm_jax.eval.closed_loop import LoopConfig, Method
    from feelwm_jax.eval.episodes import run_route
    from feelwm_jax.eval.goals import load_or_record_goals
    from feelwm_jax.schema import PROPRIO_CHANNELS
    from feelwm_jax.sim.routes import load_route, section

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--route", default="park")
    p.add_argument("--until-goal", type=int, default=0, help="drive the route only up to this route goal (0: all)")
    p.add_argument("--knob", default="noise_correlation_s", help="a PlannerConfig or LoopConfig field")
    p.add_argument("--values", nargs="+", default=["0"])
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="other PlannerConfig / LoopConfig fields, fixed for every row")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--conv-weights", default=None, help="another patch_conv file (default: the shipped one)")
    p.add_argument("--goals-dir", default="runs/oracle_sweep/goals")
    p.add_argument("--out", default="runs/oracle_sweep/results.json")
    args = p.parse_args(argv)
    planner0, loop0 = plan_mod.PlannerConfig(), LoopConfig()
    try:
        for item in args.set:
            field, _, text = item.partition("=")
            if field in {f.name for f in dataclasses.fields(planner0)}:
                planner0 = dataclasses.replace(planner0, **{field: parse_value(text, getattr(planner0, field))})
            elif field in {f.name for f in dataclasses.fields(loop0)}:
                loop0 = dataclasses.replace(loop0, **{field: parse_value(text, getattr(loop0, field))})
            else:
                raise ValueError(f"--set {item!r}: not a field of PlannerConfig or LoopConfig")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    target = next((c for c in (planner0, loop0) if args.knob in {f.name for f in dataclasses.fields(c)}), None)
    if target is None:
        print(f"error: --knob {args.knob!r} is not a field of PlannerConfig or LoopConfig", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print("error: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        values = [parse_value(v, getattr(target, args.knob)) for v in args.values]
        variants = [dataclasses.replace(target, **{args.knob: v}) for v in values]  # validates every value
    except ValueError as e:
        print(f"error: --values for {args.knob}: {e}", file=sys.stderr)
        return 2

    route = load_route(args.route)
    if args.until_goal:
        route = section(route, args.until_goal)
    goals = load_or_record_goals(args.goals_dir, [route])[route.name]
    enc = encoders.load(encoders.DEFAULT_CPU, args.conv_weights)
    # The oracle uses no proprio input; identity statistics keep the loop's normalisation a no-op.
    stats = (np.zeros(len(PROPRIO_CHANNELS)), np.ones(len(PROPRIO_CHANNELS)))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for value, variant in zip(values, variants, strict=True):
        planner, loop = (variant, loop0) if target is planner0 else (planner0, variant)
        t0 = time.time()
        res = run_route(route, [Method("True-view oracle", "oracle")], (None,), enc, stats, goals, args.episodes,
                        planner, loop, seed=args.seed, chunk_steps=40, video_episode=None)
        agg = res.aggregate["True-view oracle"]
        ttg = agg["time_to_goal"]["mean"]
        # What the robot executed: commanded forward speed over all steps, and how far it drove.
        speeds = np.concatenate([t.actions[:, 0] / t.actions[:, 3] for t in res.traces])
        paths = [float(np.sum(np.linalg.norm(np.diff(t.poses[:, :2], axis=0), axis=1))) for t in res.traces]
        row = {args.knob: value, "success": agg["success"]["mean"], "progress": agg["progress"]["mean"],
               "yaw_vibration": agg["yaw_vibration"]["mean"], "time_to_goal": None if np.isnan(ttg) else ttg,
               "executed_speed": float(speeds.mean()), "executed_speed_p10_p50_p90":
                   [round(float(x), 3) for x in np.percentile(speeds, [10, 50, 90])],
               "path_m": paths, "route_m": float(route.length),
               # How near each episode came to the final goal (success: < 1 m), and how far it ran off the line.
               "closest_to_goal_m": [round(float(t.metrics["closest_to_goal"]), 2) for t in res.traces],
               "cross_track_m": [round(float(t.metrics["cross_track"]), 2) for t in res.traces],
               "ends": [t.end for t in res.traces], "time_limit_s": route.time_limit_s,
               "wall_s": round(time.time() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
        out.write_text(json.dumps({"route": route.name, "episodes": args.episodes, "knob": args.knob, "set": args.set,
                                   "planner": "64 x 2 (paper) unless the knob says otherwise", "rows": rows},
                                  indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
