"""The candidate-ranking fidelity of ``feelwm eval fidelity`` split by where its states lie.

``fidelity.json`` averages the goal ranking (Spearman of predicted vs true endpoint goal similarity) and the
heading bias of the predicted top candidates over every state of a route. A closed loop fails at one place
(forest's rock field, issue 13), so what decides it is the ranking there, not the route's mean. This reads the
per-state figures (``spearman_per_state``, ``heading_bias_per_state``, the same under ``score`` for the
planner's score with its risk term) with each state's pose (``state_poses``) and reports them for the states
inside a site box, before a line x = X (the approach), and the rest:

    python experiments/fidelity_sites.py --fidelity runs/fid_forest_model/fidelity.json --route forest \\
        --site 42.8 45.0 17.1 19.0 --before-x 42.5 --out runs/fid_forest_model/sites.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from failure_sites import in_box


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return round(float(np.mean(v)), 4) if v else None


def _group(summary: dict, idx: list[int]) -> dict:
    """Mean per-state Spearman and heading bias of one ranking summary over the states ``idx``."""
    rho = summary.get("spearman_per_state") or []
    bias = summary.get("heading_bias_per_state") or []
    return {"spearman": _mean([rho[i] for i in idx if i < len(rho)]),
            "heading_bias_rad": _mean([bias[i] for i in idx if i < len(bias)])}


def split_states(route: dict, site, before_x: float | None = None) -> dict:
    """One route's entry of fidelity.json -> {"groups": {name: state indices}, "models": {model: {group:
    {states, spearman, heading_bias_rad, score: {...}}}}}. Groups: "all", "site" (inside the box x0 x1 y0 y1),
    "before" (x < before_x, outside the box) and "rest"."""
    poses = route.get("state_poses")
    if not poses:
        raise ValueError("this fidelity.json has no state_poses (written before they were recorded); rerun "
                         "feelwm eval fidelity")
    n = len(poses)
    site_idx = [i for i, p in enumerate(poses) if in_box(p[0], p[1], site)]
    before_idx = [] if before_x is None else [i for i, p in enumerate(poses) if p[0] < before_x and i not in site_idx]
    rest = [i for i in range(n) if i not in site_idx and i not in before_idx]
    groups = {"all": list(range(n)), "site": site_idx, "before": before_idx, "rest": rest}
    models = {}
    for name, m in route["models"].items():
        per = {}
        for g, idx in groups.items():
            row = {"states": len(idx), **_group(m, idx)}
            if "score" in m:
                row["score"] = _group(m["score"], idx)
            per[g] = row
        models[name] = per
    return {"groups": groups, "goal_index": {g: sorted({int(poses[i][3]) for i in idx}) for g, idx in groups.items()},
            "models": models}


def markdown(result: dict) -> str:
    lines = ["| model | states | n | Spearman (goal sim.) | heading bias of the top 10 % (rad) | Spearman (score) |",
             "|---|---|---:|---:|---:|---:|"]
    fmt = lambda v: "-" if v is None else f"{v:+.2f}" if isinstance(v, float) and v < 0 else f"{v:.2f}"
    for name, per in result["models"].items():
        for g, row in per.items():
            if row["states"]:
                score = row.get("score", {}).get("spearman")
                lines.append(f"| {name} | {g} | {row['states']} | {fmt(row['spearman'])} | "
                             f"{fmt(row['heading_bias_rad'])} | {fmt(score)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fidelity", required=True, help="fidelity.json of feelwm eval fidelity")
    ap.add_argument("--route", required=True)
    ap.add_argument("--site", nargs=4, type=float, required=True, metavar=("X0", "X1", "Y0", "Y1"))
    ap.add_argument("--before-x", type=float, default=None, help="states with x below this (and outside the "
                    "site) form the 'before' group")
    ap.add_argument("--out", default=None, help="JSON file for the result")
    args = ap.parse_args(argv)
    data = json.loads(Path(args.fidelity).read_text())
    routes = data.get("ranking", data)
    if args.route not in routes:
        print(f"no route {args.route!r} in {args.fidelity}; it has: {', '.join(sorted(routes))}", file=sys.stderr)
        return 2
    result = split_states(routes[args.route], args.site, args.before_x)
    print(markdown(result))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
