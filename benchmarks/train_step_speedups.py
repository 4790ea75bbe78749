"""What each training-step speedup buys: the train step with each one switched back off, timed interleaved in
one process (this machine's speed drifts by tens of percent within minutes, so separate runs mislead).

    python benchmarks/train_step_speedups.py --depth 2 --batch-size 16 --rounds 6 --json   # C5's recipe

Rows, each adding one change to the one before (the last is what ``train.make_train_step`` runs):
- ``before``: every window frame through every layer, the H-step scan rolled, threefry byte dropout masks;
- ``current_frame_last_layer``: ``model.dynamics(current_only=True)``;
- ``unrolled_steps``: ``forward_train``'s scan unrolled;
- ``hashed_dropout``: ``nn.hashed_bits`` masks (today's step);
- ``no_dropout``: the same without dropout, a floor for the masks' cost.
The "before" pieces are restated here as they were, so that the comparison stays runnable.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import model, nn, train
from feelwm_jax.bench.timing import machine, progress
from feelwm_jax.config import build_config
from feelwm_jax.data.synthetic import SyntheticSource

_STEP, _UNROLL, _DROPOUT = model.step, model.unroll, nn.dropout


def _full_pass_step(params, cfg, tokens, cond, actions, *, key=None):
    """The step before: the whole window through every layer, then the current frame's rows."""
    x_in, x = model.embed_frames(params, cfg, tokens, cond, actions, jnp.arange(tokens.shape[0]))
    h = model.dynamics(params, cfg, x, key, model.action_embedding(params, cfg, actions))[-1]
    return model.readout(params, cfg, h, x_in[-1], None if cond is None else cond[-1], tokens[-1])


def _rolled_unroll(*args, **kwargs):
    return _UNROLL(*args, **{**kwargs, "scan_unroll": 1})


def _byte_dropout(key, x, rate):
    """The masks before: one threefry byte per element, the rate quantised to 1/256."""
    if key is None or rate == 0.0:
        return x
    threshold = min(max(round(rate * 256), 1), 255)
    keep = jax.random.bits(key, x.shape, jnp.uint8) >= threshold
    return jnp.where(keep, x * (256.0 / (256 - threshold)), 0.0)


ROWS = {  # name: (step, unroll, dropout, dropout on)
    "before": (_full_pass_step, _rolled_unroll, _byte_dropout, True),
    "current_frame_last_layer": (_STEP, _rolled_unroll, _byte_dropout, True),
    "unrolled_steps": (_STEP, _UNROLL, _byte_dropout, True),
    "hashed_dropout": (_STEP, _UNROLL, _DROPOUT, True),
    "no_dropout": (_STEP, _UNROLL, _DROPOUT, False),
}


def _compiled(name: str, cfg):
    step_fn, unroll_fn, dropout_fn, with_dropout = ROWS[name]
    if not with_dropout:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dropout=0.0))
    model.step, model.unroll, nn.dropout = step_fn, unroll_fn, dropout_fn
    try:  # the swapped functions are read while tracing, i.e. during lower()
        batch = SyntheticSource(cfg.model, batch_size=cfg.train.batch_size).batch(0)
        optimizer = train.make_optimizer(cfg.train, 1000)
        state = train.init_train_state(jax.random.key(0), cfg, optimizer)
        t0 = time.perf_counter()
        fn = train.make_train_step(cfg, optimizer, 1000).lower(state, batch, jnp.float32(1.0)).compile()
        compile_s = time.perf_counter() - t0
    finally:
        model.step, model.unroll, nn.dropout = _STEP, _UNROLL, _DROPOUT
    state, metrics = fn(state, batch, jnp.float32(1.0))  # warm-up
    jax.block_until_ready(metrics)
    return {"fn": fn, "state": state, "batch": batch, "compile_s": compile_s, "times": []}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=6, help="interleaved rounds of --per-round steps per row")
    ap.add_argument("--per-round", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="one-line JSON")
    args = ap.parse_args(argv)
    cfg = build_config(args.preset, batch_size=args.batch_size, model_overrides=(f"depth={args.depth}",))
    runs = {}
    for name in ROWS:
        progress(f"compile {name}")
        runs[name] = _compiled(name, cfg)
    for r in range(args.rounds):
        progress(f"round {r + 1}/{args.rounds}")
        for run in runs.values():
            for _ in range(args.per_round):
                t0 = time.perf_counter()
                run["state"], metrics = run["fn"](run["state"], run["batch"], jnp.float32(1.0))
                jax.block_until_ready(metrics)
                run["times"].append(time.perf_counter() - t0)
    base = float(np.median(runs["before"]["times"]))
    rows = []
    for name, run in runs.items():
        med = float(np.median(run["times"]))
        rows.append({"row": name, "compile_s": round(run["compile_s"], 2), "step_ms_median": round(1e3 * med, 1),
                     "step_ms_min": round(1e3 * min(run["times"]), 1),
                     "samples_per_s": round(args.batch_size / med, 2), "speedup_vs_before": round(base / med, 3)})
    result = {"benchmark": "train_step_speedups", "machine": machine(), "preset": args.preset, "depth": args.depth,
              "batch_size": args.batch_size, "timed_steps_per_row": args.rounds * args.per_round, "rows": rows}
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
