"""Several trainings on a CPU with few cores: one after another (each ``feelwm train`` with XLA's own threads)
against side by side (``eval.train_jobs``: one single-threaded process each), wall time end to end, startup
and compile included, rounds interleaved (this machine's speed drifts by tens of percent within minutes).

    python benchmarks/train_side_by_side.py --jobs 2 --steps 150 --rounds 2 --json   # the demo's recipe

Each training is ``feelwm train --synthetic --preset P --model ... --batch-size B --steps S`` (synthetic
batches of the preset's shapes: the step costs what it costs on a dataset of those shapes).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from feelwm_jax.bench.timing import machine, progress
from feelwm_jax.eval.train_jobs import TrainJob, run_side_by_side


def _args(a, seed: int) -> list[str]:
    return ["--synthetic", "--preset", a.preset, "--variant", "full", "--batch-size", str(a.batch_size), "--steps",
            str(a.steps), "--seed", str(seed), "--eval-batches", "1", "--log-every", str(a.steps),
            "--checkpoint-every", str(a.steps), "--model", *a.model]


def one_after_another(a, root: Path) -> float:
    t0 = time.perf_counter()
    for i in range(a.jobs):
        subprocess.run([sys.executable, "-m", "feelwm_jax.cli", "train", *_args(a, i), "--out", str(root / f"seq{i}")],
                       check=True, capture_output=True)
    return time.perf_counter() - t0


def side_by_side(a, root: Path) -> float:
    t0 = time.perf_counter()
    run_side_by_side([TrainJob(f"job{i}", root / f"par{i}", tuple(_args(a, i))) for i in range(a.jobs)], a.jobs,
                     log=lambda m: None)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=2, help="trainings (the demo trains 3, the physical experiment 2)")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--model", nargs="*", default=["depth=2"])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    seq, par = [], []
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.rounds):
            progress(f"round {r + 1}/{a.rounds}: one after another")
            seq.append(one_after_another(a, Path(d) / f"r{r}"))
            progress(f"round {r + 1}/{a.rounds}: side by side ({seq[-1]:.0f} s one after another)")
            par.append(side_by_side(a, Path(d) / f"r{r}"))
            progress(f"round {r + 1}/{a.rounds}: {par[-1]:.0f} s side by side")
    seq_s, par_s = statistics.median(seq), statistics.median(par)
    result = {"benchmark": "train_side_by_side", "machine": machine(),
              "config": {k: getattr(a, k) for k in ("jobs", "steps", "preset", "batch_size", "model", "rounds")},
              "one_after_another_s": [round(x, 1) for x in seq], "side_by_side_s": [round(x, 1) for x in par],
              "speedup_median": round(seq_s / par_s, 3)}
    print(json.dumps(result) if a.json else json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
