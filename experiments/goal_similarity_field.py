"""The goal similarity around each goal image on TRUE views: how wide is the region from which it points home?

For every goal image of a recorded goal set (``goals_ROUTE_*.npz``), views are rendered on a grid of positions
in the goal's own frame (``--along`` metres behind (-) or past (+) it, ``--lateral`` metres to its left (+)
or right) at ``--headings`` degrees around its heading, and scored against the goal image with the planner's
goal objective (the goal image is rendered again at its recorded pose, so the field is that of the world
the env loads, e.g. a ``FEELWM_ENVS`` variant of it). Per position the best score over headings (and which
heading) is printed as a table: a goal signal with a basin rises toward (0, 0) from every side; one that
only recognises the exact view is a spike on a flat, noisy plateau (what `patch_conv` gives on park: README,
"The goal signal off the line").

    python experiments/goal_similarity_field.py --goals runs/goals_5m/goals_park_5m.npz \
        --out runs/field_park.json [--conv-weights FILE] [--row-sets all 0,1 2,3]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def field_poses(goal_xy, goal_yaw: float, along, lateral, headings_deg) -> np.ndarray:
    """Poses [A, L, H, 3] at ``along`` x ``lateral`` metres in the goal's frame (x forward, y left), turned by
    ``headings_deg`` from the goal's heading."""
    a, lat, h = np.meshgrid(np.asarray(along, float), np.asarray(lateral, float), np.radians(headings_deg),
                            indexing="ij")
    c, s = np.cos(goal_yaw), np.sin(goal_yaw)
    return np.stack([goal_xy[0] + c * a - s * lat, goal_xy[1] + s * a + c * lat, goal_yaw + h], -1)


def basin_summary(best, along, lateral) -> dict:
    """From the best score per position [A, L]: the lateral offset where each along-row peaks, and how often
    the score falls with every step away from the line on both sides (a monotone basin) per row."""
    lateral = np.asarray(lateral, float)
    centre = int(np.argmin(np.abs(lateral)))
    rows = {}
    for i, a in enumerate(along):
        r = best[i]
        left, right = r[centre:], r[: centre + 1][::-1]
        rows[f"{a:+g}m"] = {"peak_lateral_m": float(lateral[int(np.argmax(r))]),
                            "monotone": bool(np.all(np.diff(left) < 0) and np.all(np.diff(right) < 0))}
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--goals", required=True, help="a recorded goal set (goals_ROUTE_*.npz)")
    ap.add_argument("--conv-weights", default=None, help="a patch_conv file (default: the shipped one)")
    ap.add_argument("--objective", default=None, help="goal objective (default: the planner's)")
    ap.add_argument("--along", type=float, nargs="+", default=[-6, -4, -2, -1, 0, 1])
    ap.add_argument("--lateral", type=float, nargs="+", default=[-3, -2, -1, 0, 1, 2, 3])
    ap.add_argument("--headings", type=float, nargs="+", default=list(range(-60, 61, 10)))
    ap.add_argument("--row-sets", nargs="+", default=["all"],
                    help="score only these rows of the patch grid (top row 0), each set a comma list")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if 0.0 not in args.lateral:
        raise SystemExit("--lateral must include 0 (the line)")

    import jax.numpy as jnp

    from feelwm_jax import encoders
    from feelwm_jax import plan as plan_mod
    from feelwm_jax.bench.goal_signal import _scorer, encode_views, patch_rows
    from feelwm_jax.sim.env import RoughTerrainEnv
    from feelwm_jax.sim.views import ViewRenderer

    goals = np.load(args.goals)
    encoder = encoders.load(encoders.CONV, args.conv_weights)
    objective = args.objective or plan_mod.PlannerConfig.goal_objective
    score = _scorer(objective)
    renderer = ViewRenderer(RoughTerrainEnv(num_worlds=128), 128)
    result = {"goals": args.goals, "encoder": encoder.spec.weights, "objective": objective, "along": args.along,
              "lateral": args.lateral, "headings_deg": args.headings, "goal_images": {}}
    for g, (xy, yaw) in enumerate(zip(goals["xy"], goals["yaw"], strict=True)):
        poses = field_poses(xy, float(yaw), args.along, args.lateral, args.headings)
        rgb, depth = renderer.render_many(np.concatenate([poses.reshape(-1, 3), [[xy[0], xy[1], yaw]]]))
        tokens = encode_views(encoder, rgb, depth)
        for rs in args.row_sets:
            keep = patch_rows(tokens.shape[-2], rs)
            sims = np.asarray(score(jnp.asarray(tokens[None, :-1, keep]), jnp.asarray(tokens[None, -1, keep])))
            sims = sims[0].reshape(poses.shape[:3])
            best, heading = sims.max(-1), np.asarray(args.headings)[sims.argmax(-1)]
            key = f"{g}" if rs == "all" else f"{g} rows {rs}"
            result["goal_images"][key] = {"xy": [float(v) for v in xy], "best": best.round(4).tolist(),
                                          "best_heading_deg": heading.tolist(),
                                          "rows": basin_summary(best, args.along, args.lateral)}
            print(f"goal {key} at ({xy[0]:.1f}, {xy[1]:.1f}): best {objective} over headings; rows: along (m), "
                  f"columns: lateral {args.lateral} (m)")
            for i, a in enumerate(args.along):
                print(f"  {a:+5.1f} " + " ".join(f"{v:7.3f}" for v in best[i])
                      + f"   peak at {args.lateral[int(np.argmax(best[i]))]:+g} m", flush=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
