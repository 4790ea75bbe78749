"""Where a closed loop passed each goal image: closest approach, and on which side of the reference path.

A closed loop's success rate says only whether the robot came within the radius of the last goal. Its
misses on park (issue 13) all came close and passed on the same side; this measures that from the traces
alone. For each episode of each method in ``traces_ROUTE.npz`` and each goal image of the goal set
(``goals_ROUTE_*.npz``, the positions and the traversal they were recorded on): the closest distance to the
goal's position, and the signed lateral offset (left of the traversal's direction > 0) of the robot where
it came closest. Per method: how many episodes came within ``--radius`` of the last goal, and how many
passed it on its left. And the approach profile: over every step up to the closest approach to the last
goal, binned by the distance to the goal image the loop followed then (``goal_index``), the mean heading
minus the path's direction and minus the bearing to that goal (left > 0) and the mean signed offset, which
shows where on each approach a loop turns away from its path; and the same means per goal image followed.
And the time each episode followed each goal image (median, mean, episodes over 15 s): where loops circle.

    python experiments/goal_passes.py --traces runs/cl_C5visual_park_even/traces_park.npz \
        --goals runs/goals_even/goals_park_5m.npz --out runs/goal_passes_visual.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def signed_offset(path_xy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Signed distance [...] of points xy [..., 2] to the polyline path_xy [M, 2]; left of its direction > 0."""
    return _project(path_xy, xy)[0]


def _project(path_xy: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(signed offset [...], left > 0; direction [..., 2] of the nearest segment) of points xy [..., 2]."""
    from feelwm_jax.geometry import project_on_polyline

    path = np.asarray(path_xy, np.float64)
    xy = np.asarray(xy, np.float64)
    _, seg, dist = project_on_polyline(path, xy)
    d = path[seg + 1] - path[seg]
    r = xy - path[seg]
    side = np.sign(d[..., 0] * r[..., 1] - d[..., 1] * r[..., 0])
    return np.where(side == 0, 1.0, side) * dist, d


def goal_passes(xy: np.ndarray, goals_xy: np.ndarray, path_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One episode's positions xy [n, 2] -> (closest distance [G] to each goal, signed offset [G] of the
    position where it came closest)."""
    if len(xy) == 0:
        raise ValueError("an episode with no steps")
    dist = np.linalg.norm(np.asarray(xy)[:, None] - np.asarray(goals_xy)[None], axis=-1)  # [n, G]
    nearest = np.asarray(xy)[dist.argmin(0)]  # [G, 2]
    return dist.min(0), signed_offset(path_xy, nearest)


def approach_profile(poses, goal_index, lengths, goals_xy, path_xy, bin_m: float = 0.5, max_m: float = 6.0) -> dict:
    """Steps of episodes (poses [E, T, >=6] (x, y, z, roll, pitch, yaw), goal_index [E, T], lengths [E]), each
    episode up to its closest approach to the last goal (what it drives after has no goal ahead), binned by
    their distance to the goal image each followed then: per bin [lo, lo + bin_m), the step count, the mean
    heading minus the path's direction at the nearest path point and minus the bearing to that goal (rad,
    wrapped, left > 0), and the mean signed offset from the path; and the same means per goal image followed
    ("per_goal": where along the route a loop turns)."""
    from feelwm_jax.geometry import wrap_angle

    poses, goal_index, gxy = np.asarray(poses, np.float64), np.asarray(goal_index), np.asarray(goals_xy, np.float64)
    t = np.arange(poses.shape[1])[None]
    to_last = np.linalg.norm(poses[..., :2] - gxy[-1], axis=-1)
    to_last = np.where(t < np.asarray(lengths)[:, None], to_last, np.inf)
    keep = (t <= to_last.argmin(1)[:, None]) & np.isfinite(to_last)
    xy, yaw = poses[keep][:, :2], poses[keep][:, 5]
    followed = np.clip(goal_index[keep], 0, len(gxy) - 1)
    goal = gxy[followed]
    dist = np.linalg.norm(goal - xy, axis=-1)
    err = wrap_angle(yaw - np.arctan2(goal[:, 1] - xy[:, 1], goal[:, 0] - xy[:, 0]))
    offset, d = _project(path_xy, xy)
    path_err = wrap_angle(yaw - np.arctan2(d[:, 1], d[:, 0]))
    edges = np.arange(0.0, max_m + 1e-9, bin_m)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (dist >= lo) & (dist < hi)
        if sel.any():
            rows.append({"from_m": round(float(lo), 2), "to_m": round(float(hi), 2), "steps": int(sel.sum()),
                         "heading_minus_path_rad": round(float(path_err[sel].mean()), 3),
                         "heading_minus_bearing_rad": round(float(err[sel].mean()), 3),
                         "offset_m": round(float(offset[sel].mean()), 3)})
    per_goal = [{"goal": int(k), "steps": int((followed == k).sum()),
                 "heading_minus_path_rad": round(float(path_err[followed == k].mean()), 3),
                 "offset_m": round(float(offset[followed == k].mean()), 3)} for k in np.unique(followed)]
    return {"bin_m": bin_m, "bins": rows, "per_goal": per_goal}


def time_per_goal(goal_index, lengths, dt: float, n_goals: int, long_s: float = 15.0) -> list[dict]:
    """Seconds each episode (goal_index [E, T], lengths [E]) spent following each goal image over its whole
    run, summarised per goal: median and mean over episodes and how many episodes followed it longer than
    ``long_s`` (where a loop circles instead of going on)."""
    goal_index, lengths = np.asarray(goal_index), np.asarray(lengths)
    live = np.arange(goal_index.shape[1])[None] < lengths[:, None]
    secs = np.stack([((goal_index == k) & live).sum(1) * dt for k in range(n_goals)], -1)  # [E, G]
    return [{"goal": k, "median_s": round(float(np.median(secs[:, k])), 2),
             "mean_s": round(float(secs[:, k].mean()), 2),
             f"episodes_over_{long_s:g}_s": int((secs[:, k] > long_s).sum())}
            for k in range(n_goals)]


def summarize(traces, goals, radius: float) -> dict:
    """Per method: every episode's closest distances and offsets, and counts at the last goal."""
    gxy, path = np.asarray(goals["xy"]), np.asarray(goals["traversal_xy"])
    out: dict = {}
    for i, method in enumerate(map(str, traces["method"])):
        n = int(traces["length"][i])
        closest, offset = goal_passes(np.asarray(traces["poses"][i, :n, :2]), gxy, path)
        row = out.setdefault(method, {"episodes": [], "_last": []})
        row["episodes"].append({"episode": int(traces["episode"][i]), "steps": n,
                                "closest_m": np.round(closest.astype(np.float64), 2).tolist(),
                                "offset_m": np.round(offset, 2).tolist()})
        row["_last"].append((float(closest[-1]), float(offset[-1])))  # unrounded, for the radius test
    methods = np.asarray(traces["method"]).astype(str)
    for method, row in out.items():
        m = methods == method
        row["approach"] = approach_profile(traces["poses"][m], traces["goal_index"][m], traces["length"][m], gxy, path)
        row["time_per_goal"] = time_per_goal(traces["goal_index"][m], traces["length"][m], float(traces["dt"]),
                                             len(gxy))
        last = np.array(row.pop("_last"))
        miss = last[:, 0] > radius
        row |= {"within_radius": int((~miss).sum()), "left_of_last": int((last[:, 1] > 0).sum()),
                "misses_left": int((miss & (last[:, 1] > 0)).sum()),
                "miss_closest_m": [round(float(last[miss, 0].min()), 2), round(float(last[miss, 0].max()), 2)]
                if miss.any() else None}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", required=True, type=Path, help="a closed loop's traces_ROUTE.npz")
    ap.add_argument("--goals", required=True, type=Path, help="the goal set it ran with (goals_ROUTE_*.npz)")
    ap.add_argument("--radius", type=float, default=1.0, help="m: the success radius (the paper's 1 m)")
    ap.add_argument("--out", type=Path, help="JSON file (default: print only)")
    args = ap.parse_args(argv)
    traces, goals = np.load(args.traces, allow_pickle=True), np.load(args.goals, allow_pickle=True)
    result = summarize(traces, goals, args.radius)
    for method, row in result.items():
        print(f"{method}: {row['within_radius']}/{len(row['episodes'])} within {args.radius:g} m of the last goal; "
              f"{row['misses_left']} misses on its left; misses' closest {row['miss_closest_m']} m")
        for e in row["episodes"]:
            print(f"  episode {e['episode']:3d}: closest {e['closest_m']}  offset {e['offset_m']}")
        print("  approach (distance to the goal followed: heading - path direction, heading - bearing to the "
              "goal, offset from the path):")
        for b in row["approach"]["bins"]:
            print(f"    {b['from_m']:4.1f}-{b['to_m']:4.1f} m: {b['heading_minus_path_rad']:+.3f} rad, "
                  f"{b['heading_minus_bearing_rad']:+.3f} rad, {b['offset_m']:+.2f} m ({b['steps']} steps)")
        print("  per goal image followed (heading - path direction, offset from the path):")
        for b in row["approach"]["per_goal"]:
            print(f"    goal {b['goal']:2d}: {b['heading_minus_path_rad']:+.3f} rad, {b['offset_m']:+.2f} m "
                  f"({b['steps']} steps)")
        print("  time following each goal image (median / mean over episodes; episodes over 15 s):")
        for g in row["time_per_goal"]:
            print(f"    goal {g['goal']:2d}: {g['median_s']:5.1f} / {g['mean_s']:5.1f} s, {g['episodes_over_15_s']}")
    if args.out:
        args.out.write_text(json.dumps({"traces": str(args.traces), "goals": str(args.goals),
                                        "radius_m": args.radius, "methods": result}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
