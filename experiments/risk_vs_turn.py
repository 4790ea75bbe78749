"""Does a model's predicted risk single out the candidates that fail, or just the ones that turn one way?

Reads the per-candidate arrays ``feelwm eval fidelity`` writes (``OUT/ranking_ROUTE.npz``: every scored
state's candidates, their physics failure, total heading change and each model's per-step risk). For each
state that holds failing and safe candidates, per model: the AUC of the score's r_fail (mean over the
rollout) for failing vs safe, and the AUC a pure heading prior would get (left turn = risky: the heading
change itself as the score). Over all states: Spearman(predicted risk, heading change), > 0 when the risk
rises with left turns. A risk head that has learned a heading prior rather than the hazard gets about the
prior's AUC and inverts where the hazard lies on the other side (``corr_with_turn_prior``: the correlation,
over the mixed states, of its per-state AUC with the prior's). ``--plot`` draws the named states' candidates:
heading change against predicted risk, failing ones marked.

    python experiments/risk_vs_turn.py --ranking runs/fid_hill_late5/ranking_hill-from-goal1.npz \
        --plot 24 31 37 --out runs/fid_hill_late5/risk_vs_turn.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def risk_vs_turn(arrays) -> dict:
    """Per model and per mixed state, the risk AUC against the heading prior's (see the module text)."""
    from feelwm_jax.stats import roc_auc, spearman

    failed, turn = np.asarray(arrays["failed"], bool), np.asarray(arrays["turn"], np.float64)
    mixed = [s for s in range(len(failed)) if 0 < failed[s].sum() < failed[s].size]
    prior = [float(roc_auc(failed[s], turn[s])) for s in mixed]
    out = {"states": int(len(failed)), "mixed_states": mixed, "turn_prior_auc": prior,
           "turn_prior_auc_mean": float(np.mean(prior)) if prior else None,
           "failing_turn_minus_safe": [float(turn[s][failed[s]].mean() - turn[s][~failed[s]].mean()) for s in mixed],
           "models": {}}
    for i, name in enumerate(np.asarray(arrays["names"]).tolist()):
        if f"risk_steps_{i}" not in arrays:
            continue
        risk = np.asarray(arrays[f"risk_steps_{i}"], np.float64).mean(-1)
        rho = np.array([spearman(r, t) for r, t in zip(risk, turn, strict=True)])
        auc = [float(roc_auc(failed[s], risk[s])) for s in mixed]
        varied = len(mixed) > 2 and np.std(auc) > 0 and np.std(prior) > 0
        corr = float(np.corrcoef(auc, prior)[0, 1]) if varied else None
        out["models"][name] = {"risk_auc_per_state": auc, "risk_auc_within_state": float(np.mean(auc)) if auc else None,
                               "spearman_risk_turn_mean": float(np.nanmean(rho)),
                               "states_risk_rises_left": int(np.sum(rho > 0)), "corr_with_turn_prior": corr}
    return out


def plot(arrays, states, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for i, n in enumerate(np.asarray(arrays["names"]).tolist()) if f"risk_steps_{i}" in arrays]
    fig, axes = plt.subplots(len(names), len(states), figsize=(3.4 * len(states), 2.8 * len(names)), squeeze=False)
    poses = np.asarray(arrays["state_poses"])
    for j, s in enumerate(states):
        f, t = np.asarray(arrays["failed"][s], bool), np.asarray(arrays["turn"][s])
        for i, name in enumerate(names):
            r = np.asarray(arrays[f"risk_steps_{i}"][s]).mean(-1)
            ax = axes[i, j]
            ax.scatter(t[~f], r[~f], s=12, c="tab:green", label="safe in physics")
            ax.scatter(t[f], r[f], s=16, c="tab:red", marker="x", label="fails in physics")
            ax.set_title(f"{name}, state {s} ({poses[s, 0]:.1f}, {poses[s, 1]:.1f})", fontsize=8)
            ax.set_xlabel("heading change over the plan (rad, left > 0)", fontsize=7)
            ax.set_ylabel("predicted risk (mean)", fontsize=7)
            ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ranking", required=True, help="OUT/ranking_ROUTE.npz of feelwm eval fidelity")
    ap.add_argument("--out", help="JSON file (default: print only)")
    ap.add_argument("--plot", type=int, nargs="*", default=[], help="state indices to draw (next to --out)")
    args = ap.parse_args(argv)
    if not Path(args.ranking).is_file():
        print(f"no such file: {args.ranking}", file=sys.stderr)
        return 2
    arrays = dict(np.load(args.ranking))
    bad = [s for s in args.plot if not 0 <= s < len(arrays["failed"])]
    if bad:
        print(f"--plot states {bad} outside 0..{len(arrays['failed']) - 1}", file=sys.stderr)
        return 2
    got = risk_vs_turn(arrays)
    text = json.dumps(got, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        if args.plot:
            print(plot(arrays, args.plot, Path(args.out).with_suffix(".png")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
