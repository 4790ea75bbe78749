"""``feelwm eval fidelity``: both halves of the fidelity benchmark for trained checkpoints, written to a folder.

* offline (``eval.fidelity.dataset_fidelity``): held-out loss per horizon step vs the copy baseline, the
  action-shuffle gap, the failure AUC, per checkpoint on its dataset's validation split;
* candidate ranking (``eval.candidate_fidelity``): predicted vs true endpoint goal similarity and predicted
  risk vs physics, per route, for all checkpoints on the same states and candidates.

``OUT/fidelity.json`` holds every number (rewritten after each stage: a crash keeps what was measured),
``OUT/fidelity_loss.png`` the per-step curves, ``OUT/fidelity_ranking.png`` the per-route Spearman and
``OUT/fidelity_arcs.png`` the arc sweep (similarity vs yaw rate, predicted and true, driving and start states),
``OUT/ranking_ROUTE.npz`` the ranking's per-candidate arrays.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from feelwm_jax import plan as plan_mod
from feelwm_jax.eval import say
from feelwm_jax.eval.candidate_fidelity import CandidateFidelityConfig, candidate_fidelity
from feelwm_jax.eval.fidelity import dataset_fidelity
from feelwm_jax.eval.goals import GOAL_SPACING_M, load_or_record_goals
from feelwm_jax.eval.pipeline import shared_encoder
from feelwm_jax.sim.env import EnvConfig
from feelwm_jax.sim.routes import as_route

TARGETS = {"copy_ratio_at_1s": 0.7, "shuffle_gap": 0.2, "spearman": 0.6, "risk_auc": 0.75}  # issue 13


def _write(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_loss(offline: dict, path) -> Path:
    """Per step duration: model, shuffled-action and copy-baseline loss per horizon step, every checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dts = sorted({dt for r in offline.values() for dt in r["per_dt"]}, key=float)
    fig, axes = plt.subplots(1, len(dts), figsize=(4 * len(dts), 3.4), dpi=110, squeeze=False)
    for ax, dt in zip(axes[0], dts, strict=True):
        for i, (name, r) in enumerate(offline.items()):
            c = r["per_dt"].get(dt)
            if c is None:
                continue
            h = np.arange(1, len(c["loss"]) + 1)
            f = lambda v: np.asarray([np.nan if x is None else x for x in v], float)
            ax.plot(h, f(c["loss"]), color=f"C{i}", label=f"{name}")
            ax.plot(h, f(c["loss_shuffled"]), color=f"C{i}", ls=":", label=f"{name}, shuffled actions")
            if i == 0:
                ax.plot(h, f(c["loss_copy"]), color="k", ls="--", label="copy last frame")
        ax.set(title=f"step {dt} s", xlabel="horizon step", ylabel="held-out visual loss")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _save(fig, path)


def plot_ranking(ranking: dict, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    routes = list(ranking)
    names = list(next(iter(ranking.values()))["models"]) if routes else []
    fig, ax = plt.subplots(figsize=(1.6 + 1.8 * len(routes), 3.4), dpi=110)
    width = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        vals = [ranking[r]["models"][name]["spearman"] or 0.0 for r in routes]
        ax.bar(np.arange(len(routes)) + i * width, vals, width, label=name)
    ax.axhline(TARGETS["spearman"], color="k", ls="--", lw=1, label="target")
    ax.set_xticks(np.arange(len(routes)) + 0.4 - width / 2, routes)
    ax.set(ylabel="Spearman, predicted vs true\nendpoint goal similarity", ylim=(-0.2, 1.0))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_arcs(ranking: dict, path) -> Path:
    """Per route: mean z-scored similarity over the arc sweep vs yaw rate, true (black) and per model, on the
    driving states (solid) and the episode's first state (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    routes = list(ranking)
    fig, axes = plt.subplots(1, len(routes), figsize=(4.2 * len(routes), 3.4), dpi=110, squeeze=False)
    for ax, route in zip(axes[0], routes, strict=True):
        for i, (name, m) in enumerate(ranking[route]["models"].items()):
            for arcs, ls, tag in ((m["arcs"], "-", "driving"), (m.get("start", {}).get("arcs"), "--", "start")):
                if arcs is None:
                    continue
                if i == 0:
                    ax.plot(arcs["yaw_rates"], arcs["curve_true_z"], color="k", ls=ls, label=f"true views, {tag}")
                ax.plot(arcs["yaw_rates"], arcs["curve_pred_z"], color=f"C{i}", ls=ls, label=f"{name}, {tag}")
        ax.set(title=route, xlabel="yaw rate of the arc (rad/s, left > 0)",
               ylabel="goal similarity (z, mean over states)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    return _save(fig, path)


def targets_met(offline: dict, ranking: dict) -> dict:
    """Each fidelity target of issue 13 per checkpoint: (value, met) (None where it does not apply)."""
    out = {}
    for name, r in offline.items():
        gap = r["visual_shuffled"] / r["visual"] - 1.0
        rhos = [ranking[route]["models"][name]["spearman"] for route in ranking]
        aucs = [ranking[route]["models"][name]["risk_auc"] for route in ranking]
        worst_rho = min((x for x in rhos if x is not None), default=None)
        aucs = [a for a in aucs if a is not None]
        out[name] = {
            "copy_ratio_at_1s": (r["copy_ratio_at_1s"], r["copy_ratio_at_1s"] is not None
                                 and r["copy_ratio_at_1s"] <= TARGETS["copy_ratio_at_1s"]),
            "shuffle_gap": (gap, gap >= TARGETS["shuffle_gap"]),
            "spearman_worst_route": (worst_rho, worst_rho is not None and worst_rho >= TARGETS["spearman"]),
            "risk_auc_mean": (float(np.mean(aucs)) if aucs else None,
                              bool(aucs) and float(np.mean(aucs)) >= TARGETS["risk_auc"]),
        }
    return out


def evaluate_fidelity(models: dict, routes, out, pcfg: plan_mod.PlannerConfig, ranking_cfg=None, batches: int = 16,
                      batch_size: int = 16, goals_dir=None, goal_spacing_m: float | None = None, seed: int = 0,
                      robot: str = "husky", log=say) -> dict:
    """Both fidelity halves for ``models`` (name -> ``eval.models.LoadedModel``, sharing one encoder and proprio
    statistics, trained on ``robot``: the ranking half records the goals and drives the candidates with it);
    writes ``out``; returns the JSON dict."""

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    encoder, stats = shared_encoder(models, robot)
    env_cfg = EnvConfig(robot=robot)
    ranking_cfg = ranking_cfg or CandidateFidelityConfig()
    result = {"checkpoints": {n: str(m.checkpoint) for n, m in models.items()},
              "datasets": {n: str(m.dataset) for n, m in models.items()}, "encoder": encoder.spec.name, "robot": robot,
              "planner": {"candidates": pcfg.num_candidates, "step_durations_s": list(pcfg.step_durations_s),
                          "prior_mean": list(pcfg.prior_mean), "prior_std": list(pcfg.prior_std),
                          "noise_correlation_s": pcfg.noise_correlation_s, "goal_objective": pcfg.goal_objective},
              "ranking_config": {k: getattr(ranking_cfg, k) for k in ranking_cfg.__dataclass_fields__},
              "targets": TARGETS, "offline": {}, "ranking": {}}
    t0 = time.perf_counter()
    for name, m in models.items():
        log(f"[fidelity] offline: {name} on {batches} held-out batches of {batch_size}")
        result["offline"][name] = dataset_fidelity(m, batches, batch_size, seed)
        _write(out / "fidelity.json", result)
    plot_loss(result["offline"], out / "fidelity_loss.png")
    routes = [as_route(r) for r in routes]
    goals = load_or_record_goals(goals_dir or out / "goals", routes, goal_spacing_m or GOAL_SPACING_M,
                                 env_cfg=env_cfg, log=log)
    for r in routes:
        got = candidate_fidelity({n: (m.params, m.model_cfg) for n, m in models.items()}, [r], goals, encoder,
                                 stats, pcfg, ranking_cfg, env_cfg=env_cfg, log=log, arrays_out=out)
        result["ranking"].update(got)
        _write(out / "fidelity.json", result)
    if result["ranking"]:
        plot_ranking(result["ranking"], out / "fidelity_ranking.png")
        plot_arcs(result["ranking"], out / "fidelity_arcs.png")
    result["targets_met"] = targets_met(result["offline"], result["ranking"])
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    _write(out / "fidelity.json", result)
    return result
