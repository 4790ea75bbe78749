"""Where and how a closed loop's episodes failed: failures inside a site box, when, how fast the robot drove,
and what the executed plans predicted after reaching the site.

The closed-loop report says how many episodes collided or rolled over; the forest collision-site analysis
(README, issue 13) also needed where (how many inside one box of the map), when (mean failure time), how fast
the loop drove (traced path length over duration), when it reached the site (first step with x >= a line)
and the predicted risk of the executed plans from then on (``plan_info``'s ``plan_risk``). This computes those
per method from a closed-loop run's ``metrics.json`` (each episode's end and first failure: kind, time) and
``traces_ROUTE.npz`` (poses, plan_info; a failure's position is the episode's last traced pose), so that such
a table names a command.

    python experiments/failure_sites.py --run runs/cl_C5r_forest45_lam --route forest \\
        --site 43 46.5 16.3 18.6 --reach-x 42.8 --kind collision --out runs/sites_forest.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from feelwm_jax.geometry import polyline_length
from feelwm_jax.schema import ALL_FAILURES


def in_box(x: float, y: float, box) -> bool:
    """Whether (x, y) lies in box (x0, x1, y0, y1), edges included."""
    x0, x1, y0, y1 = box
    return x0 <= x <= x1 and y0 <= y <= y1


def episode_figures(xy: np.ndarray, start_xy: np.ndarray, dt: float, risk: np.ndarray | None,
                    reach_x: float | None) -> dict:
    """One episode's traced positions xy [n, 2] (post-step, t = dt .. n dt) -> mean speed (path length from
    the start over n dt), the first time x >= reach_x (None if never) and the mean predicted plan risk over
    the steps from then on (None without a reach line, a reach or risk values)."""
    if len(xy) == 0:
        raise ValueError("an episode with no traced steps")
    path = np.concatenate([np.asarray(start_xy, np.float64)[None], np.asarray(xy, np.float64)])
    out = {"speed": float(polyline_length(path)) / (len(xy) * dt),
           "reach_time": None, "risk_after_reach": None}
    if reach_x is None:
        return out
    hit = np.flatnonzero(xy[:, 0] >= reach_x)
    if hit.size:
        out["reach_time"] = float((hit[0] + 1) * dt)
        if risk is not None:
            r = np.asarray(risk, np.float64)[hit[0]:len(xy)]
            r = r[np.isfinite(r)]
            out["risk_after_reach"] = float(r.mean()) if r.size else None
    return out


def _first_failure(row: dict) -> dict | None:
    """An episode row's first failure {kind, time}: ``first_failure``. A metrics.json written before 2026-12-23
    lost it (the metrics' boolean ``failure`` overwrote it): there the kind is the failure booleans that are
    true (joined by '+') and the time the episode's duration, as its trace ends at the failure."""
    if "first_failure" in row:
        return row["first_failure"]
    if row.get("end") != "failure":
        return None
    kinds = [k for k in ALL_FAILURES if row.get(k) is True]
    if not kinds or "duration" not in row:
        raise ValueError(f"episode {row.get('method')!r} {row.get('episode')} ended in a failure, but its row "
                         "has neither first_failure nor failure booleans and a duration")
    return {"kind": "+".join(kinds), "time": float(row["duration"])}


def _mean(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def site_summary(per_episode: list[dict], traces: dict, site=None, reach_x: float | None = None,
                 kind: str | None = None) -> dict:
    """Per method: episodes, failures by kind, the failures of ``kind`` (every kind if None) and how many of
    them lie in ``site``, their mean time, how many episodes reached ``reach_x`` and when, mean speed, and
    the mean predicted risk of the executed plans after the reach. ``per_episode``: metrics.json's rows of
    one route; ``traces``: the arrays of its traces npz."""
    names = [str(n) for n in traces["plan_info_names"]] if "plan_info_names" in traces else []
    risk_col = names.index("plan_risk") if "plan_risk" in names else None
    dt = float(traces["dt"])
    index = {(str(m), int(e)): i for i, (m, e) in enumerate(zip(traces["method"], traces["episode"], strict=True))}
    out: dict[str, dict] = {}
    for row in per_episode:
        key = (row["method"], int(row["episode"]))
        if key not in index:
            raise ValueError(f"metrics.json episode {key} has no trace")
        i = index[key]
        n = int(traces["length"][i])
        xy = traces["poses"][i, :n, :2]
        risk = traces["plan_info"][i, :n, risk_col] if risk_col is not None else None
        fig = episode_figures(xy, traces["start_pose"][i, :2], dt, risk, reach_x)
        m = out.setdefault(row["method"], {"episodes": 0, "failures": {}, "counted": [], "figures": []})
        m["episodes"] += 1
        m["figures"].append(fig)
        f = _first_failure(row)
        if f:
            m["failures"][f["kind"]] = m["failures"].get(f["kind"], 0) + 1
            if kind is None or kind in f["kind"].split("+"):  # "rollover+fall" (an older file) is a rollover
                x, y = (float(v) for v in xy[-1])  # where it ended: the last traced pose
                m["counted"].append({"time": float(f["time"]), "at_site": site is not None and in_box(x, y, site)})
    summary = {}
    for name, m in out.items():
        figs, counted = m["figures"], m["counted"]
        reached = [f["reach_time"] for f in figs if f["reach_time"] is not None]
        summary[name] = {
            "episodes": m["episodes"], "failures_by_kind": m["failures"], "counted_kind": kind or "any",
            "counted": len(counted),
            "counted_at_site": sum(c["at_site"] for c in counted) if site is not None else None,
            "counted_time_mean_s": _mean(c["time"] for c in counted),
            "reached": len(reached) if reach_x is not None else None,
            "reach_time_mean_s": _mean(reached),
            "speed_mean_m_s": _mean(f["speed"] for f in figs),
            "plan_risk_after_reach": _mean(f["risk_after_reach"] for f in figs)}
    return summary


def format_table(summary: dict, site=None, reach_x: float | None = None) -> str:
    def fmt(v, digits=2):
        return "-" if v is None else f"{v:.{digits}f}"

    lines = ["| method | episodes | failures (kind: n) | counted | at the site | mean failure time (s) | reached "
             "| reach time (s) | mean speed (m/s) | plan risk after reach |", "|---|" + "---:|" * 9]
    for name, s in summary.items():
        kinds = ", ".join(f"{k}: {v}" for k, v in sorted(s["failures_by_kind"].items())) or "none"
        lines.append(f"| {name} | {s['episodes']} | {kinds} | {s['counted']} | "
                     f"{'-' if s['counted_at_site'] is None else s['counted_at_site']} | "
                     f"{fmt(s['counted_time_mean_s'], 1)} | {'-' if s['reached'] is None else s['reached']} | "
                     f"{fmt(s['reach_time_mean_s'], 1)} | {fmt(s['speed_mean_m_s'])} | "
                     f"{fmt(s['plan_risk_after_reach'], 3)} |")
    where = [f"site x {site[0]}-{site[1]} m, y {site[2]}-{site[3]} m" if site is not None else "no site box",
             f"reach line x >= {reach_x} m" if reach_x is not None else "no reach line"]
    return "\n".join(lines) + f"\n\n({'; '.join(where)})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a closed-loop output folder (metrics.json, traces_ROUTE.npz)")
    p.add_argument("--route", required=True)
    p.add_argument("--site", nargs=4, type=float, metavar=("X0", "X1", "Y0", "Y1"), help="the site box (m)")
    p.add_argument("--reach-x", type=float, help="'reached the site': the first step with x >= this (m)")
    p.add_argument("--kind", help="count only failures of this kind (e.g. collision, rollover); default: any")
    p.add_argument("--out", help="write the summary as JSON here")
    args = p.parse_args(argv)
    run = Path(args.run)
    metrics_path, traces_path = run / "metrics.json", run / f"traces_{args.route}.npz"
    for path in (metrics_path, traces_path):
        if not path.exists():
            print(f"error: {path} not found (a `feelwm eval closed-loop` output folder has both)", file=sys.stderr)
            return 2
    if args.site is not None and not (args.site[0] <= args.site[1] and args.site[2] <= args.site[3]):
        print("error: --site wants X0 <= X1 and Y0 <= Y1", file=sys.stderr)
        return 2
    routes = {r["route"]: r for r in json.loads(metrics_path.read_text())["routes"]}
    if args.route not in routes:
        print(f"error: route {args.route!r} not in {metrics_path} (it has {sorted(routes)})", file=sys.stderr)
        return 2
    with np.load(traces_path) as z:
        traces = {k: z[k] for k in z.files}
    try:
        summary = site_summary(routes[args.route]["per_episode"], traces, args.site, args.reach_x, args.kind)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_table(summary, args.site, args.reach_x))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"run": str(run), "route": args.route, "site": args.site,
                                              "reach_x": args.reach_x, "kind": args.kind, "methods": summary},
                                             indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
