"""The paper's Fig. 3 for our data: train Feel-WM and Feel-WM w/o proprio on several seeds, then score each
rollout's physical future (R^2 of the predicted proprio features, failure-risk AUC) per lead time on the
validation split, mean +- std over the seeds.

    python experiments/physical_future.py --dataset runs/rec/ds --steps 6000 --batch-size 16 --model depth=2
    python experiments/physical_future.py --dataset runs/rec/ds --steps 300 --seeds 0 1   # a quick look

Training is ``feelwm train`` per (variant, seed) into RUNS/seed<s>/<variant> (reused when finished with the same
step count, resumed when interrupted); the evaluation is ``feelwm eval physical`` on every run at once, so all
models see the same held-out samples. OUT gets physical.json, physical_future.png and physical.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    from feelwm_jax.config import PRESETS
    from feelwm_jax.eval import pipeline, train_jobs
    from feelwm_jax.eval.models import load_model
    from feelwm_jax.eval.physical import evaluate_physical

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="dataset folder (feelwm build-dataset) the models train on")
    p.add_argument("--runs", default="runs/physical_future/models", help="training runs, RUNS/seed<s>/<variant>")
    p.add_argument("--out", default="runs/physical_future/report", help="report folder")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--steps", type=int, default=6000, help="training steps per model")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    train_jobs.add_processes_arg(p)
    p.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE", help="ModelConfig overrides, as for "
                   "feelwm train")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (paper: three)")
    p.add_argument("--horizon-steps", type=int, default=None, help="rollout steps scored (default: the training H)")
    p.add_argument("--batches", type=int, default=64, help="held-out batches")
    args = p.parse_args(argv)
    if args.steps < 1 or not args.seeds or args.batches < 1:
        print("error: --steps, --batches and --seeds need positive values", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    models = {}
    for seed in args.seeds:
        runs = pipeline.train_variants(args.dataset, Path(args.runs) / f"seed{seed}", args.preset, args.steps,
                                       args.batch_size, seed, variants=("noprop", "full"),
                                       model_overrides=tuple(args.model), processes=args.train_processes)
        for variant, run in runs.items():
            models[f"{variant}-seed{seed}"] = load_model(run, args.dataset)
    batch_size = args.batch_size or 16
    result = evaluate_physical(models, args.out, args.horizon_steps, args.batches, batch_size)
    print(Path(args.out, "physical.md").read_text())
    print(json.dumps({"out": args.out, "wall_s": round(time.perf_counter() - t0),
                      "r2_within": {v: g["within"]["r2_mean"] for v, g in result["groups"].items()},
                      "auc_within": {v: g["within"]["auc"] for v, g in result["groups"].items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
