"""The goal signal on true rendered views, printed as JSON (= feelwm bench goal-signal).

    python benchmarks/goal_signal.py --json --out benchmarks/results/goal_signal_cpu.json
    python benchmarks/goal_signal.py --encoders patch_conv patch_dct --objectives cosine neg_l1 neg_l2 --json

Per route (park, forest, hill) and encoder x grid x goal objective: arc choice (best-scored of 13
constant-twist arcs within one arc of the arc ending nearest the goal image 3 / 6 / 9 m ahead, and the
regret in metres), heading sweep (best-scored of 13 headings over +-90 deg within 15 deg of the goal's
direction) and a shuffled-patch control; encoder frames/s. Fitted encoders are fitted on other terrain
seeds than the evaluated one (seed 0).
"""

import sys

from feelwm_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "goal-signal", *sys.argv[1:]]))
