"""The physical heads' coupling on the synthetic source: with the paper's joint heads, does the proprio
input cost the full model its visual fidelity and its use of the actions?

    python experiments/head_coupling.py                      # joint and probe, 3 variants, seeds 0 and 1
    python experiments/head_coupling.py --coupling probe --seeds 0 1 2 --steps 600

For every (coupling, variant, seed): the tiny preset trained ``--steps`` on the synthetic source
(``eval.fidelity.synthetic_fidelity``), held-out visual loss with the true and with shuffled actions, their
ratio, and the failure AUC. One JSON line per run; all of them in --out (written after every run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    from feelwm_jax.eval.fidelity import synthetic_fidelity

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--coupling", nargs="+", default=["joint", "probe"], choices=["joint", "probe"])
    p.add_argument("--variants", nargs="+", default=["visual", "noprop", "full"],
                   choices=["visual", "noprop", "full"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", default="runs/head_coupling.json")
    args = p.parse_args(argv)
    if args.steps < 1:
        print("error: --steps must be >= 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for coupling in args.coupling:
        for seed in args.seeds:
            for variant in args.variants:
                t0 = time.time()
                r = synthetic_fidelity(variant, steps=args.steps, seed=seed, head_coupling=coupling)
                row = {"coupling": coupling, "variant": variant, "seed": seed, **r,
                       "wall_s": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
                out.write_text(json.dumps({"steps": args.steps, "preset": "tiny", "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
