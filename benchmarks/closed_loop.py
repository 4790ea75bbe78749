"""Closed-loop throughput, printed as JSON (= feelwm bench closed-loop).

    python benchmarks/closed_loop.py --worlds 1 16 64 --json

Per world count: env-steps/s (worlds x control steps / s) of the compiled ClosedLoop (one world model at
random init planning with the CEM for every world, replanning every 4 control steps), its compile time, and
the share of a control step spent in physics, rendering, encoding, planning and the rest, each part timed
alone on the same batch; loop_vs_physics_only = loop env-steps/s / the physics step alone, same process.
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "closed-loop", *sys.argv[1:]]))
