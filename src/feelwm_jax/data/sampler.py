"""Training batches from a built dataset: (episode, time, dt) samples with 4 context + H future frames.

Each sample draws one dt from {0.1, 0.2, 0.5, 1.0} s (paper), an episode of its split (weighted by its
frame count) and a present frame with a full context of T frames spaced by dt behind it. The H future frames
follow at the same spacing; steps past the episode's end are masked (valid = 0, arrays zero), never
padded with copies. Optional ``schedules`` (ours) are drawn like one more dt each: H step durations of
their own (the planner's 0.1 x 4, 0.5 x 2, 1.0 x 2 s), behind a context spaced by their first duration.
Actions are the body-frame pose changes between consecutive chosen frames, computed
from the recorded poses, so their size scales with dt as the paper's rescaling requires.

Host-side numpy over memory-mapped arrays, deterministic in (seed, stream, step); ``iterate`` prefetches
in a background thread so that sampling overlaps the jitted train step.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from feelwm_jax.batch import Batch
from feelwm_jax.config import ModelConfig
from feelwm_jax.data.dataset import DatasetError, load_manifest, open_arrays
from feelwm_jax.geometry import pose_change

DTS = (0.1, 0.2, 0.5, 1.0)  # s (paper)


@dataclass
class DatasetSource:
    """Batches of one split of a dataset, shaped for ``model_cfg``. ``batch(step, stream)`` is
    deterministic; stream 0 is training, others (e.g. 1) held-out evaluation draws from the val split."""

    path: str | Path
    model_cfg: ModelConfig
    batch_size: int
    seed: int = 0
    camera_hz: float = 10.0
    dts: tuple[float, ...] = DTS
    schedules: tuple[tuple[float, ...], ...] = ()
    prefetch: int = 4
    manifest: dict = field(init=False)

    def __post_init__(self) -> None:
        self.manifest = load_manifest(self.path)
        enc = self.manifest["encoder"]
        cfg = self.model_cfg
        if (enc["tokens_per_frame"], enc["token_dim"]) != (cfg.num_tokens, cfg.token_dim):
            raise DatasetError(
                f"{self.path} was built with encoder {enc['name']} ({enc['tokens_per_frame']} tokens x "
                f"{enc['token_dim']}), the model expects {cfg.num_tokens} x {cfg.token_dim}: rebuild the dataset "
                "with a matching --encoder/--preset or choose the preset that fits it")
        if self.manifest["proprio_window"] != cfg.proprio_window or \
                len(self.manifest["proprio_channels"]) != cfg.proprio_channels:
            raise DatasetError(f"{self.path}: proprio windows are {self.manifest['proprio_window']} x "
                               f"{len(self.manifest['proprio_channels'])}, the model expects "
                               f"{cfg.proprio_window} x {cfg.proprio_channels}")
        if len(self.manifest["target_names"]) != cfg.num_targets:
            raise DatasetError(f"{self.path}: {len(self.manifest['target_names'])} target channels, the model "
                               f"predicts {cfg.num_targets}")
        self.arrays = open_arrays(self.path, self.manifest)
        self._prop_mean = np.asarray(self.manifest["proprio_stats"]["mean"], np.float32)
        self._prop_std = np.asarray(self.manifest["proprio_stats"]["std"], np.float32)
        t, h = cfg.context_frames, cfg.horizon
        for sched in self.schedules:
            if len(sched) != h:
                raise ValueError(f"a step schedule needs H = {h} durations, got {len(sched)}: {sched}")
        # Sampling patterns: the step durations between the T + H frames of a sample, in frames.
        patterns = [(dt,) * (t + h - 1) for dt in self.dts]
        patterns += [(sch[0],) * (t - 1) + tuple(sch) for sch in self.schedules]
        frames = [[d * self.camera_hz for d in pat] for pat in patterns]
        if any(abs(f - round(f)) > 1e-6 or round(f) < 1 for pat in frames for f in pat):
            raise ValueError(f"every step duration in {self.dts} and {self.schedules} must be a whole number of "
                             f"{1 / self.camera_hz:.3f} s frames")
        self.strides = np.asarray([[int(round(f)) for f in pat] for pat in frames], np.int64)  # [patterns, T+H-1]
        cum = np.concatenate([np.zeros((len(patterns), 1), np.int64), np.cumsum(self.strides, axis=1)], axis=1)
        self.offsets = cum - cum[:, t - 1 : t]  # [patterns, T+H] frame offsets from the present frame
        self._splits = {name: self._anchors(name) for name in ("train", "val")}
        if not self._splits["train"][0].size:
            raise DatasetError(f"{self.path}: no training episode is long enough for a sample")

    def _anchors(self, split: str):
        """Per sampling pattern: the global frame indices that can be the present frame (full context behind it,
        at least one future frame, every context window complete), and their episode end."""
        t = self.model_cfg.context_frames
        wv = np.asarray(self.arrays["window_valid"])
        starts, ends = [], []
        for ep in self.manifest["episodes"]:
            if ep["split"] == split:
                starts.append(ep["start"])
                ends.append(ep["start"] + ep["frames"])
        per_stride = []
        for off in self.offsets:
            present, end = [], []
            for a, b in zip(starts, ends, strict=True):
                idx = np.arange(a - off[0], b - off[t])
                ok = np.all([wv[idx + off[k]] for k in range(t)], axis=0) if idx.size else np.zeros(0, bool)
                present.append(idx[ok])
                end.append(np.full(ok.sum(), b))
            per_stride.append((np.concatenate(present) if present else np.zeros(0, int),
                               np.concatenate(end) if end else np.zeros(0, int)))
        flat = np.concatenate([p for p, _ in per_stride]) if per_stride else np.zeros(0, int)
        return flat, per_stride

    def anchors(self, split: str) -> int:
        """How many present frames (over all sampling patterns) the split offers."""
        return int(self._splits[split][0].size)

    @property
    def positive_fraction(self) -> float:
        return float(self.manifest["positive_fraction_train"])

    def describe(self) -> dict:
        return {"kind": "dataset", "path": str(self.path), "frames": self.manifest["frames"],
                "episodes": len(self.manifest["episodes"]), "encoder": self.manifest["encoder"]["name"]}

    def sample_indices(self, rng: np.random.Generator, split: str = "train"):
        """(pattern index, present frame, episode end) for one batch: one dt (or schedule) per sample."""
        _, per_stride = self._splits[split]
        usable = [i for i, (p, _) in enumerate(per_stride) if p.size]
        if not usable:
            raise DatasetError(f"{self.path}: the {split} split has no episode long enough for a sample")
        k = rng.choice(usable, size=self.batch_size)
        present = np.empty(self.batch_size, np.int64)
        end = np.empty(self.batch_size, np.int64)
        for i, ki in enumerate(k):
            p, e = per_stride[ki]
            j = rng.integers(len(p))
            present[i], end[i] = p[j], e[j]
        return k, present, end

    def batch(self, step: int, *, stream: int = 0) -> Batch:
        rng = np.random.default_rng([self.seed, stream, step])
        split = "train" if stream == 0 else ("val" if self._splits["val"][0].size else "train")
        k, present, end = self.sample_indices(rng, split)
        return self.assemble(k, present, end)

    def present_frames(self, split: str, pattern: int) -> tuple[np.ndarray, np.ndarray]:
        """(present frames, their episode's end) that sampling pattern ``pattern`` (the dts, then the schedules)
        can draw from ``split``."""
        return self._splits[split][1][pattern]

    def assemble(self, k, present, end) -> Batch:
        """The batch of samples with sampling patterns ``k`` [B] at present frames ``present`` [B] (``end``: each
        one's episode end)."""
        t = self.model_cfg.context_frames
        idx = present[:, None] + self.offsets[k]  # [B, T+H]
        exists = idx < end[:, None]
        safe = np.where(exists, idx, present[:, None])
        a = self.arrays
        tokens = np.asarray(a["tokens"][safe.ravel()]).reshape(*safe.shape, *a["tokens"].shape[1:])
        proprio = np.asarray(a["proprio"][safe.ravel()]).reshape(*safe.shape, *a["proprio"].shape[1:])
        proprio = (proprio - self._prop_mean) / self._prop_std
        tokens = np.where(exists[..., None, None], tokens, 0.0)
        proprio = np.where(exists[..., None, None], proprio, 0.0)
        poses = np.asarray(a["poses"][safe.ravel()], np.float64).reshape(*safe.shape, 3)
        dt = self.strides[k] / self.camera_hz  # [B, T+H-1]
        changes = pose_change(poses[:, :-1], poses[:, 1:])
        step_ok = exists[:, 1:]
        actions = np.concatenate([np.where(step_ok[..., None], changes, 0.0), dt[..., None]], -1)
        fut = safe[:, t:]
        targets = np.asarray(a["targets"][fut.ravel()]).reshape(*fut.shape, -1)
        tvalid = np.asarray(a["targets_valid"][fut.ravel()]).reshape(fut.shape)
        labels = np.asarray(a["labels"][fut.ravel()]).reshape(fut.shape)
        valid = exists[:, t:] & tvalid
        f32 = lambda x: np.ascontiguousarray(x, np.float32)
        return Batch(f32(tokens), f32(proprio), f32(actions), f32(np.where(valid[..., None], targets, 0.0)),
                     f32(np.where(valid, labels, 0.0)), f32(valid))

    def iterate(self, start_step: int = 0):
        """Training batches from ``start_step`` on, assembled ``prefetch`` ahead in a background thread."""
        q: queue.Queue = queue.Queue(maxsize=max(1, self.prefetch))
        stop = threading.Event()

        def work():
            step = start_step
            while not stop.is_set():
                try:
                    item = self.batch(step)
                except Exception as e:  # surfaced in the consumer, never swallowed
                    item = e
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                step += 1

        thread = threading.Thread(target=work, daemon=True, name="feelwm-sampler")
        thread.start()
        try:
            while True:
                item = q.get()
                if isinstance(item, Exception):
                    raise item
                yield item
        finally:
            stop.set()
