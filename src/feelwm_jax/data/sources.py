"""The batch source a training run reads: a dataset built by ``feelwm build-dataset`` or the synthetic
sequences. Every source offers ``iterate(start)``, ``batch(i, stream=1)`` (held-out batches),
``positive_fraction`` and ``describe()`` (JSON, stored with the run's checkpoints)."""

from __future__ import annotations

from pathlib import Path

from feelwm_jax.config import Config
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.data.synthetic import SyntheticSource


def open_source(cfg: Config, dataset: str | Path | None = None):
    """The dataset source for ``dataset`` (DatasetError when it cannot be read or does not fit ``cfg``), or the
    synthetic source when ``dataset`` is None."""
    if dataset is None:
        return SyntheticSource(cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed)
    return DatasetSource(dataset, cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed,
                         dts=cfg.train.step_durations_s, schedules=cfg.train.step_schedules_s)
