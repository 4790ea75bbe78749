"""train_step throughput: compile seconds and steady-state samples/s per preset, printed as JSON.

    python benchmarks/train_step.py                    # tiny and cpu (what a 2-core CPU can run)
    python benchmarks/train_step.py --presets paper    # on a GPU

Same as `feelwm bench train-step`. MFU = achieved model GFLOP/s over a dense fp32 matmul measured
in the same process.
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "train-step", *sys.argv[1:]]))
