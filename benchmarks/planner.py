"""CEM replanning throughput against a PyTorch reference, printed as JSON.

    python benchmarks/planner.py --preset cpu      # = feelwm bench planner --preset cpu
    python benchmarks/planner.py --preset paper --no-torch   # on a GPU

Needs torch for the comparison (`pip install torch==2.13.0`); --no-torch runs without it.
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "planner", *sys.argv[1:]]))
