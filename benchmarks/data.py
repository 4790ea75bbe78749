"""Data pipeline throughput, printed as JSON: dataset build frames/s, and sampler vs train_step samples/s.

    feelwm collect --robot husky --world all --episodes 32 --seconds 20 --worlds 16 --out runs/episodes
    python benchmarks/data.py --episodes runs/episodes --preset tiny --json

Builds the dataset from the episodes (timed, into a temporary folder unless --dataset names one that
exists), then times in the same process: the sampler assembling one batch (single thread), batches through
``iterate`` (background prefetch), and the jitted train_step on those batches; ratio = sampler / train_step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> int:
    from feelwm_jax import encoders, train
    from feelwm_jax.bench.timing import machine, progress, time_compiled
    from feelwm_jax.config import PRESETS, get_preset
    from feelwm_jax.data.dataset import build_dataset, load_manifest
    from feelwm_jax.data.sampler import DatasetSource

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", required=True, help="folder of *.mcap episodes")
    p.add_argument("--dataset", default=None, help="an existing dataset folder to reuse (else built and timed)")
    p.add_argument("--encoder", default=encoders.DEFAULT_CPU)
    p.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    p.add_argument("--batches", type=int, default=20, help="timed sampler batches")
    p.add_argument("--steps", type=int, default=5, help="timed train steps")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    cfg = get_preset(args.preset)
    result = {"benchmark": "data", "machine": machine(), "preset": args.preset, "encoder": args.encoder}
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(args.dataset) if args.dataset else Path(tmp) / "ds"
        if not ds.exists():
            progress(f"[bench data] building {ds} from {args.episodes}")
            t0 = time.perf_counter()
            manifest = build_dataset(args.episodes, ds, args.encoder, encoder_options=encoders.options_for(cfg.model),
                                     log=progress)
            wall = time.perf_counter() - t0
            result["build"] = {"episodes": len(manifest["episodes"]), "skipped": len(manifest["skipped"]),
                               "frames": manifest["frames"], "wall_s": round(wall, 2),
                               "frames_per_s": round(manifest["frames"] / wall, 1),
                               "positive_fraction_train": manifest["positive_fraction_train"],
                               "fitted_encoder": manifest["encoder"]["fitted_on_this_dataset"]}
        manifest = load_manifest(ds)
        model = dataclasses.replace(cfg.model, proprio_channels=len(manifest["proprio_channels"]))
        cfg = dataclasses.replace(cfg, model=model)
        b = cfg.train.batch_size
        src = DatasetSource(ds, cfg.model, batch_size=b, seed=0)
        src.batch(0)
        t0 = time.perf_counter()
        for i in range(args.batches):
            src.batch(i + 1)
        single = args.batches * b / (time.perf_counter() - t0)
        it = src.iterate(100)
        next(it)
        t0 = time.perf_counter()
        batches = [next(it) for _ in range(args.batches)]
        prefetched = args.batches * b / (time.perf_counter() - t0)
        progress("[bench data] train_step on dataset batches")
        optimizer = train.make_optimizer(cfg.train, 1000)
        state = train.init_train_state(jax.random.key(0), cfg, optimizer)
        step = train.make_train_step(cfg, optimizer, 1000)
        batch = jax.tree.map(jnp.asarray, batches[0])
        timing = time_compiled(step, (state, batch, jnp.float32(1.0)), args.steps, donate_first=True)
        train_rate = b / timing["step_s_median"]
        result["sampler"] = {"batch_size": b, "samples_per_s_single_thread": round(single, 1),
                             "samples_per_s_prefetched": round(prefetched, 1),
                             "train_step_samples_per_s": round(train_rate, 1),
                             "train_step_compile_s": round(timing["compile_s"], 2),
                             "sampler_over_train_step": round(single / train_rate, 2)}
        result["dataset"] = {"frames": manifest["frames"], "episodes": len(manifest["episodes"]),
                             "positive_fraction_train": manifest["positive_fraction_train"],
                             "bytes_tokens": int(np.prod(manifest["arrays"]["tokens"]["shape"]) * 4)}
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
