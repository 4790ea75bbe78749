"""The batch source a training run reads: a dataset built by ``feelwm build-dataset`` or the synthetic
sequences. Every source offers ``iterate(start)``, ``batch(i, stream=1)`` (held-out batches),
``positive_fraction`` and ``describe()`` (JSON, stored with the run's checkpoints)."""

from __future__ import annotations

from pathlib import Path

from feelwm_jax.config import Config
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.data.synthetic import SyntheticSource


def open_source(cfg: Config, dataset: str | Path | None = None, views: str | Path | None = None,
                views_per_batch: int = 8, risk_views_per_batch: int = 0):
    """The dataset source for ``dataset`` (DatasetError when it cannot be read or does not fit ``cfg``), or the
    synthetic source when ``dataset`` is None. ``views``: a ``feelwm build-views`` folder of that dataset, whose
    counterfactual views (``views_per_batch`` per step) the run fits with ``TrainConfig.counterfactual_weight``
    (ValueError when one is given without the other)."""
    if (views is None) != (cfg.train.counterfactual_weight == 0):
        raise ValueError("counterfactual views and TrainConfig.counterfactual_weight go together: pass both "
                         "--views and --train-config counterfactual_weight=W (> 0), or neither")
    if (risk_views_per_batch > 0) != (cfg.train.counterfactual_risk_weight > 0):
        raise ValueError("risk views and TrainConfig.counterfactual_risk_weight go together: pass both "
                         "--risk-views-per-batch N and --train-config counterfactual_risk_weight=W (> 0), or neither")
    if risk_views_per_batch and not cfg.model.physical_heads:
        raise ValueError("risk views train the failure head; this variant has none")
    if dataset is None:
        if views is not None:
            raise ValueError("counterfactual views need a --dataset (they are renders at its recorded poses)")
        return SyntheticSource(cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed)
    base = DatasetSource(dataset, cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed,
                         dts=cfg.train.step_durations_s, schedules=cfg.train.step_schedules_s)
    if views is None:
        return base
    from feelwm_jax.data.counterfactual import CounterfactualSource

    return CounterfactualSource(base, views, views_per_batch, risk_views_per_batch)
