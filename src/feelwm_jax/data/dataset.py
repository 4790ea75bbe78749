"""Build the encoded training dataset from recorded MCAP episodes.

Every camera frame is encoded once with the frozen encoder; each frame gets the causal 0.5 s proprio
window ending at it, the physical targets of the 0.5 s window centred on it (paper Eq. 3, z-scored with
training-split statistics), its failure label and its pose. Arrays are concatenated over episodes and
stored as ``.npy`` files that ``np.load(..., mmap_mode="r")`` maps without reading; ``manifest.json``
records the schema, the encoder spec, the statistics, per-episode counts and content hashes, and every
episode that was skipped with the reason. The folder is written under a temporary name and renamed when
complete, so a crash never leaves a dataset that looks finished.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from feelwm_jax import encoders
from feelwm_jax.data import features
from feelwm_jax.data.mcap_io import EpisodeError, read_episode, record_schema
from feelwm_jax.encoders import EncoderSpec, patch, prepare
from feelwm_jax.schema import ROBOTS, robot_schema

SCHEMA_VERSION = 1
ARRAYS = ("tokens", "proprio", "window_valid", "targets", "targets_valid", "labels", "poses", "frame_times")


class DatasetError(ValueError):
    """A dataset folder that is missing, incomplete, of another schema, or built for another model."""


def _sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def split_of(name: str, val_fraction: float, seed: int) -> str:
    """Train/val by episode, from a hash of the episode's file name: stable when episodes are added."""
    digest = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return "val" if int.from_bytes(digest[:8], "little") / 2**64 < val_fraction else "train"


def causal_windows(sample_times: np.ndarray, samples: np.ndarray, frame_times: np.ndarray, window: int):
    """The ``window`` samples up to and including each frame's time: [F, W, C] and whether a full window
    exists (frames in the first 0.5 s of an episode have none; they are kept but flagged)."""
    end = np.searchsorted(sample_times, frame_times + 1e-6, side="right")  # one past the last sample <= t
    idx = end[:, None] - window + np.arange(window)[None, :]
    ok = (idx[:, 0] >= 0) & (end <= len(sample_times)) & (end > 0)
    win = samples[np.clip(idx, 0, len(samples) - 1)]
    win[~ok] = 0.0
    return win.astype(np.float32), ok, np.clip(end - 1, 0, len(samples) - 1)


@dataclasses.dataclass
class EpisodeArrays:
    name: str
    split: str
    tokens: np.ndarray
    proprio: np.ndarray
    window_valid: np.ndarray
    targets: np.ndarray  # raw, z-scored later with train statistics
    targets_valid: np.ndarray
    labels: np.ndarray
    poses: np.ndarray  # [F, 3] x, y, yaw at each frame
    frame_times: np.ndarray
    info: dict


def _episode_arrays(path: Path, encoder, label_interval: float, window: int, min_frames: int,
                    val_fraction: float, split_seed: int, encode_batch: int,
                    hazard: tuple[str, float] | None = None) -> EpisodeArrays:

    rec = read_episode(path)
    nf = len(rec.frame_times)
    if nf < min_frames:
        raise EpisodeError(path, "/camera/image/compressed", None, f"episode has {nf} frames, fewer than the "
                           f"{min_frames} that one training sample needs (context + 1 future frame at the smallest dt)")
    robot = record_schema(rec.meta)
    channels = robot.proprio_channels
    if rec.samples.shape[1] != len(channels):
        raise EpisodeError(path, "/imu", None, f"samples have {rec.samples.shape[1]} channels, expected "
                           f"{len(channels)} ({robot.name})")
    proprio, wvalid, last = causal_windows(rec.sample_times, rec.samples, rec.frame_times, window)
    targets, tvalid = features.physical_targets(robot, rec.samples, last, window=window)
    fail_times = [t for _, t in rec.failures]
    labels = features.failure_labels(rec.frame_times, fail_times, interval=label_interval)
    if hazard is not None:
        # Real logs have no failure events: frames whose raw target channel exceeds the threshold stand in
        # for them, with the same look-ahead interval.
        name, threshold = hazard
        if name not in robot.targets:
            raise EpisodeError(path, None, None, f"hazard target {name!r} is not one of {robot.name}'s "
                                                 f"{', '.join(robot.targets)}")
        signal = np.where(tvalid, targets[:, robot.targets.index(name)], np.nan)
        hazard_times = rec.frame_times[features.hazard_labels(signal, threshold)]
        labels = labels | features.failure_labels(rec.frame_times, hazard_times, interval=label_interval)
    yaw = rec.samples[last, robot.index("yaw")]
    poses = np.concatenate([rec.positions[last, :2], yaw[:, None]], axis=1).astype(np.float32)
    frames = encoders.prepare(encoder.spec, rec.rgb, rec.depth)
    tokens = encode_frames(encoder, frames, encode_batch)
    missing = [c for c in rec.meta.get("missing_channels", "").split(",") if c]
    if set(missing) - set(channels):
        raise EpisodeError(path, None, None, f"metadata declares unknown missing channels "
                           f"{sorted(set(missing) - set(channels))}")
    info = {"file": path.name, "robot": rec.meta.get("robot", "husky"), "schema": robot.name,
            "sha256": _sha256(path), "frames": nf,
            "samples": int(len(rec.sample_times)),
            "missing_channels": missing,
            "failures": [{"kind": k, "time": float(t)} for k, t in rec.failures], "end_reason": rec.end_reason,
            "route": rec.meta.get("route"), "positives": int(labels.sum())}
    return EpisodeArrays(path.stem, split_of(path.name, val_fraction, split_seed), tokens, proprio, wvalid,
                         targets, tvalid, labels.astype(np.float32), poses, rec.frame_times.astype(np.float64), info)


_JITTED: dict = {}


def encode_frames(encoder, frames: np.ndarray, batch: int) -> np.ndarray:
    """Encode prepared frames in fixed-size batches (the last one padded: one compiled shape)."""
    import jax

    fn = _JITTED.setdefault(id(encoder.encode), jax.jit(encoder.encode))
    out = []
    for i in range(0, len(frames), batch):
        chunk = frames[i:i + batch]
        pad = batch - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        out.append(np.asarray(fn(encoder.params, chunk))[: batch - pad])
    return np.concatenate(out).astype(np.float32)


def _fit_patch_encoder(name: str, files, options: dict, val_fraction: float, split_seed: int, path: Path,
                       max_frames: int, log) -> None:
    """Fit a patch PCA encoder on training-split frames (the dataset's own), save it to ``path``."""

    d = patch.PatchConfig()
    cfg = patch.PatchConfig(kind=name.removeprefix("patch_"), image_size=options.get("image_size") or d.image_size,
                            grid=options.get("grid") or d.grid, dim=options.get("dim") or d.dim)
    spec = EncoderSpec(name, (cfg.image_size,) * 2, "rgbd", (cfg.grid,) * 2, cfg.num_tokens, cfg.dim, "")
    rng = np.random.default_rng(split_seed)
    chunks = []
    for f in files:
        if split_of(f.name, val_fraction, split_seed) != "train":
            continue
        try:
            rec = read_episode(f)
        except EpisodeError:
            continue  # reported when the episode is built
        chunks.append(prepare(spec, rec.rgb, rec.depth))
    if not chunks:
        raise DatasetError("no readable training episode to fit the encoder on")
    frames = np.concatenate(chunks)
    if len(frames) > max_frames:
        frames = frames[np.sort(rng.choice(len(frames), max_frames, replace=False))]
    log(f"[build-dataset] fitting {name} ({cfg.grid}x{cfg.grid} x {cfg.dim}) on {len(frames)} training frames")
    patch.save(path, patch.fit_pca(frames, cfg), cfg)


def build_dataset(episodes_dir, out, encoder_name: str, weights=None, *, label_interval: float = 1.0,
                  val_fraction: float = 0.1, split_seed: int = 0, window: int = 50, context_frames: int = 4,
                  encode_batch: int = 256, encoder_options: dict | None = None, max_fit_frames: int = 4096,
                  hazard: tuple[str, float] | None = None, log=None) -> dict:
    """Read every ``*.mcap`` in ``episodes_dir``, encode and derive, write the dataset folder ``out``.
    Episodes that cannot be used are skipped and listed with the reason; returns the manifest.

    ``hazard=(target name, threshold)``: for real logs without failure events, a frame whose raw target
    channel (e.g. roughness) exceeds the threshold is labelled like a failure (unsafe within
    ``label_interval`` before it), in addition to any recorded failures."""

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    episodes_dir, out = Path(episodes_dir), Path(out)
    files = sorted(episodes_dir.glob("*.mcap"))
    if not files:
        raise DatasetError(f"no *.mcap episodes in {episodes_dir}")
    if out.exists():
        raise DatasetError(f"{out} already exists; choose another --out or remove it")
    known_targets = sorted({t for r in ROBOTS.values() for t in r.targets})
    if hazard is not None and hazard[0] not in known_targets:
        raise DatasetError(f"hazard target {hazard[0]!r} is not one of {', '.join(known_targets)}")

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        options = dict(encoder_options or {})
        fitted_here = encoder_name.removeprefix("patch_") in patch.FITTED and weights is None
        if fitted_here:
            # Fitted once on this dataset's training frames, then frozen and stored with the dataset.
            _fit_patch_encoder(encoder_name, files, options, val_fraction, split_seed, tmp / "encoder.npz",
                               max_fit_frames, log)
            encoder = encoders.load(encoder_name, tmp / "encoder.npz")
        else:
            encoder = encoders.load(encoder_name, weights, **options)
        min_frames = context_frames + 1
        kept: list[EpisodeArrays] = []
        skipped = []
        t0 = time.perf_counter()
        for i, path in enumerate(files):
            try:
                kept.append(_episode_arrays(path, encoder, label_interval, window, min_frames, val_fraction,
                                            split_seed, encode_batch, hazard))
            except EpisodeError as e:
                skipped.append({"file": path.name, "reason": str(e)})
            frames = sum(len(e.frame_times) for e in kept)
            elapsed = time.perf_counter() - t0
            log(f"[build-dataset] {i + 1}/{len(files)} episodes | {frames} frames | {len(skipped)} skipped | "
                f"{frames / max(elapsed, 1e-9):.0f} frames/s")
        if not kept:
            raise DatasetError(f"no usable episode in {episodes_dir}; skipped: {skipped}")
        if not any(e.split == "train" for e in kept):
            kept[0].split = "train"  # one episode at least trains
        if len(kept) > 1 and not any(e.split == "val" for e in kept):
            kept[-1].split = "val"  # and one validates, when there are two

        # Channels any episode lacks (declared by the importer) are dropped from every episode, and so are
        # the targets that read them: the model config follows the manifest (``feelwm train``).
        schemas = sorted({e.info["schema"] for e in kept})
        if len(schemas) > 1:
            raise DatasetError(f"the episodes in {episodes_dir} have the channels of several robots "
                               f"({', '.join(schemas)}): one dataset holds one robot's channels")
        robot = robot_schema(schemas[0])
        platforms = sorted({e.info["robot"] for e in kept})
        channels = robot.proprio_channels
        missing = sorted({c for e in kept for c in e.info["missing_channels"]}, key=channels.index)
        present = [i for i, c in enumerate(channels) if c not in missing]
        target_names = features.available_targets(missing, robot.name)
        if not target_names:
            raise DatasetError(f"the episodes lack {missing}: no physical target can be computed")
        if hazard is not None and hazard[0] not in target_names:
            raise DatasetError(f"hazard target {hazard[0]!r} reads channels the episodes lack ({missing})")
        t_idx = [robot.targets.index(n) for n in target_names]
        for e in kept:
            e.proprio, e.targets = e.proprio[..., present], e.targets[:, t_idx]
        train = [e for e in kept if e.split == "train"]
        stats = features.fit_zscore(np.concatenate([e.targets for e in train]),
                                    np.concatenate([e.targets_valid for e in train]), names=target_names)
        prop = np.concatenate([e.proprio[e.window_valid] for e in train]).reshape(-1, train[0].proprio.shape[-1])
        prop_mean = prop.mean(0) if len(prop) else np.zeros(train[0].proprio.shape[-1])
        prop_std = np.maximum(prop.std(0) if len(prop) else np.ones_like(prop_mean), 1e-3)

        arrays = {
            "tokens": np.concatenate([e.tokens for e in kept]),
            "proprio": np.concatenate([e.proprio for e in kept]),
            "window_valid": np.concatenate([e.window_valid for e in kept]),
            "targets": stats.apply(np.concatenate([e.targets for e in kept])).astype(np.float32),
            "targets_valid": np.concatenate([e.targets_valid for e in kept]),
            "labels": np.concatenate([e.labels for e in kept]),
            "poses": np.concatenate([e.poses for e in kept]),
            "frame_times": np.concatenate([e.frame_times for e in kept]),
        }
        arrays["targets"][~arrays["targets_valid"]] = 0.0
        files_meta = {}
        for name, arr in arrays.items():
            np.save(tmp / f"{name}.npy", arr)
            files_meta[name] = {"shape": list(arr.shape), "dtype": str(arr.dtype),
                                "sha256": _sha256(tmp / f"{name}.npy")}
        offset = 0
        episodes = []
        for e in kept:
            episodes.append({"name": e.name, "split": e.split, "start": offset, **e.info})
            offset += len(e.frame_times)
        train_labels = np.concatenate([e.labels[e.targets_valid] for e in train])
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "source": str(episodes_dir.resolve()),
            "encoder": {**encoder.spec.to_dict(), "name": encoder_name,
                        "weights": "encoder.npz" if fitted_here else encoder.spec.weights,
                        "fitted_on_this_dataset": fitted_here},
            "robot": platforms[0] if len(platforms) == 1 else platforms,  # the episodes' platform(s)
            "proprio_schema": robot.name,  # their channel layout (schema.ROBOTS)
            "proprio_channels": [channels[i] for i in present],
            "missing_channels": missing,
            "proprio_window": window,
            "proprio_stats": {"mean": prop_mean.tolist(), "std": prop_std.tolist()},
            "target_names": list(target_names),
            "target_stats": stats.to_dict(),
            "label_interval_s": label_interval,
            "label_sources": ["failure events"] + ([f"{hazard[0]} > {hazard[1]}"] if hazard else []),
            "positive_fraction_train": float(train_labels.mean()) if len(train_labels) else 0.0,
            "split": {"val_fraction": val_fraction, "seed": split_seed},
            "frames": int(offset),
            "episodes": episodes,
            "skipped": skipped,
            "arrays": files_meta,
        }
        text = json.dumps(manifest, indent=2) + "\n"
        manifest = json.loads(text)  # return exactly what is stored (tuples become lists)
        (tmp / "manifest.json").write_text(text)
        tmp.rename(out)
        log(f"[build-dataset] wrote {out}: {offset} frames from {len(kept)} episodes "
            f"({sum(e.split == 'val' for e in kept)} val), {len(skipped)} skipped")
        return manifest
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a failed build leaves nothing behind
        raise


def load_manifest(ds) -> dict:
    ds = Path(ds)
    path = ds / "manifest.json"
    if not path.exists():
        partial = ds.with_name(ds.name + ".partial")
        hint = f" ({partial} exists: a build that did not finish)" if partial.exists() else ""
        raise DatasetError(f"{ds} is not a dataset: no manifest.json{hint}")
    manifest = json.loads(path.read_text())
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{ds}: schema_version {manifest.get('schema_version')} but this code reads "
                           f"{SCHEMA_VERSION}; rebuild it with feelwm build-dataset")
    return manifest


def open_arrays(ds, manifest: dict | None = None) -> dict:
    """Memory-mapped arrays of a dataset (nothing is read until indexed)."""
    ds = Path(ds)
    manifest = manifest or load_manifest(ds)
    out = {}
    for name in ARRAYS:
        arr = np.load(ds / f"{name}.npy", mmap_mode="r")
        want = manifest["arrays"][name]["shape"]
        if list(arr.shape) != want:
            raise DatasetError(f"{ds}/{name}.npy has shape {list(arr.shape)}, the manifest says {want}")
        out[name] = arr
    return out


def model_shape(manifest: dict) -> dict[str, int]:
    """The ModelConfig fields a dataset fixes: its proprio channels and window, its target count."""
    return {"proprio_channels": len(manifest["proprio_channels"]), "proprio_window": manifest["proprio_window"],
            "num_targets": len(manifest["target_names"])}
