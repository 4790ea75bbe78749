"""World-model fidelity: does a trained model predict what its actions do?

``synthetic_fidelity`` trains one variant on the synthetic source (``feelwm_jax.synthetic``: tokens that
depend only on the actions, failures visible only through proprioception) and measures, on held-out
batches, the visual loss with the true actions and with each sample's actions taken from another sample
of the batch (the action-shuffle gap), and the failure-risk AUC. A model that uses its actions gets
clearly worse with shuffled ones; a model whose proprio input is irrelevant to the tokens should predict
them as well as the one without it.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from feelwm_jax import config, train
from feelwm_jax.losses import pos_weight_from_frequency
from feelwm_jax.metrics import roc_auc
from feelwm_jax.synthetic import SyntheticSource


def synthetic_fidelity(variant: str, steps: int = 300, batch_size: int = 16, seed: int = 0, eval_batches: int = 8,
                       preset: str = "tiny", **model_kw) -> dict:
    """Train ``variant`` of ``preset`` (model fields overridden by ``model_kw``) for ``steps`` on the synthetic
    source with ``seed``; returns {"auc" (None without a risk head), "visual", "visual_shuffled", "ratio"}."""
    base = config.get_preset(preset)
    cfg = dataclasses.replace(
        base,
        model=dataclasses.replace(base.model.with_variant(variant), **model_kw),
        train=dataclasses.replace(base.train, batch_size=batch_size),
    )
    src = SyntheticSource(cfg.model, batch_size=batch_size, seed=seed)
    pw = pos_weight_from_frequency(src.positive_fraction)
    opt = train.make_optimizer(cfg.train, steps)
    state = train.init_train_state(jax.random.key(seed), cfg, opt)
    state, _ = train.train_loop(state, train.make_train_step(cfg, opt, steps), src.iterate(0), num_steps=steps,
                                pos_weight=pw, log_every=0)
    eval_step = train.make_eval_step(cfg)
    labels, scores, true_vis, shuffled_vis = [], [], [], []
    other = np.roll(np.arange(batch_size), 1)  # every sample gets its neighbour's actions
    for i in range(eval_batches):
        batch = src.batch(i, stream=1)  # held out
        metrics, out = eval_step(state.params, batch, pw)
        true_vis.append(float(metrics["loss_vis"]))
        shuffled, _ = eval_step(state.params, batch._replace(actions=batch.actions[other]), pw)
        shuffled_vis.append(float(shuffled["loss_vis"]))
        if out.risk_logit is not None:
            labels.append(np.asarray(batch.labels).ravel())
            scores.append(np.asarray(out.risk_logit).ravel())
    visual, visual_shuffled = float(np.mean(true_vis)), float(np.mean(shuffled_vis))
    return {"auc": roc_auc(np.concatenate(labels), np.concatenate(scores)) if labels else None,
            "visual": visual, "visual_shuffled": visual_shuffled, "ratio": visual_shuffled / visual}
