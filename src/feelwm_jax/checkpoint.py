"""Checkpoints: safetensors for arrays (flattened key paths) + JSON for config and metadata.

A checkpoint is a folder ``<dir>/step_00000100/`` holding ``state.safetensors`` and ``meta.json``.
It is written under a temporary name and renamed when complete, so a crash never leaves a partial
checkpoint that counts; meta.json holds the SHA-256 of the arrays file, so a file damaged later (cut
short, overwritten) is found on load instead of surfacing as a raw safetensors traceback. No pickle
anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file, save_file

from feelwm_jax import __version__, model
from feelwm_jax.config import Config, ModelConfig, config_diff

FORMAT_VERSION = 1
_PREFIX = "step_"
_ARRAYS = "state.safetensors"


class DamagedCheckpointError(ValueError):
    """A checkpoint whose arrays file is missing, cut short or does not match its recorded hash."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _key_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def flatten(tree) -> dict[str, np.ndarray]:
    """Pytree -> {'params/blocks/attn/q/w': array, ...} on the host."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        flat["/".join(_key_name(p) for p in path)] = np.asarray(jax.device_get(leaf))
    return flat


def unflatten(template, flat: dict[str, np.ndarray], source: str = "checkpoint"):
    """Fill ``template``'s structure from ``flat``; list every missing, unexpected or mis-shaped key."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = ["/".join(_key_name(p) for p in path) for path, _ in paths]
    missing = [n for n in names if n not in flat]
    unexpected = sorted(set(flat) - set(names))
    misshaped = [
        f"{n}: expected {tuple(leaf.shape)} {leaf.dtype}, got {flat[n].shape} {flat[n].dtype}"
        for n, (_, leaf) in zip(names, paths, strict=True)
        if n in flat and (tuple(flat[n].shape) != tuple(leaf.shape) or flat[n].dtype != leaf.dtype)
    ]
    if missing or unexpected or misshaped:
        parts = []
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                parts.append(f"{title} ({len(items)}):\n    " + "\n    ".join(items))
        raise ValueError(f"{source} does not match the expected structure:\n  " + "\n  ".join(parts))
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(flat[n]) for n in names])


def _versions() -> dict[str, str]:
    import optax

    return {"feelwm_jax": __version__, "jax": jax.__version__, "optax": optax.__version__}


def save_checkpoint(directory: str | Path, state, config: Config, extra: dict | None = None, keep: int = 3) -> Path:
    """Write ``state`` (a TrainState) and ``config`` atomically; keep the newest ``keep`` checkpoints.

    Sharded or replicated arrays are gathered to host arrays: a checkpoint loads on any device count."""
    directory = Path(directory)
    step = int(state.step)
    final = directory / f"{_PREFIX}{step:08d}"
    if jax.process_index() != 0:  # a multi-process run writes once, from process 0 (the state is replicated)
        return final
    directory.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=directory))
    try:
        save_file(flatten(state._asdict()), str(tmp / _ARRAYS))
        meta = {
            "format_version": FORMAT_VERSION,
            "step": step,
            "state_sha256": _sha256(tmp / _ARRAYS),
            "config": config.to_dict(),
            "versions": _versions(),
            "extra": extra or {},
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
        if final.exists():  # re-saving the same step (e.g. a resumed run ending there)
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in list_checkpoints(directory)[:-keep] if keep else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Complete checkpoints in ``directory``, oldest first (temporary folders are ignored)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [p for p in directory.iterdir() if p.is_dir() and p.name.startswith(_PREFIX) and (p / "meta.json").exists()]
    return sorted(found, key=lambda p: int(p.name[len(_PREFIX):]))


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The newest complete checkpoint, intact or not (see ``latest_intact_checkpoint``)."""
    found = list_checkpoints(directory)
    return found[-1] if found else None


def resolve_checkpoint(path) -> Path:
    """A checkpoint folder (with meta.json), or a run folder whose checkpoints/ holds one (the latest)."""

    path = Path(path)
    if (path / "meta.json").exists():
        return path
    for folder in (path / "checkpoints", path):
        latest = latest_checkpoint(folder)
        if latest is not None:
            return latest
    raise FileNotFoundError(f"no checkpoint at {path} (expected meta.json there, or a run folder with checkpoints/)")


def verify_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """The checkpoint's arrays, read and checked against the hash in meta.json.

    Raises DamagedCheckpointError naming the file when it is missing, unreadable or altered. Checkpoints
    written before the hash was recorded are checked by reading them whole."""
    path = Path(path)
    meta = read_meta(path)
    arrays = path / _ARRAYS
    if not arrays.is_file():
        raise DamagedCheckpointError(f"checkpoint {path} is damaged: {arrays.name} is missing")
    want = meta.get("state_sha256")
    if want is not None and _sha256(arrays) != want:
        raise DamagedCheckpointError(
            f"checkpoint {path} is damaged: {arrays.name} ({arrays.stat().st_size} bytes) does not match the "
            "SHA-256 recorded in meta.json when it was written (cut short or overwritten)")
    try:
        return load_file(str(arrays))
    except Exception as err:  # safetensors raises its own error type for a truncated or garbled file
        raise DamagedCheckpointError(f"checkpoint {path} is damaged: {arrays.name} cannot be read ({err})") from err


def latest_intact_checkpoint(directory: str | Path) -> Path | None:
    """The newest checkpoint in ``directory`` that passes ``verify_checkpoint``, warning for each newer
    damaged one it skips; None when there is no checkpoint at all. Raises DamagedCheckpointError when
    there are checkpoints but none is intact."""
    found = list_checkpoints(directory)
    damaged = []
    for path in reversed(found):
        try:
            verify_checkpoint(path)
        except DamagedCheckpointError as err:
            damaged.append(str(err))
            continue
        for reason in damaged:
            warnings.warn(f"{reason}; falling back to {path.name}", stacklevel=2)
        return path
    if damaged:
        raise DamagedCheckpointError(f"none of the {len(found)} checkpoints in {directory} is intact:\n  "
                                     + "\n  ".join(damaged))
    return None


def read_meta(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    meta_file = path / "meta.json"
    if not meta_file.exists():
        raise FileNotFoundError(f"no checkpoint at {path} (expected {meta_file})")
    meta = json.loads(meta_file.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {meta.get('format_version')} != supported {FORMAT_VERSION}")
    return meta


def load_config(path: str | Path) -> Config:
    return Config.from_dict(read_meta(path)["config"])


def _check_config(path: Path, stored: Any, expected: Any, what: str, prefix: str = "") -> None:
    diff = config_diff(stored, expected, prefix)
    if diff:
        raise ValueError(
            f"checkpoint {path} was written with a different {what} (checkpoint != requested):\n  "
            + "\n  ".join(diff)
        )


def load_checkpoint(path: str | Path, config: Config, template_state) -> tuple[Any, dict]:
    """Restore a TrainState into ``template_state``'s structure (e.g. from ``jax.eval_shape``).

    Fails, naming the differing fields, when ``config`` differs from the stored one (the preset
    name is ignored). Returns (state, meta).
    """
    path = Path(path)
    meta = read_meta(path)
    stored = Config.from_dict(meta["config"])
    _check_config(path, {**stored.to_dict(), "name": None}, {**config.to_dict(), "name": None}, "config")
    flat = verify_checkpoint(path)
    restored = unflatten(template_state._asdict(), flat, source=str(path))
    return type(template_state)(**restored), meta


def load_params(path: str | Path, model_config: ModelConfig | None = None) -> tuple[dict, ModelConfig]:
    """Model parameters only (for planning and evaluation). Checks ``model_config`` when given."""

    path = Path(path)
    stored = load_config(path).model
    if model_config is not None:
        _check_config(path, stored, model_config, "model config", prefix="model.")
    template = jax.eval_shape(lambda: model.init_params(jax.random.key(0), stored))
    arrays = verify_checkpoint(path)
    flat = {k[len("params/") :]: v for k, v in arrays.items() if k.startswith("params/")}
    return unflatten(template, flat, source=str(path)), stored
