"""Which horizon step's predicted goal term ranks candidates the way the true endpoint views do?

The planner scores the goal term at the rollout's endpoint (the paper's s_goal, 3.4 s out). Where a model's
endpoint predictions collapse toward the average view (README: "Hill's timeouts", the pool's predicted
views 3-4x closer together than the true ones), the earlier steps of the same rollout may still separate
the candidates. This reads ``OUT/ranking_ROUTE.npz`` of ``feelwm eval fidelity`` (``similarity_steps_i``:
each model's goal term after every horizon step, [S, K, H]) and judges, per model, each step's predicted
goal term alone and the mean over the steps from it to the endpoint, against what the closed loop is
judged by: the true endpoint similarity (``true_similarity``, the true-view oracle's score). The same per
goal image followed (``state_poses``' last column). Measures: Spearman per state, elite regret (0 is
perfect) and the |turn| of the elites (``goal_terms.judge``).

    python experiments/goal_steps.py --ranking runs/fid_hill_steps/ranking_hill-to-goal1.npz \\
        --out runs/fid_hill_steps/goal_steps.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from goal_terms import judge, run_on_ranking


def _row(score: np.ndarray, true_sim: np.ndarray, turn: np.ndarray, elite_fraction: float) -> dict:
    j = judge(score, true_sim, turn, elite_fraction)
    return {k: j[k] for k in ("spearman", "elite_regret", "abs_turn_of_elites_rad", "abs_turn_of_true_elites_rad")}


def step_scores(steps: np.ndarray, true_sim: np.ndarray, turn: np.ndarray, elite_fraction: float = 0.1) -> dict:
    """Judge steps [S, K, H] per horizon step: {"step": [row per k], "mean_from": [row per k]} where row k
    scores by step k's goal term / the mean of steps k..H-1 (k counted from 1; the last "step" row is the
    planner's endpoint term, equal to the first "mean_from" row's last)."""
    if steps.ndim != 3 or steps.shape[:2] != true_sim.shape:
        raise ValueError(f"per-step similarity {steps.shape} does not match the candidates {true_sim.shape}")
    h = steps.shape[-1]
    return {"step": [_row(steps[..., k], true_sim, turn, elite_fraction) for k in range(h)],
            "mean_from": [_row(steps[..., k:].mean(-1), true_sim, turn, elite_fraction) for k in range(h)]}


def goal_steps(arrays, elite_fraction: float = 0.1) -> dict:
    if "similarity_steps_0" not in arrays:
        raise ValueError("the ranking arrays lack similarity_steps_0: rerun `feelwm eval fidelity` (since "
                         "2026-12-24 it writes the goal term of every horizon step)")
    true_sim, turn = np.asarray(arrays["true_similarity"], np.float64), np.asarray(arrays["turn"], np.float64)
    goal_of = np.asarray(arrays["state_poses"])[:, -1].astype(int)
    out = {"states": int(len(true_sim)), "candidates": int(true_sim.shape[1]), "models": {}}
    for i, name in enumerate(np.asarray(arrays["names"]).tolist()):
        steps = np.asarray(arrays[f"similarity_steps_{i}"], np.float64)
        per_goal = {}
        for g in np.unique(goal_of):
            m = goal_of == g
            per_goal[str(g)] = {"states": int(m.sum()), **step_scores(steps[m], true_sim[m], turn[m], elite_fraction)}
        out["models"][name] = {"all": step_scores(steps, true_sim, turn, elite_fraction), "per_goal": per_goal}
    return out


def _report(res: dict) -> None:
    for name, per in res["models"].items():
        for part, r in [("all", per["all"])] + [(f"goal {g} ({v['states']} states)", v)
                                                  for g, v in per["per_goal"].items()]:
            print(f"{name} [{part}]  step k: spearman / elite regret (k = 1..H); mean of steps k..H: the same")
            for k, (a, b) in enumerate(zip(r["step"], r["mean_from"], strict=True), 1):
                print(f"   k={k}: {a['spearman']:.3f} / {a['elite_regret']:.4f}    mean from k: "
                      f"{b['spearman']:.3f} / {b['elite_regret']:.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranking", required=True, help="ranking_ROUTE.npz of `feelwm eval fidelity`")
    ap.add_argument("--out", help="JSON file (default: print only)")
    args = ap.parse_args(argv)
    return run_on_ranking(args.ranking, goal_steps, _report, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
