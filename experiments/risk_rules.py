"""How often do the CEM's elites truly fail under each rule that combines goal similarity with predicted risk?

Reads ``OUT/ranking_ROUTE.npz`` from ``feelwm eval fidelity``: every scored state's candidates with their
true physics outcome (``failed``: the candidate, driven in the world, ended in a failure), each model's
predicted goal similarity (``similarity_i``) and per-step risk (``risk_steps_i``). Per model and rule it
picks the elites as the CEM does (the top ``elite_fraction`` of each state's pool by the rule's score) and
reports their true failure rate, over all states and over the states where some candidate fails (the only
states where a rule can matter), and the true goal similarity they give up against the goal-only pick.

Why: the planner's score is S = z(s_goal) - lambda_fail z(r_fail), with z(r_fail) dividing by
max(std, ``risk_std_floor``) (``plan.combine``). Where a model's risk ranks a pool's candidates well but
spreads less than the floor (README: hill's late-bend rock), the floor damps exactly the term that should
steer. The rules:

* ``goal_only``: z(s_goal) (lambda_fail = 0);
* ``floored``: the planner's score at ``--risk-std-floor`` (default: the planner's default);
* ``plain``: the paper's z-score (floor 0);
* ``rank``: z(s_goal) - lambda_fail z(rank of r_fail in the pool): only the risk's ordering counts.

    python experiments/risk_rules.py --ranking runs/fid_hill_bend/ranking_hill-from-goal1.npz \\
        --out runs/fid_hill_bend/risk_rules.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from goal_terms import run_on_ranking

RULES = ("goal_only", "floored", "plain", "rank")


def within_state_ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (0 = lowest) of each row of x [S, K]: ties share their mean rank."""
    order = np.argsort(x, axis=1, kind="stable")
    ranks = np.empty_like(x, dtype=np.float64)
    rows = np.arange(len(x))[:, None]
    ranks[rows, order] = np.arange(x.shape[1], dtype=np.float64)[None]
    for s in range(len(x)):  # ties: a constant pool must not rank its candidates by index
        vals, inv = np.unique(x[s], return_inverse=True)
        if len(vals) < x.shape[1]:
            ranks[s] = (np.bincount(inv, ranks[s]) / np.bincount(inv))[inv]
    return ranks


def rule_scores(rule: str, sim: np.ndarray, risk: np.ndarray, lambda_fail: float,
                risk_std_floor: float) -> np.ndarray:
    """The score [S, K] of each candidate under ``rule`` from predicted similarity and mean risk [S, K]."""
    from feelwm_jax.eval.candidate_fidelity import planner_score

    if rule == "goal_only":
        return planner_score(sim, np.zeros_like(sim), 0.0)
    if rule == "floored":
        return planner_score(sim, risk, lambda_fail, risk_std_floor)
    if rule == "plain":
        return planner_score(sim, risk, lambda_fail, 0.0)
    if rule == "rank":
        return planner_score(sim, within_state_ranks(risk), lambda_fail, 0.0)
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def elites(score: np.ndarray, elite_fraction: float) -> np.ndarray:
    """Indices [S, M] of each state's top M = round(elite_fraction K) candidates (at least one)."""
    m = max(1, int(round(elite_fraction * score.shape[1])))
    return np.argsort(-score, axis=1, kind="stable")[:, :m]


def judge_rule(score: np.ndarray, failed: np.ndarray, true_sim: np.ndarray, elite_fraction: float) -> dict:
    """The elites' true failure rate (all states; states where some candidate fails) and true similarity."""
    top = elites(score, elite_fraction)
    rows = np.arange(len(score))[:, None]
    fail, sim = failed[rows, top].astype(np.float64), true_sim[rows, top]
    risky = failed.any(1)
    return {"elite_failure_rate": float(fail.mean()),
            "elite_failure_rate_at_risky_states": float(fail[risky].mean()) if risky.any() else None,
            "elite_true_similarity": float(sim.mean())}


def risk_rules(arrays, lambda_fail: float = 1.0, risk_std_floor: float | None = None,
               elite_fraction: float = 0.1) -> dict:
    if "failed" not in arrays:
        raise ValueError("the ranking arrays lack `failed`: rerun `feelwm eval fidelity`")
    if risk_std_floor is None:
        from feelwm_jax.plan import PlannerConfig

        risk_std_floor = PlannerConfig().risk_std_floor
    failed = np.asarray(arrays["failed"], bool)
    true_sim = np.asarray(arrays["true_similarity"], np.float64)
    risky = failed.any(1)
    out = {"states": int(len(failed)), "candidates": int(failed.shape[1]), "risky_states": int(risky.sum()),
           "failure_rate": float(failed.mean()), "lambda_fail": lambda_fail, "risk_std_floor": risk_std_floor,
           "elite_fraction": elite_fraction, "models": {}}
    for i, name in enumerate(np.asarray(arrays["names"]).tolist()):
        if f"risk_steps_{i}" not in arrays:
            continue  # a goal-only model (visual-only): there is no risk to combine
        sim = np.asarray(arrays[f"similarity_{i}"], np.float64)
        risk = np.asarray(arrays[f"risk_steps_{i}"], np.float64).mean(-1)
        per = {rule: judge_rule(rule_scores(rule, sim, risk, lambda_fail, risk_std_floor), failed, true_sim,
                                elite_fraction) for rule in RULES}
        spread = risk.std(1)
        per["risk_spread_at_risky_states"] = float(spread[risky].mean()) if risky.any() else None
        per["risk_spread_elsewhere"] = float(spread[~risky].mean()) if (~risky).any() else None
        out["models"][name] = per
    if not out["models"]:
        raise ValueError("no model in the ranking arrays predicts risk (risk_steps_i)")
    return out


def _report(res: dict) -> None:
    print(f"{res['states']} states x {res['candidates']} candidates; {res['risky_states']} states where some "
          f"candidate fails; {100 * res['failure_rate']:.1f} % of candidates fail; lambda_fail "
          f"{res['lambda_fail']:g}, floor {res['risk_std_floor']:g}")
    for name, per in res["models"].items():
        print(f"{name}: risk spread at risky states {per['risk_spread_at_risky_states']}, elsewhere "
              f"{per['risk_spread_elsewhere']}")
        for rule in RULES:
            r = per[rule]
            at = r["elite_failure_rate_at_risky_states"]
            print(f"   {rule:10s} elites fail {100 * r['elite_failure_rate']:.1f} % (at risky states "
                  f"{'-' if at is None else f'{100 * at:.1f} %'}), true similarity {r['elite_true_similarity']:.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranking", required=True, help="ranking_ROUTE.npz of `feelwm eval fidelity`")
    ap.add_argument("--lambda-fail", type=float, default=1.0)
    ap.add_argument("--risk-std-floor", type=float, default=None, help="the floored rule's (default: the planner's)")
    ap.add_argument("--elite-fraction", type=float, default=0.1)
    ap.add_argument("--out", help="JSON file (default: print only)")
    args = ap.parse_args(argv)
    return run_on_ranking(args.ranking, lambda a: risk_rules(a, args.lambda_fail, args.risk_std_floor,
                                                             args.elite_fraction), _report, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
