"""Frozen-encoder throughput and the frame ranking of the cheap encoders, printed as JSON.

    python benchmarks/encoders.py --json      # = feelwm bench encoders --json
    python benchmarks/encoders.py --dino vits14 vitb14 vitl14 --dino-sizes 224 448 --dino-batch 32   # on a GPU
    python benchmarks/encoders.py --ranking-only --rendered --json   # the ranking on rendered frames too

DINOv2 at random init (S/14 and B/14 at 224 and 112 px by default), the patch encoders at 64 x 64
RGB-D for batches 1 / 64 / 256, host preprocessing, and the ranking accuracy of every cheap candidate
on synthetic routes (and, with --rendered, on simulator frames along the three routes: what chose the
default). Compile time is reported apart from steady-state time.
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "encoders", *sys.argv[1:]]))
