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

from feelwm_jax.eval.candidate_fidelity import mean_finite

sys.path.insert(0, str(Path(__file__).resolve().parent))
from failure_sites import in_box


def _per_state(summary: dict, key: str, n: int) -> np.ndarray:
    """A per-state list of fidelity.json as floats, None (a state with no spread) as NaN."""
    values = summary.get(key)
    if values is None or len(values) != n:
        raise ValueError(f"{key} holds {None if values is None else len(values)} values for {n} state poses")
    return np.array([np.nan if v is None else v for v in values], np.float64)


def split_states(route: dict, site, before_x: float | None = None) -> dict:
    """One route's entry of fidelity.json -> {"groups": {name: state indices}, "goal_index": {...}, "models":
    {model: {group: {states, spearman, heading_bias_rad, score: {...}}}}}. Groups: "all", "site" (inside the
    box x0 x1 y0 y1, edges included), "before" (x < before_x, outside the box) and "rest". Means skip the
    states without a ranking (NaN), as fidelity.json's own "spearman" does, so "all" reproduces it."""
    poses = np.asarray(route.get("state_poses") or [], np.float64)
    if not len(poses):
        raise ValueError("this fidelity.json has no state_poses (written before they were recorded); rerun "
                         "feelwm eval fidelity")
    at_site = np.array([in_box(px, py, site) for px, py in poses[:, :2]])
    before = ~at_site & (poses[:, 0] < before_x) if before_x is not None else np.zeros_like(at_site)
    masks = {"all": np.ones_like(at_site), "site": at_site, "before": before, "rest": ~at_site & ~before}

    def group(summary: dict) -> dict:
        rho = _per_state(summary, "spearman_per_state", len(poses))
        bias = _per_state(summary, "heading_bias_per_state", len(poses))
        return {g: {"spearman": mean_finite(rho[m]), "heading_bias_rad": mean_finite(bias[m])}
                for g, m in masks.items()}

    models = {}
    for name, summ in route["models"].items():
        goal, score = group(summ), group(summ["score"]) if "score" in summ else None
        models[name] = {g: {"states": int(m.sum()), **goal[g], **({"score": score[g]} if score else {})}
                        for g, m in masks.items()}
    return {"groups": {g: np.flatnonzero(m).tolist() for g, m in masks.items()},
            "goal_index": {g: sorted({int(v) for v in poses[m, 3]}) for g, m in masks.items()},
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
