"""Physical-future prediction offline (the paper's Fig. 3): how well a model's own rollout predicts what the robot
will feel, per lead time, inside the supervision horizon H_p and beyond it.

``physical_future`` runs the planner's rollout (no dropout, no teacher forcing) on held-out batches and scores,
per lead time (seconds from the present to the predicted frame, pooled over the step durations that reach it) and
per (step duration, horizon step):

* R^2 of each predicted physical channel (roughness, angular instability, slip, slope; legged: foot slip, cost
  of transport) against the recorded one, over the real (``valid``) steps;
* the failure-risk AUC of the predicted logit against the recorded hazard labels.

R^2 is 1 - SS_res / SS_tot with SS_tot about the mean of the scored targets, so predicting that mean scores 0.
A lead time with fewer than ``MIN_SAMPLES`` real steps (or with one label class, for the AUC) scores None.
The rollout may run past the training horizon H (``horizon`` here): the model's parameters do not depend on H.
``dataset_physical`` does it for a trained checkpoint on its dataset's validation split; ``summarize_groups``
gives mean and std over checkpoints of one variant (the paper's three seeds), ``compare_seeds`` checks the
paper's claim per seed (Feel-WM above Feel-WM w/o proprio at every lead time).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import checkpoint, config, train
from feelwm_jax.batch import Batch
from feelwm_jax.data.dataset import load_manifest
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.stats import r2_score, roc_auc

MIN_SAMPLES = 8  # fewer real steps at a lead time than this: no R^2 / AUC there


def _rollout_fn(cfg: config.Config):
    def fwd(params, batch: Batch):
        return train.batched_forward(params, cfg, batch, jnp.zeros((batch.tokens.shape[0],), bool), None)

    return jax.jit(fwd)


def collect(params, cfg: config.Config, batches: Iterable[Batch]) -> dict[str, np.ndarray]:
    """The rollout's physical predictions on ``batches``, flattened over samples: pred / target [S, H, P],
    logit / label / valid / lead_s [S, H], dt [S]."""
    if not cfg.model.physical_heads:
        raise ValueError("this model has no physical heads (the visual-only variant): nothing to score")
    t = cfg.model.context_frames
    fwd = _rollout_fn(cfg)
    parts: dict[str, list] = {k: [] for k in ("pred", "target", "logit", "label", "valid", "lead_s", "dt")}
    for batch in batches:
        out = fwd(params, batch)
        steps = np.asarray(batch.actions[:, t - 1:, 3], np.float64)
        parts["pred"].append(np.asarray(out.proprio))
        parts["target"].append(np.asarray(batch.targets))
        parts["logit"].append(np.asarray(out.risk_logit))
        parts["label"].append(np.asarray(batch.labels))
        parts["valid"].append(np.asarray(batch.valid) > 0)
        parts["lead_s"].append(np.round(np.cumsum(steps, -1), 3))
        parts["dt"].append(np.round(steps[:, 0], 3))
    if not parts["pred"]:
        raise ValueError("no held-out batches")
    return {k: np.concatenate(v) for k, v in parts.items()}


def _score(pred, target, logit, label, names) -> dict:
    """R^2 per channel and the risk AUC over the given real steps (None where too few)."""
    n = len(label)
    out = {"samples": int(n), "unsafe": int(label.sum())}
    if n < MIN_SAMPLES:
        return {**out, "r2": dict.fromkeys(names), "r2_mean": None, "auc": None}
    r2 = r2_score(target, pred, axis=0)
    spread = np.std(target, axis=0) > 1e-9
    r2 = {name: float(v) if ok else None for name, v, ok in zip(names, r2, spread, strict=True)}
    vals = [v for v in r2.values() if v is not None]
    auc = roc_auc(label > 0.5, logit)
    return {**out, "r2": r2, "r2_mean": float(np.mean(vals)) if vals else None,
            "auc": float(auc) if np.isfinite(auc) else None}


def physical_scores(rows: dict[str, np.ndarray], names, supervision_s: float) -> dict:
    """Scores of ``collect``'s rows (see the module doc): "by_lead" (lead time -> scores, ascending),
    "within" / "beyond" (pooled over the real steps with lead <= / > ``supervision_s``) and "per_dt"."""
    names = list(names)
    if rows["pred"].shape[-1] != len(names):
        raise ValueError(f"{len(names)} channel names for {rows['pred'].shape[-1]} predicted channels")
    valid = rows["valid"]

    def scored(mask):
        m = valid & mask
        return _score(rows["pred"][m], rows["target"][m], rows["logit"][m], rows["label"][m], names)

    leads = np.unique(rows["lead_s"][valid])
    by_lead = {f"{lead:g}": scored(rows["lead_s"] == lead) for lead in leads}
    per_dt = {}
    for dt in np.unique(rows["dt"]):
        in_dt = np.broadcast_to((rows["dt"] == dt)[:, None], valid.shape)
        h = valid.shape[1]
        per_dt[f"{dt:g}"] = [scored(in_dt & (np.arange(h) == j)[None]) for j in range(h)]
    return {"channels": names, "supervision_horizon_s": supervision_s, "by_lead": by_lead,
            "within": scored(rows["lead_s"] <= supervision_s + 1e-6),
            "beyond": scored(rows["lead_s"] > supervision_s + 1e-6), "per_dt": per_dt}


def physical_future(params, cfg: config.Config, batches: Iterable[Batch], names) -> dict:
    """``physical_scores`` of ``params``' rollout on ``batches`` (``cfg.model.horizon`` steps)."""
    return physical_scores(collect(params, cfg, batches), names, cfg.train.physical_horizon_s)


def dataset_physical(model, horizon: int | None = None, batches: int = 32, batch_size: int = 16,
                     seed: int = 0) -> dict:
    """``physical_future`` of a loaded model (``eval.models.load_model``) on its dataset's validation split,
    rolled out ``horizon`` steps (default: the training horizon). The batches depend only on the dataset,
    ``seed``, the context length and ``horizon``, so models compared in one call see the same samples."""

    mcfg = model.model_cfg if horizon is None else dataclasses.replace(model.model_cfg, horizon=int(horizon))
    if mcfg.horizon < 1:
        raise ValueError(f"the rollout horizon must be >= 1 step, got {mcfg.horizon}")
    trained = checkpoint.load_config(model.checkpoint)  # its H_p and seed
    cfg = dataclasses.replace(trained, model=mcfg)
    src = DatasetSource(model.dataset, mcfg, batch_size, seed=seed, prefetch=0)
    if not src.anchors("val"):
        raise ValueError(f"{model.dataset}: the validation split has no usable sample; this evaluation needs "
                         "held-out episodes (rebuild the dataset with a validation fraction)")
    names = load_manifest(model.dataset)["target_names"]
    result = physical_future(model.params, cfg, (src.batch(i, stream=1) for i in range(batches)), names)
    return {**result, "horizon_steps": mcfg.horizon, "trained_horizon_steps": model.model_cfg.horizon,
            "variant": mcfg.variant, "train_seed": trained.train.seed, "checkpoint": str(model.checkpoint),
            "dataset": str(model.dataset), "batches": batches, "batch_size": batch_size, "sample_seed": seed}


def summarize_groups(results: dict[str, dict], groups: dict[str, list[str]]) -> dict:
    """Per group (variant -> names of its checkpoints in ``results``): mean and std over the checkpoints of the
    mean R^2, each channel's R^2 and the AUC at each lead time, and of the pooled within / beyond scores."""

    def stats(values):
        v = [x for x in values if x is not None]
        return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v)) if v else None, "n": len(v)}

    def fields(scores: list[dict]) -> dict:
        chans = scores[0]["r2"].keys()
        return {"r2_mean": stats([s["r2_mean"] for s in scores]), "auc": stats([s["auc"] for s in scores]),
                "r2": {c: stats([s["r2"][c] for s in scores]) for c in chans}}

    out = {}
    for group, members in groups.items():
        rs = [results[m] for m in members]
        leads = sorted(set.intersection(*(set(r["by_lead"]) for r in rs)), key=float)
        out[group] = {"checkpoints": list(members),
                      "by_lead": {lead: fields([r["by_lead"][lead] for r in rs]) for lead in leads},
                      "within": fields([r["within"] for r in rs]), "beyond": fields([r["beyond"] for r in rs])}
    return out


def compare_seeds(results: dict[str, dict], better: str = "full", than: str = "noprop") -> dict | None:
    """The paper's Fig. 3 claim checked per seed: checkpoints of variant ``better`` and ``than`` paired by their
    training seed; per pair and lead time (the leads both score), ``better``'s mean R^2 and AUC minus ``than``'s.
    "holds" is true when ``better`` is above at every lead on every paired seed, for R^2 and for AUC alike
    (a lead either side cannot score counts as not above). None when no seed has exactly one checkpoint of each."""

    def by_seed(variant):
        found: dict[int, list] = {}
        for name, r in results.items():
            if r["variant"] == variant:
                found.setdefault(r["train_seed"], []).append((name, r))
        return found

    a, b = by_seed(better), by_seed(than)
    both = set(a) & set(b)
    # a seed with two checkpoints of one variant (say two step counts) has no single partner: named, not paired
    ambiguous = sorted(s for s in both if len(a[s]) > 1 or len(b[s]) > 1)
    seeds = sorted(both - set(ambiguous))
    if not seeds:
        return None

    def diff(x, y):
        return None if x is None or y is None else float(x - y)

    pairs = []
    for seed in seeds:
        ((name_a, ra),), ((name_b, rb),) = a[seed], b[seed]
        leads = sorted(set(ra["by_lead"]) & set(rb["by_lead"]), key=float)
        rows = {lead: {k: diff(ra["by_lead"][lead][k], rb["by_lead"][lead][k]) for k in ("r2_mean", "auc")}
                for lead in leads}
        not_above = {k: [lead for lead, d in rows.items() if d[k] is None or d[k] <= 0] for k in ("r2_mean", "auc")}
        pairs.append({"seed": seed, "better": name_a, "than": name_b, "leads": len(leads), "by_lead": rows,
                      "above": {k: len(leads) - len(v) for k, v in not_above.items()}, "not_above": not_above,
                      "within": {k: diff(ra["within"][k], rb["within"][k]) for k in ("r2_mean", "auc")},
                      "beyond": {k: diff(ra["beyond"][k], rb["beyond"][k]) for k in ("r2_mean", "auc")}})
    holds = all(p["leads"] > 0 and not p["not_above"]["r2_mean"] and not p["not_above"]["auc"] for p in pairs)
    return {"better": better, "than": than, "seeds": seeds, "ambiguous_seeds": ambiguous, "pairs": pairs,
            "holds": holds}


# ----------------------------------------------------------------------------------------------
# ``feelwm eval physical``: several checkpoints, grouped by variant, written to a folder


def evaluate_physical(models: dict, out, horizon: int | None = None, batches: int = 32, batch_size: int = 16,
                      seed: int = 0, log=print) -> dict:
    """``dataset_physical`` for ``models`` (name -> ``eval.models.LoadedModel``) on the same held-out samples,
    grouped by variant (mean +- std over the checkpoints of each: seeds). Writes ``out/physical.json`` (after each
    checkpoint: a crash keeps what was measured), ``out/physical_future.png`` and ``out/physical.md``."""
    import json
    from pathlib import Path

    if not models:
        raise ValueError("no checkpoint to evaluate")
    first = next(iter(models.values()))
    for name, m in models.items():
        if Path(m.dataset).resolve() != Path(first.dataset).resolve():
            raise ValueError(f"{name} was trained on {m.dataset}, {next(iter(models))} on {first.dataset}: the "
                             "curves compare models on one dataset's validation split; evaluate them apart")
        if m.model_cfg.context_frames != first.model_cfg.context_frames:
            raise ValueError(f"{name} takes {m.model_cfg.context_frames} context frames, the first checkpoint "
                             f"{first.model_cfg.context_frames}: they would not see the same samples")
        if not m.model_cfg.physical_heads:
            raise ValueError(f"{name} is the visual-only variant: it predicts no physical future (no heads)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {"dataset": str(first.dataset), "checkpoints": {}, "groups": {}}

    def write():
        tmp = out / "physical.json.partial"
        tmp.write_text(json.dumps(result, indent=2))
        tmp.replace(out / "physical.json")

    for name, m in models.items():
        log(f"[physical] {name}: {batches} held-out batches of {batch_size}, "
            f"{horizon or m.model_cfg.horizon} rollout steps")
        result["checkpoints"][name] = dataset_physical(m, horizon, batches, batch_size, seed)
        write()
    groups: dict[str, list[str]] = {}
    for name, r in result["checkpoints"].items():
        groups.setdefault(r["variant"], []).append(name)
    result["groups"] = summarize_groups(result["checkpoints"], groups)
    result["seed_comparison"] = compare_seeds(result["checkpoints"])
    write()
    plot_physical(result, out / "physical_future.png")
    (out / "physical.md").write_text(table_markdown(result))
    return result


def _fmt(s: dict) -> str:
    if s["mean"] is None:
        return "-"
    return f"{s['mean']:.3f}" + (f" +- {s['std']:.3f}" if s["n"] > 1 else "")


def table_markdown(result: dict) -> str:
    """Per variant: mean R^2 and AUC within and beyond H_p (mean +- std over its checkpoints)."""
    hp = next(iter(result["checkpoints"].values()))["supervision_horizon_s"]
    lines = [f"| variant | checkpoints | R^2 (lead <= {hp:g} s) | R^2 (> {hp:g} s) | AUC (<= {hp:g} s) | "
             f"AUC (> {hp:g} s) |", "|---|---|---|---|---|---|"]
    for variant, g in result["groups"].items():
        w, b = g["within"], g["beyond"]
        lines.append(f"| {variant} | {len(g['checkpoints'])} | {_fmt(w['r2_mean'])} | {_fmt(b['r2_mean'])} | "
                     f"{_fmt(w['auc'])} | {_fmt(b['auc'])} |")
    cmp = result.get("seed_comparison")
    if cmp:
        lines += ["", f"{cmp['better']} minus {cmp['than']}, paired by training seed (above: lead times where "
                  f"{cmp['better']} is higher):", "",
                  f"| seed | R^2 (<= {hp:g} s) | R^2 (> {hp:g} s) | AUC (<= {hp:g} s) | AUC (> {hp:g} s) | "
                  "R^2 above | AUC above | leads not above (R^2; AUC) |", "|---|---|---|---|---|---|---|---|"]
        for p in cmp["pairs"]:
            d = [("-" if v is None else f"{v:+.3f}") for v in (p["within"]["r2_mean"], p["beyond"]["r2_mean"],
                                                               p["within"]["auc"], p["beyond"]["auc"])]
            miss = "; ".join(" ".join(f"{x} s" for x in p["not_above"][k]) or "none" for k in ("r2_mean", "auc"))
            lines.append(f"| {p['seed']} | {' | '.join(d)} | {p['above']['r2_mean']}/{p['leads']} | "
                         f"{p['above']['auc']}/{p['leads']} | {miss} |")
        lines += ["", f"Claim ({cmp['better']} above {cmp['than']} in R^2 and AUC at every lead time on every seed): "
                  + ("holds" if cmp["holds"] else "does not hold")]
    return "\n".join(lines) + "\n"


def plot_physical(result: dict, path):
    """The paper's Fig. 3: R^2 (mean over channels, then each channel) and failure AUC vs lead time, one line per
    variant (mean over its checkpoints, +- std shaded), H_p dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = result["groups"]
    channels = list(next(iter(result["checkpoints"].values()))["channels"])
    hp = next(iter(result["checkpoints"].values()))["supervision_horizon_s"]
    panels = [("R^2, mean over channels", lambda f: f["r2_mean"])]
    panels += [(f"R^2, {c}", lambda f, c=c: f["r2"][c]) for c in channels]
    panels += [("failure-risk AUC", lambda f: f["auc"])]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.2), dpi=110, squeeze=False)
    for ax, (title, pick) in zip(axes[0], panels, strict=True):
        for i, (variant, g) in enumerate(groups.items()):
            leads = np.asarray([float(k) for k in g["by_lead"]])
            stats = [pick(f) for f in g["by_lead"].values()]
            mean = np.asarray([np.nan if s["mean"] is None else s["mean"] for s in stats])
            std = np.asarray([np.nan if s["std"] is None else s["std"] for s in stats])
            ax.plot(leads, mean, "o-", ms=3, color=f"C{i}", label=f"{variant} (n={len(g['checkpoints'])})")
            ax.fill_between(leads, mean - std, mean + std, color=f"C{i}", alpha=0.2)
        ax.axvline(hp, color="k", ls="--", lw=1)
        ax.set(title=title, xlabel="lead time (s)", xscale="log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
