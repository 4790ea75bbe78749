"""The legged trot in the MJX env on slopes and on the map's routes, printed as JSON (issue 16):

    python benchmarks/legged_terrain.py --json
    python benchmarks/legged_terrain.py --slopes 0 10 20 30 --per-direction 2 --seconds 20 \\
        --routes park forest --route-worlds 8 --route-seconds 60 --speed 0.5 --json

Slopes: strips of 0-30 deg, robots walking up, down and across each (``feelwm_jax.bench.legged``); routes:
the reference-line follower. Per row: forward-speed and yaw-rate RMS tracking error against the commanded
twist, mean speed, falls (rollover or fall failures) per robot-minute and every failure count. Target
(issue 16): fewer than 1 fall per minute on the forest terrain at 0.5 m/s.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from feelwm_jax.bench import legged
    from feelwm_jax.bench.timing import machine, progress

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--slopes", type=float, nargs="*", default=[0.0, 10.0, 20.0, 30.0], help="deg (none: skip)")
    p.add_argument("--per-direction", type=int, default=2, help="walkers per slope and direction")
    p.add_argument("--seconds", type=float, default=20.0, help="per slope walker")
    p.add_argument("--routes", nargs="*", default=["park", "forest"], help="(none: skip)")
    p.add_argument("--route-worlds", type=int, default=8)
    p.add_argument("--route-seconds", type=float, default=60.0)
    p.add_argument("--speed", type=float, default=0.5, help="m/s commanded")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    log = lambda m: progress(m)
    result = {"benchmark": "legged_terrain", "machine": machine(), "speed": args.speed,
              "target": "forest: < 1 fall per robot-minute at 0.5 m/s"}
    if args.slopes:
        result["slopes"] = legged.bench_slopes(tuple(args.slopes), args.per_direction, args.speed, args.seconds,
                                               seed=args.seed, log=log)
    if args.routes:
        result["routes"] = legged.bench_routes(tuple(args.routes), args.route_worlds, args.speed, args.route_seconds,
                                               seed=args.seed, log=log)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
