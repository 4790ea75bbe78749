"""The goal signal on TRUE views at the states a closed loop actually visited: does the planner's goal term,
scored on rendered views, still point at the goal where a world model drove off the reference line?

The goal-signal benchmark (``feelwm bench goal-signal``) scores poses on and near the reference line. A
closed loop that veered (C5 on park's last segment) plans from states the benchmark never sees; if the true
views there already prefer the wrong heading, the failure is the goal signal's, not the model's. For every
``--every-s`` of each episode of the chosen ``--method`` in a closed loop's traces (``traces_ROUTE.npz``), the
views at ``--headings`` headings spanning +-``--span-deg`` around the direction to the active goal image's
position are rendered and scored against that goal image with each ``--objective``. Per goal index: the
best-scored heading's error (deg, left positive) against the goal direction, its absolute mean, the share
within 15 deg, and the robot's distance to the line through the goals.

    python experiments/goal_signal_off_route.py --traces runs/cl_C5_park_20/traces_park.npz \
        --goals runs/goals_5m/goals_park_5m.npz --dataset runs/rec4/ds --method C5 --out runs/gs_off_route.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def sample_states(traces, method: str, every_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses [S, 3] (x, y, yaw), goal index [S], episode [S]) every ``every_s`` of each live step of the
    episodes whose method name contains ``method``."""
    rows = [i for i, m in enumerate(traces["method"]) if method in str(m)]
    if not rows:
        raise SystemExit(f"no method containing {method!r} in the traces: {sorted(set(map(str, traces['method'])))}")
    stride = max(1, int(round(every_s / float(traces["dt"]))))
    poses, goals, eps = [], [], []
    for i in rows:
        steps = np.arange(0, int(traces["length"][i]), stride)
        p = traces["poses"][i, steps]
        poses.append(np.stack([p[:, 0], p[:, 1], p[:, 5]], -1))
        goals.append(traces["goal_index"][i, steps])
        eps.append(np.full(len(steps), int(traces["episode"][i])))
    return np.concatenate(poses), np.concatenate(goals), np.concatenate(eps)


def sweep_poses(poses, goal_xy, offsets_deg) -> tuple[np.ndarray, np.ndarray]:
    """Poses [S, K, 3] at the state's position facing the goal's direction + each offset, and that direction [S]."""
    to_goal = np.arctan2(goal_xy[:, 1] - poses[:, 1], goal_xy[:, 0] - poses[:, 0])
    yaw = to_goal[:, None] + np.deg2rad(offsets_deg)[None]
    xy = np.broadcast_to(poses[:, None, :2], yaw.shape + (2,))
    return np.concatenate([xy, yaw[..., None]], -1), to_goal


def line_distance(xy, goals_xy) -> np.ndarray:
    """Distance [S] of each point to the polyline through the goal positions."""
    from feelwm_jax.geometry import project_on_polyline

    return project_on_polyline(np.asarray(goals_xy, np.float64), np.asarray(xy, np.float64))[2]


OFF_LINE_BINS_M = (0.0, 0.5, 1.5, 3.0, np.inf)


def _errors(e, off) -> dict:
    return {"n": int(e.size), "signed_error_deg": round(float(e.mean()), 1),
            "abs_error_deg": round(float(np.abs(e).mean()), 1),
            "within_15deg": round(float(np.mean(np.abs(e) <= 15.0 + 1e-9)), 3),
            "off_line_m": round(float(off.mean()), 2)}


def summarize(errors_deg, goal_index, off_line_m) -> dict:
    """Per goal index (and 'all'): the best heading's signed / absolute error and share within 15 deg, overall
    and by the state's distance to the line through the goals (``OFF_LINE_BINS_M``)."""
    out = {}
    for g in ["all", *sorted(set(goal_index.tolist()))]:
        m = np.ones_like(goal_index, bool) if g == "all" else goal_index == g
        row = _errors(errors_deg[m], off_line_m[m])
        row["by_off_line_m"] = {}
        for lo, hi in zip(OFF_LINE_BINS_M[:-1], OFF_LINE_BINS_M[1:], strict=True):
            b = m & (off_line_m >= lo) & (off_line_m < hi)
            if b.any():
                row["by_off_line_m"][f"{lo:g}-{hi:g}"] = _errors(errors_deg[b], off_line_m[b])
        out[str(g)] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", required=True, help="traces_ROUTE.npz of an eval closed-loop run")
    ap.add_argument("--goals", required=True, help="the goal set the run planned with (goals_ROUTE_*.npz)")
    ap.add_argument("--dataset", required=True, help="the dataset whose frozen encoder the run used")
    ap.add_argument("--method", action="append", required=True,
                    help="a substring of the method names to sample (repeat for several: each is reported)")
    ap.add_argument("--objective", nargs="+", default=["neg_l1", "cosine"])
    ap.add_argument("--every-s", type=float, default=2.0)
    ap.add_argument("--headings", type=int, default=25)
    ap.add_argument("--span-deg", type=float, default=90.0)
    ap.add_argument("--row-sets", nargs="+", default=["all"],
                    help="score only these rows of the patch grid (top row 0), each set a comma list, e.g. "
                         "'all' '0,1' '2,3': which part of the view carries (or misleads) the signal")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.headings < 2 or args.every_s <= 0 or args.span_deg <= 0:
        raise SystemExit("--headings >= 2, --every-s > 0 and --span-deg > 0 please")

    import jax
    import jax.numpy as jnp

    from feelwm_jax import similarity
    from feelwm_jax.bench.goal_signal import encode_views, patch_rows
    from feelwm_jax.data.dataset import load_manifest
    from feelwm_jax.eval.models import encoder_from_manifest
    from feelwm_jax.sim.env import RoughTerrainEnv
    from feelwm_jax.sim.views import ViewRenderer

    traces, goals = np.load(args.traces), np.load(args.goals)
    encoder = encoder_from_manifest(Path(args.dataset), load_manifest(args.dataset))
    goal_tokens = encode_views(encoder, goals["rgb"], goals["depth"])  # [G, N, E]
    offsets = np.linspace(-args.span_deg, args.span_deg, args.headings)
    renderer = ViewRenderer(RoughTerrainEnv(num_worlds=128), 128)
    score = {o: jax.jit(jax.vmap(lambda t, g, o=o: similarity.goal_score(t, g, o))) for o in args.objective}
    result = {"traces": args.traces, "goals": args.goals, "objectives": args.objective, "every_s": args.every_s,
              "offsets_deg": offsets.round(2).tolist(), "methods": {}}
    for method in args.method:
        t0 = time.perf_counter()
        poses, gidx, eps = sample_states(traces, method, args.every_s)
        gidx = np.minimum(gidx, len(goals["xy"]) - 1)  # a world past its last goal keeps planning toward it
        swept, _ = sweep_poses(poses, goals["xy"][gidx], offsets)
        rgb, depth = renderer.render_many(swept.reshape(-1, 3))
        tokens = encode_views(encoder, rgb, depth).reshape(*swept.shape[:2], *goal_tokens.shape[1:])
        off = line_distance(poses[:, :2], goals["xy"])
        rows = {"states": int(len(poses)), "episodes": int(len(set(eps.tolist())))}
        for rs in args.row_sets:
            keep = patch_rows(tokens.shape[-2], rs)
            for o in args.objective:
                sims = np.asarray(score[o](jnp.asarray(tokens[..., keep, :]), jnp.asarray(goal_tokens[gidx][:, keep])))
                rows[o if rs == "all" else f"{o} rows {rs}"] = summarize(offsets[np.argmax(sims, 1)], gidx, off)
        rows["wall_s"] = round(time.perf_counter() - t0, 1)
        result["methods"][method] = rows
        print(json.dumps({method: rows}), flush=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
