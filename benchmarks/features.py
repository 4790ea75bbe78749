"""Physical-target throughput, printed as JSON: ``features.window_targets`` (Eq. 3 over sliding windows,
vectorised and chunked) against the same targets computed one window at a time, in the same process.

    python benchmarks/features.py --samples 100000 --json

The baseline loop runs on a subset of the windows (``--baseline-windows``) and is scaled per window;
ratio = vectorised windows/s / per-window windows/s. There is nothing to compile (numpy).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def per_window(s: np.ndarray, centers: np.ndarray, window: int, radius: float, ch: dict) -> np.ndarray:
    """Eq. 3 for each window, written out (the readable baseline)."""
    wheels = [ch[f"wheel_vel_{w}"] for w in ("fl", "fr", "rl", "rr")]
    out = []
    for c in centers:
        w = s[c - window // 2: c - window // 2 + window]
        v_w = np.mean(np.abs(w[:, wheels]).mean(axis=1) * radius)
        v_g = np.mean(w[:, ch["ground_speed"]])
        out.append([np.std(w[:, ch["acc_z"]]), np.sqrt(np.var(w[:, ch["gyro_x"]]) + np.var(w[:, ch["gyro_y"]])),
                    (v_w - v_g) / max(v_w, v_g, 1e-3), np.mean(w[:, ch["ground_speed"]] * np.sin(-w[:, ch["pitch"]]))])
    return np.asarray(out)


def main(argv=None) -> int:
    from feelwm_jax.bench.timing import machine
    from feelwm_jax.data import features
    from feelwm_jax.schema import PROPRIO_CHANNELS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=100_000, help="100 Hz samples (one window per sample)")
    p.add_argument("--baseline-windows", type=int, default=2000)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--json", action="store_true", help="one-line JSON")
    args = p.parse_args(argv)
    ch = {n: i for i, n in enumerate(PROPRIO_CHANNELS)}
    rng = np.random.default_rng(0)
    s = rng.normal(size=(args.samples, len(PROPRIO_CHANNELS)))
    s[:, ch["ground_speed"]] = np.abs(s[:, ch["ground_speed"]])
    centers = np.arange(args.samples)
    times = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        targets, valid = features.window_targets(s, centers, wheel_radius=0.165)
        times.append(time.perf_counter() - t0)
    sub = rng.choice(np.flatnonzero(valid), size=min(args.baseline_windows, int(valid.sum())), replace=False)
    t0 = time.perf_counter()
    ref = per_window(s, sub, 50, 0.165, ch)
    base_s = time.perf_counter() - t0
    fast = args.samples / float(np.median(times))
    slow = len(sub) / base_s
    result = {"machine": machine(), "samples": args.samples, "vectorised_s_median": float(np.median(times)),
              "vectorised_windows_per_s": fast, "per_window_windows_per_s": slow, "ratio": fast / slow,
              "max_abs_diff_vs_per_window": float(np.max(np.abs(targets[sub] - ref)))}
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
