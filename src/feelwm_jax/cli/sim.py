"""``feelwm sim`` and ``feelwm bench sim``."""

from __future__ import annotations

import json

from feelwm_jax.bench.sim import bench_sim
from feelwm_jax.cli import UserError
from feelwm_jax.sim.drive import run_sim_command
from feelwm_jax.sim.routes import list_routes
from feelwm_jax.sim.spec import SpecError
from feelwm_jax.sim.world import ROBOTS


def cmd_sim(args) -> int:
    valid = ["all", *list_routes()]
    if args.route not in valid:
        raise UserError(f"unknown route {args.route!r}; valid: {', '.join(valid)}")
    for name, v in (("--worlds", args.worlds), ("--seconds", args.seconds)):
        if v <= 0:
            raise UserError(f"{name} must be positive, got {v}")
    try:
        summary = run_sim_command(args.route, args.worlds, args.seconds, args.out, seed=args.seed,
                                  video_worlds=args.video_worlds, episode_seconds=args.episode_seconds,
                                  robot=args.robot)
    except SpecError as e:
        raise UserError(str(e)) from e
    counts = summary["failures"]
    print(f"failures in {summary['worlds']} worlds x {summary['sim_seconds']:.0f} s: "
          + ", ".join(f"{k} {v}" for k, v in counts.items())
          + f" ({summary['episodes_ended']} episodes ended: {summary['arrived']} reached the final goal, "
            f"{summary['timeouts']} hit the time limit)")
    for k, v in summary["files"].items():
        print(f"{k}: {v}")
    return 0


def cmd_bench_sim(args) -> int:
    result = bench_sim(tuple(args.worlds), control_steps=args.control_steps, reps=args.reps, impl=args.impl,
                       with_c=not args.no_c, robot=args.robot)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def register(add) -> None:
    s = add(('sim',))
    s.add_argument("--route", "--world", dest="route", default="forest",
                   help="route to start on (park, forest, hill) or all (--world: its old name)")
    s.add_argument("--robot", choices=ROBOTS, default="husky", help="husky (wheeled) or anymal (legged)")
    s.add_argument("--worlds", type=int, default=8, help="parallel worlds")
    s.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    s.add_argument("--out", required=True, help="folder for sim.mp4, map.png, summary.json")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--video-worlds", type=int, default=4, help="camera views in the video (0: no video)")
    s.add_argument("--episode-seconds", type=float, default=30.0, help="time limit of one episode")
    s.set_defaults(func=cmd_sim)

    b = add(('bench', 'sim'))
    b.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 256, 512])
    b.add_argument("--control-steps", type=int, default=10, help="control steps (x10 physics) per timed call")
    b.add_argument("--reps", type=int, default=3, help="timed calls of each (env and raw alternate)")
    b.add_argument("--impl", choices=["warp", "jax"], default="warp")
    b.add_argument("--robot", choices=ROBOTS, default="husky", help="husky (wheeled) or anymal (legged)")
    b.add_argument("--no-c", action="store_true", help="skip the C MuJoCo reference")
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.set_defaults(func=cmd_bench_sim)
