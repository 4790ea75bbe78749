"""Which goal term ranks a world model's predicted endpoints the way the true views rank?

Reads ``OUT/ranking_ROUTE.npz`` from ``feelwm eval fidelity --save-tokens``: every scored state's candidates
with their true endpoint tokens, each model's predicted endpoint tokens and the goal tokens. The truth stays
what the closed loop is judged by (the planner's goal term on the *true* views, ``true_similarity``); each
goal term below scores the *predicted* tokens, and per model and term the script reports what decides the
CEM's pick: Spearman per state against the truth, the true similarity of the predicted elites against the
true elites' (``elite_regret``, 0 is perfect), and how far the predicted elites over-turn (``heading_bias``,
``abs_turn_of_elites`` against the true elites').

Why: a model whose predictions of large turns are blurrier than its predictions of small ones (each
prediction nearer the average view) looks closer to the goal under a distance term, so the planner prefers
turning away (README: "The full model circles before hill's goal 2"). The terms:

* ``neg_l1``, ``neg_l2``, ``cosine``: ``similarity.goal_score`` (the planner's default is neg_l1);
* ``contrast_pool``: neg_l1 to the goal minus neg_l1 to the pool's mean prediction (how much nearer the
  goal a candidate's view is than the average candidate's; a blurred view is near both);

and per model the pool's spread (each view's distance to the state's mean view), predicted over true.

    python experiments/goal_terms.py --ranking runs/fid_hill_early3/ranking_hill-to-goal1.npz \
        --out runs/fid_hill_early3/goal_terms.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

TERMS = ("neg_l1", "neg_l2", "cosine", "contrast_pool")


def score(term: str, pred: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Goal term of each candidate [S, K] from predicted endpoint tokens [S, K, N, E] and goal tokens [S, N, E]
    (higher is closer): ``similarity.goal_score`` per state for its terms, plus ``contrast_pool``."""
    import jax
    import jax.numpy as jnp

    from feelwm_jax import similarity

    if term not in TERMS:
        raise ValueError(f"goal term must be one of {TERMS}, got {term!r}")
    pred, goal = jnp.asarray(pred, jnp.float32), jnp.asarray(goal, jnp.float32)
    if term != "contrast_pool":
        return np.asarray(jax.vmap(lambda p, g: similarity.goal_score(p, g, term))(pred, goal))
    near_goal = np.asarray(jax.vmap(lambda q, g: similarity.goal_score(q, g, "neg_l1"))(pred, goal))
    return near_goal + distance_to_pool_mean(pred)


def distance_to_pool_mean(tokens: np.ndarray) -> np.ndarray:
    """Each candidate's distance (neg_l1's, on layer-normed tokens) to its state's mean view: [S, K, N, E] ->
    [S, K]. Averaged over a pool, how far apart its views are."""
    import jax.numpy as jnp

    from feelwm_jax import similarity

    p = similarity.layer_norm(jnp.asarray(tokens, jnp.float32))
    return np.asarray(jnp.mean(jnp.abs(p - p.mean(1, keepdims=True)), axis=(-2, -1)))


def pool_spread_ratio(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean over states of the predicted pool's spread over the true pool's (1: as far apart as the true
    views; the predictions of a model that collapses its endpoints toward one view sit below 1)."""
    return float(np.mean(distance_to_pool_mean(pred).mean(1) / np.maximum(distance_to_pool_mean(true).mean(1),
                                                                             1e-9)))


def judge(pred_score: np.ndarray, true_sim: np.ndarray, turn: np.ndarray, elite_fraction: float = 0.1) -> dict:
    """What the CEM would pick by ``pred_score`` [S, K], judged by ``true_sim`` [S, K]."""
    from feelwm_jax.eval.candidate_fidelity import ranking_summary

    out = ranking_summary(pred_score, true_sim, elite_fraction, turn)
    m = max(1, int(round(elite_fraction * pred_score.shape[1])))
    rows = np.arange(len(pred_score))[:, None]
    top_p, top_t = np.argsort(-pred_score, 1)[:, :m], np.argsort(-true_sim, 1)[:, :m]
    regret = true_sim[rows, top_t].mean(1) - true_sim[rows, top_p].mean(1)
    return {"spearman": out["spearman"], "elite_overlap": out["elite_overlap"],
            "elite_regret": float(regret.mean()), "elite_regret_per_state": [round(float(r), 4) for r in regret],
            "heading_bias_rad": out.get("heading_bias_rad"),
            "abs_turn_of_elites_rad": float(np.abs(turn[rows, top_p]).mean()),
            "abs_turn_of_true_elites_rad": float(np.abs(turn[rows, top_t]).mean())}


def turn_bias(pred_score: np.ndarray, true_sim: np.ndarray, turn: np.ndarray, edges=(0.0, 0.5, 1.0, 1.5)) -> dict:
    """Mean within-state z-scored (predicted - true) per |heading change| bin: > 0 where the term over-scores."""
    z = lambda x: (x - x.mean(1, keepdims=True)) / np.maximum(x.std(1, keepdims=True), 1e-9)
    bias, a = z(pred_score) - z(true_sim), np.abs(turn)
    hi = list(edges[1:]) + [np.inf]
    return {f"{lo:g}-{h:g}": (float(bias[(a >= lo) & (a < h)].mean()) if ((a >= lo) & (a < h)).any() else None)
            for lo, h in zip(edges, hi, strict=True)}


def goal_terms(arrays, terms=TERMS, elite_fraction: float = 0.1) -> dict:
    missing = [k for k in ("true_tokens", "goal_tokens", "tokens_0") if k not in arrays]
    if missing:
        raise ValueError(f"the ranking arrays lack {missing}: rerun `feelwm eval fidelity` with --save-tokens")
    true_sim, turn, goal = (np.asarray(arrays[k], np.float64) for k in ("true_similarity", "turn", "goal_tokens"))
    out = {"states": int(len(true_sim)), "candidates": int(true_sim.shape[1]), "models": {}}
    true_tok = np.asarray(arrays["true_tokens"], np.float32)
    for i, name in enumerate(np.asarray(arrays["names"]).tolist()):
        pred = np.asarray(arrays[f"tokens_{i}"], np.float32)
        out["models"][name] = {t: {**judge(s := score(t, pred, goal).astype(np.float64), true_sim, turn,
                                           elite_fraction),
                                   "z_bias_by_abs_turn": turn_bias(s, true_sim, turn)} for t in terms}
        out.setdefault("pool_spread_ratio", {})[name] = pool_spread_ratio(pred, true_tok)
    # The same terms on the true views: how the truth itself is shaped (neg_l1 reproduces true_similarity).
    out["true_views"] = {t: judge(score(t, true_tok, goal).astype(np.float64), true_sim, turn, elite_fraction)
                         for t in terms}
    return out


def run_on_ranking(ranking, analyse, report, out=None) -> int:
    """The command-line body of the scripts that read ``ranking_ROUTE.npz``: ``analyse(arrays) -> dict``
    (a ValueError is bad input), ``report(result)`` prints it, ``out`` gets it as JSON. Exit code 2 on bad
    input."""
    if not Path(ranking).is_file():
        print(f"error: no file {ranking}", file=sys.stderr)
        return 2
    try:
        res = analyse(np.load(ranking))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report(res)
    if out:
        Path(out).write_text(json.dumps(res, indent=1))
    return 0


def _report(res: dict) -> None:
    for name, per in res["models"].items():
        print(f"{name:28s} pool spread, predicted / true: {res['pool_spread_ratio'][name]:.3f}")
        for t, r in per.items():
            print(f"{name:28s} {t:14s} spearman {r['spearman']:.3f}  elite regret {r['elite_regret']:.4f}  "
                  f"|turn| elites {r['abs_turn_of_elites_rad']:.2f} (true {r['abs_turn_of_true_elites_rad']:.2f})  "
                  f"z-bias by |turn| {r['z_bias_by_abs_turn']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranking", required=True, help="ranking_ROUTE.npz of `feelwm eval fidelity --save-tokens`")
    ap.add_argument("--terms", nargs="+", default=list(TERMS), choices=TERMS)
    ap.add_argument("--out", help="JSON file (default: print only)")
    args = ap.parse_args(argv)
    return run_on_ranking(args.ranking, lambda a: goal_terms(a, args.terms), _report, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
