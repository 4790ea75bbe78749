"""``feelwm sim`` and ``feelwm bench sim``."""

from __future__ import annotations

import json
import sys


def cmd_sim(args) -> int:
    from feelwm_jax.sim.drive import run_sim_command
    from feelwm_jax.sim.routes import list_routes
    from feelwm_jax.sim.spec import SpecError

    valid = ["all", *list_routes()]
    if args.world not in valid:
        print(f"error: unknown world {args.world!r}; valid: {', '.join(valid)}", file=sys.stderr)
        return 2
    for name, v in (("--worlds", args.worlds), ("--seconds", args.seconds)):
        if v <= 0:
            print(f"error: {name} must be positive, got {v}", file=sys.stderr)
            return 2
    try:
        summary = run_sim_command(args.world, args.worlds, args.seconds, args.out, seed=args.seed,
                                  video_worlds=args.video_worlds, episode_seconds=args.episode_seconds)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    counts = summary["failures"]
    print(f"failures in {summary['worlds']} worlds x {summary['sim_seconds']:.0f} s: "
          + ", ".join(f"{k} {v}" for k, v in counts.items())
          + f" ({summary['episodes_ended']} episodes ended: {summary['arrived']} reached the final goal, "
            f"{summary['timeouts']} hit the time limit)")
    for k, v in summary["files"].items():
        print(f"{k}: {v}")
    return 0


def cmd_bench_sim(args) -> int:
    from feelwm_jax.bench.sim import bench_sim

    result = bench_sim(tuple(args.worlds), control_steps=args.control_steps, reps=args.reps, impl=args.impl,
                       with_c=not args.no_c)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def register(sub, bench_sub) -> None:
    s = sub.add_parser("sim", help="drive the exploratory policy in B MJX worlds; write a video and a map")
    s.add_argument("--world", default="forest", help="route to start on (park, forest, hill) or all")
    s.add_argument("--worlds", type=int, default=8, help="parallel worlds")
    s.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    s.add_argument("--out", required=True, help="folder for sim.mp4, map.png, summary.json")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--video-worlds", type=int, default=4, help="camera views in the video (0: no video)")
    s.add_argument("--episode-seconds", type=float, default=30.0, help="time limit of one episode")
    s.set_defaults(func=cmd_sim)

    b = bench_sub.add_parser("sim", help="env step vs raw mjx.step, render frames/s, C MuJoCo")
    b.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 256, 512])
    b.add_argument("--control-steps", type=int, default=10, help="control steps (x10 physics) per timed call")
    b.add_argument("--reps", type=int, default=3, help="timed calls of each (env and raw alternate)")
    b.add_argument("--impl", choices=["warp", "jax"], default="warp")
    b.add_argument("--no-c", action="store_true", help="skip the C MuJoCo reference")
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.set_defaults(func=cmd_bench_sim)
