"""World-model fidelity, offline: does a trained model predict what its actions do?

``offline_fidelity`` measures a model on held-out batches (the second link of the planning chain):

* the visual loss and the mean per-patch cosine per horizon step, against the copy-the-last-frame baseline
  (a ratio below 1 means the model predicts change, not just persistence), split by the samples' step
  duration;
* the action-shuffle gap: the same loss with each sample's future actions (the ones a planner chooses)
  taken from another sample of the batch: a model that uses its actions gets clearly worse;
* the failure-risk AUC of its rollout.

``synthetic_fidelity`` trains one variant on the synthetic source (``feelwm_jax.data.synthetic``: tokens that
depend only on the actions, failures and physical targets visible only through proprioception) and measures it
so, with the physical future of the same rollouts (``eval.physical``).
``dataset_fidelity`` does it for a checkpoint on a dataset's validation split. The candidate-ranking half
(predicted vs true endpoint goal similarity, predicted risk vs physics) is ``eval.candidate_fidelity``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import config, train
from feelwm_jax.batch import Batch
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.data.synthetic import SyntheticSource
from feelwm_jax.eval.physical import physical_future
from feelwm_jax.losses import pos_weight_from_frequency, visual_terms
from feelwm_jax.stats import roc_auc


@jax.jit
def _per_step(pred, target, cosine_weight):
    """Per sample and step [B, H]: the training's visual loss and the mean per-patch cosine."""
    loss, cos = visual_terms(pred, target, cosine_weight)
    return jnp.mean(loss, -1), jnp.mean(cos, -1)


class _Sums:
    """Running masked sums per (step duration, horizon step) of named [B, H] values."""

    def __init__(self):
        self.sums: dict[tuple[str, float], np.ndarray] = {}
        self.counts: dict[float, np.ndarray] = {}

    def add(self, dts: np.ndarray, valid: np.ndarray, **values) -> None:
        for dt in np.unique(dts):
            rows = dts == dt
            w = valid[rows]
            self.counts[float(dt)] = self.counts.get(float(dt), 0) + w.sum(0)
            for name, v in values.items():
                key = (name, float(dt))
                self.sums[key] = self.sums.get(key, 0) + (np.asarray(v)[rows] * w).sum(0)

    def mean(self, name: str, dt: float | None = None) -> np.ndarray:
        """Per horizon step [H] for one step duration, or pooled over all (NaN where no sample is valid)."""
        dts = [dt] if dt is not None else sorted(self.counts)
        s = sum(self.sums[(name, d)] for d in dts)
        n = sum(self.counts[d] for d in dts)
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def offline_fidelity(params, cfg: config.Config, batches: Iterable[Batch], pos_weight: float = 1.0) -> dict:
    """Fidelity of ``params`` on held-out ``batches`` (see the module doc). Returns a JSON-ready dict: pooled
    "visual" / "visual_shuffled" / "ratio" (shuffled over true), "copy" and "copy_ratio" (model over copy),
    "auc" (None without a risk head or with one class), and per step duration the per-step curves."""
    t, w = cfg.model.context_frames, cfg.train.cosine_weight
    eval_step = train.make_eval_step(cfg)
    sums, labels, scores = _Sums(), [], []
    for batch in batches:
        b = batch.tokens.shape[0]
        if b < 2:
            raise ValueError("the action-shuffle gap needs batches of at least 2 samples")
        _, out = eval_step(params, batch, pos_weight)
        future = batch.actions[:, t - 1:]
        other = np.roll(np.arange(b), 1)  # every sample drives with its neighbour's future actions
        shuffled = batch._replace(actions=np.concatenate([batch.actions[:, :t - 1], np.asarray(future)[other]], 1))
        _, out_s = eval_step(params, shuffled, pos_weight)
        target = batch.tokens[:, t:]
        copy = jnp.broadcast_to(batch.tokens[:, t - 1:t], target.shape)
        loss, cos = _per_step(out.tokens, target, w)
        loss_s, _ = _per_step(out_s.tokens, target, w)
        loss_c, cos_c = _per_step(copy, target, w)
        valid = np.asarray(batch.valid)
        sums.add(np.round(np.asarray(batch.actions[:, t - 1, 3]), 3), valid, loss=loss, loss_shuffled=loss_s,
                 loss_copy=loss_c, cosine=cos, cosine_copy=cos_c)
        if out.risk_logit is not None:
            keep = valid > 0
            labels.append(np.asarray(batch.labels)[keep])
            scores.append(np.asarray(out.risk_logit)[keep])
    if not sums.counts:
        raise ValueError("no held-out batches")
    pooled = {k: float(np.nanmean(sums.mean(k))) for k in ("loss", "loss_shuffled", "loss_copy")}
    per_dt = {}
    for dt in sorted(sums.counts):
        curves = {k: sums.mean(k, dt) for k in ("loss", "loss_shuffled", "loss_copy", "cosine", "cosine_copy")}
        per_dt[f"{dt:g}"] = {**{k: _floats(v) for k, v in curves.items()},
                             "copy_ratio": _floats(curves["loss"] / curves["loss_copy"]),
                             "shuffle_ratio": _floats(curves["loss_shuffled"] / curves["loss"]),
                             "samples_per_step": [int(n) for n in sums.counts[dt]]}
    lab = np.concatenate(labels) if labels else np.zeros(0)
    auc = roc_auc(lab, np.concatenate(scores)) if labels else float("nan")
    return {"visual": pooled["loss"], "visual_shuffled": pooled["loss_shuffled"], "copy": pooled["loss_copy"],
            "ratio": pooled["loss_shuffled"] / pooled["loss"], "copy_ratio": pooled["loss"] / pooled["loss_copy"],
            "copy_ratio_at_1s": _ratio_at(sums, 1.0),
            "auc": None if not np.isfinite(auc) else auc,
            "auc_counts": {"unsafe": int(lab.sum()), "safe": int((lab == 0).sum())} if labels else None,
            "per_dt": per_dt}


def _ratio_at(sums: _Sums, seconds: float) -> float | None:
    """Model over copy loss pooled over the (step duration, step) pairs that end ``seconds`` after the present."""
    num = den = 0.0
    for dt, n in sums.counts.items():
        h = int(round(seconds / dt)) - 1
        if abs((h + 1) * dt - seconds) < 1e-6 and 0 <= h < len(n) and n[h] > 0:
            num += float(sums.sums[("loss", dt)][h])
            den += float(sums.sums[("loss_copy", dt)][h])
    return num / den if den > 0 else None


def _floats(a) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, np.float64)]


def synthetic_fidelity(variant: str, steps: int = 300, batch_size: int = 16, seed: int = 0, eval_batches: int = 8,
                       preset: str = "tiny", **model_kw) -> dict:
    """Train ``variant`` of ``preset`` (model fields overridden by ``model_kw``) for ``steps`` (0: untrained) on
    the synthetic source with ``seed``; returns ``offline_fidelity`` on held-out batches."""
    base = config.get_preset(preset)
    cfg = dataclasses.replace(
        base,
        model=dataclasses.replace(base.model.with_variant(variant), **model_kw),
        train=dataclasses.replace(base.train, batch_size=batch_size),
    )
    src = SyntheticSource(cfg.model, batch_size=batch_size, seed=seed)
    pw = pos_weight_from_frequency(src.positive_fraction)
    opt = train.make_optimizer(cfg.train, max(steps, 1))
    state = train.init_train_state(jax.random.key(seed), cfg, opt)
    if steps:
        state, _ = train.train_loop(state, train.make_train_step(cfg, opt, steps), src.iterate(0), num_steps=steps,
                                    pos_weight=pw, log_every=0)
    held_out = [src.batch(i, stream=1) for i in range(eval_batches)]
    result = offline_fidelity(state.params, cfg, held_out, pw)
    if cfg.model.physical_heads:  # the physical future of the same rollouts (eval.physical, the paper's Fig. 3)

        names = [f"target_{i}" for i in range(cfg.model.num_targets)]
        result["physical"] = physical_future(state.params, cfg, held_out, names)
    return result


def dataset_fidelity(model, batches: int = 16, batch_size: int = 16, seed: int = 0) -> dict:
    """``offline_fidelity`` of a loaded model (``eval.models.load_model``) on its dataset's validation split."""

    cfg = dataclasses.replace(config.Config(), model=model.model_cfg)
    src = DatasetSource(model.dataset, model.model_cfg, batch_size, seed=seed, prefetch=0)
    if not src.anchors("val"):
        raise ValueError(f"{model.dataset}: the validation split has no usable sample; fidelity needs held-out "
                         "episodes (rebuild the dataset with a validation fraction)")
    pw = pos_weight_from_frequency(src.positive_fraction)
    return offline_fidelity(model.params, cfg, (src.batch(i, stream=1) for i in range(batches)), pw)
