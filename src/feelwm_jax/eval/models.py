"""Load what a closed-loop evaluation needs from a training run: the world model's parameters and
config, and -- from the dataset it was trained on -- the frozen encoder and the proprio statistics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from feelwm_jax import checkpoint, encoders
from feelwm_jax.checkpoint import resolve_checkpoint
from feelwm_jax.config import ModelConfig
from feelwm_jax.data.dataset import load_manifest


@dataclass
class LoadedModel:
    params: dict
    model_cfg: ModelConfig
    encoder: object  # encoders.Encoder
    proprio_stats: tuple[np.ndarray, np.ndarray]
    checkpoint: Path
    dataset: Path
    encoder_desc: dict


def encoder_from_manifest(dataset: Path, manifest: dict):
    """The dataset's frozen encoder, loaded exactly as the dataset was built."""

    enc = manifest["encoder"]
    name, weights = enc["name"], enc.get("weights")
    if weights and enc.get("fitted_on_this_dataset"):
        weights = dataset / weights
    if name.startswith("patch_") and not weights:
        return encoders.load(name, grid=int(enc["grid"][0]), dim=int(enc["token_dim"]))
    return encoders.load(name, weights)


def load_model(ckpt, dataset=None) -> LoadedModel:
    """Parameters, config, encoder and proprio stats of a trained model. ``dataset`` overrides the dataset
    folder recorded in the checkpoint (e.g. when the run was moved)."""

    path = resolve_checkpoint(ckpt)
    meta = checkpoint.read_meta(path)
    source = meta.get("extra", {}).get("source", {})
    if dataset is None:
        if source.get("kind") != "dataset":
            raise ValueError(f"{path} was trained on {source.get('kind', 'an unknown source')!r}, not a dataset: "
                             "closed-loop evaluation needs the dataset's encoder and proprio statistics "
                             "(pass the dataset folder explicitly if it was moved)")
        dataset = source["path"]
    dataset = Path(dataset)
    manifest = load_manifest(dataset)
    params, mcfg = checkpoint.load_params(path)
    encoder = encoder_from_manifest(dataset, manifest)
    encoders.check_matches(encoder.spec, mcfg)
    stats = manifest["proprio_stats"]
    mean, std = np.asarray(stats["mean"], np.float32), np.asarray(stats["std"], np.float32)
    if mean.shape != (mcfg.proprio_channels,):
        raise ValueError(f"{dataset}: proprio stats for {mean.shape[0]} channels, the model takes "
                         f"{mcfg.proprio_channels}")
    return LoadedModel(params, mcfg, encoder, (mean, std), path, dataset, dict(manifest["encoder"]))
