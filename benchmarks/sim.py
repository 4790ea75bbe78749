"""Simulator throughput, printed as JSON (= feelwm bench sim).

    python benchmarks/sim.py --worlds 1 64 256 512 --json

Rows per world count: our env step vs plain mjx.step on the same model in the same run
(overhead_vs_raw_mjx), batched 64x64 RGB-D render frames/s, C MuJoCo (mujoco.rollout, 2 threads).
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "sim", *sys.argv[1:]]))
