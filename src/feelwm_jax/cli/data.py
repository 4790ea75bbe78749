"""``feelwm build-dataset``, ``feelwm build-views``, ``feelwm import ros`` and ``feelwm import tartandrive``."""

from __future__ import annotations

import json
from pathlib import Path

from feelwm_jax import encoders
from feelwm_jax.cli import UserError
from feelwm_jax.config import PRESETS, get_preset
from feelwm_jax.data import collect as collect_mod
from feelwm_jax.data.dataset import DatasetError, build_dataset
from feelwm_jax.data.import_ros import ImportConfig, TopicMap, import_logs
from feelwm_jax.data.import_tartandrive import import_runs
from feelwm_jax.sim.env import EnvConfig
from feelwm_jax.sim.explore import ExploreConfig
from feelwm_jax.sim.routes import list_routes
from feelwm_jax.sim.spec import SpecError
from feelwm_jax.sim.world import ROBOTS


def cmd_build_dataset(args) -> int:
    if (args.hazard_target is None) != (args.hazard_threshold is None):
        raise UserError("--hazard-target and --hazard-threshold go together")
    options = {}
    if args.encoder.startswith("patch_"):
        options = encoders.options_for(get_preset(args.preset).model)
    try:
        manifest = build_dataset(args.episodes, args.out, args.encoder, args.weights,
                                 label_interval=args.label_interval, val_fraction=args.val_fraction,
                                 split_seed=args.split_seed, encoder_options=options,
                                 hazard=(args.hazard_target, args.hazard_threshold) if args.hazard_target else None)
    except (DatasetError, FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    summary = {"out": args.out, "frames": manifest["frames"], "episodes": len(manifest["episodes"]),
               "val_episodes": sum(e["split"] == "val" for e in manifest["episodes"]),
               "skipped": manifest["skipped"], "positive_fraction_train": manifest["positive_fraction_train"],
               "encoder": manifest["encoder"]["name"]}
    print(json.dumps(summary))
    return 0


def _register_build_dataset(add) -> None:
    b = add(('build-dataset',))
    b.add_argument("episodes", help="folder of *.mcap episodes (feelwm collect)")
    b.add_argument("--encoder", required=True, help="frozen encoder (see feelwm encode --help)")
    b.add_argument("--weights", default=None, help="encoder weights file; a fitted patch encoder is fitted on the "
                   "dataset's training frames and stored with it when omitted")
    b.add_argument("--preset", choices=sorted(PRESETS), default="cpu",
                   help="model preset whose token grid and width a patch encoder produces")
    b.add_argument("--out", required=True, help="dataset folder to create")
    b.add_argument("--label-interval", type=float, default=1.0, help="s before a failure that count as unsafe")
    b.add_argument("--val-fraction", type=float, default=0.1)
    b.add_argument("--split-seed", type=int, default=0)
    b.add_argument("--hazard-target", default=None, help="real logs: label frames whose raw target channel "
                   "(roughness, angular_instability, slip, slope) exceeds --hazard-threshold as failures")
    b.add_argument("--hazard-threshold", type=float, default=None)
    b.set_defaults(func=cmd_build_dataset)


def cmd_build_views(args) -> int:
    from feelwm_jax.config import build_config
    from feelwm_jax.data.dataset import load_manifest, model_shape
    from feelwm_jax.eval.counterfactual_views import build_counterfactual_views

    try:
        shape = model_shape(load_manifest(args.dataset))
        model_cfg = build_config(args.preset, "full", data_shape=shape,
                                 model_overrides=args.model or (), model_label="--model").model
        summary = build_counterfactual_views(args.dataset, args.out, model_cfg, anchors=args.anchors,
                                             candidates=args.candidates, risk_candidates=args.risk_candidates,
                                             max_tilt_deg=args.max_tilt_deg,
                                             seed=args.seed,
                                             log=lambda m: print(m, flush=True))
    except (DatasetError, FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    print(json.dumps(summary))
    return 0


def _register_build_views(add) -> None:
    v = add(('build-views',))
    v.add_argument("dataset", help="dataset folder (feelwm build-dataset) of simulated episodes")
    v.add_argument("--out", required=True, help="folder to write views.npz and summary.json into")
    v.add_argument("--anchors", type=int, required=True, help="present frames drawn from the training split")
    v.add_argument("--candidates", type=int, default=4, help="planner-prior action sequences per present frame")
    v.add_argument("--risk-candidates", type=int, default=0,
                   help="further planner-prior sequences per frame, not rendered: with the rendered ones they form "
                        "the risk pool, each labelled by whether its kinematic path meets an obstacle or tilts "
                        "past --max-tilt-deg (Husky)")
    v.add_argument("--max-tilt-deg", type=float, default=30.0,
                   help="resting tilt that labels a path pose unsafe (0: obstacle contacts only)")
    v.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="the model preset (context frames)")
    v.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE", help="ModelConfig overrides, as train's")
    v.add_argument("--seed", type=int, default=0)
    v.set_defaults(func=cmd_build_views)


def cmd_import_ros(args) -> int:
    try:
        if args.mapping:
            topics = TopicMap.from_file(args.mapping)
        else:
            if not (args.imu and args.odom and args.image):
                raise ValueError("give --imu, --odom and --image topics (or a --mapping file)")
            topics = TopicMap(args.imu, args.odom, args.image, args.joints,
                              tuple(args.wheel_joints) if args.wheel_joints else TopicMap.wheel_joints)
        cfg = _import_config(args)
        missing = [p for p in args.logs if not Path(p).exists()]
        if missing:
            raise FileNotFoundError(f"no such log: {', '.join(missing)}")
        summary = import_logs([Path(p) for p in args.logs], args.out, topics, cfg)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    return _report_import(args, summary)


def _register_import(add) -> None:
    """``feelwm import ros`` and ``feelwm import tartandrive``."""
    r = add(('import', 'ros'))
    r.add_argument("logs", nargs="+", help="bag files (.bag, .mcap) or ROS 2 bag folders")
    r.add_argument("--out", required=True, help="folder for the episodes (<log>_<piece>.mcap) and "
                   "import_summary.json")
    r.add_argument("--mapping", default=None, help="JSON or YAML with the topic keys below (instead of the flags)")
    r.add_argument("--imu", default=None, help="sensor_msgs/Imu topic")
    r.add_argument("--odom", default=None, help="nav_msgs/Odometry topic")
    r.add_argument("--image", default=None, help="sensor_msgs/Image or CompressedImage topic")
    r.add_argument("--joints", default=None, help="sensor_msgs/JointState topic with the wheels (optional: "
                   "without it the wheel channels are declared missing)")
    r.add_argument("--wheel-joints", nargs=4, default=None, metavar=("FL", "FR", "RL", "RR"),
                   help="the wheels' joint names in the JointState")
    _grid_options(r, robot="husky")
    r.set_defaults(func=cmd_import_ros)
    t = add(('import', 'tartandrive'))
    t.add_argument("runs", nargs="+", help="run folders")
    t.add_argument("--out", required=True, help="folder for the episodes and import_summary.json")
    t.add_argument("--imu", default="multisense_imu", choices=["multisense_imu", "novatel_imu"])
    t.add_argument("--odom", default="gps_odom", choices=["gps_odom", "super_odom", "tartanvo_odom"])
    t.add_argument("--hazard-threshold", type=float, default=None, help="frames whose traversability_cost exceeds "
                   "this become hazard events (labelled like failures by build-dataset)")
    _grid_options(t, robot="tartandrive_atv")
    t.set_defaults(func=cmd_import_tartandrive)


def _report_import(args, summary: dict) -> int:
    """The importers' last JSON line; exit 1 when every log failed (some failing is listed, not fatal)."""
    print(json.dumps({"out": args.out, "episodes": sum(len(g["episodes"]) for g in summary["logs"]),
                      "failed": [f["log"] for f in summary["failed"]], "wall_s": summary["wall_s"]}))
    return 1 if summary["failed"] and not summary["logs"] else 0


def _import_config(args):
    return ImportConfig(max_gap_s=args.max_gap, min_episode_s=args.min_seconds, image_size=args.image_size,
                        robot=args.robot)


def _grid_options(p, robot: str) -> None:
    """The options every importer shares (``data.import_ros.ImportConfig``)."""
    p.add_argument("--max-gap", type=float, default=0.25, help="s: a longer gap in any stream splits the log")
    p.add_argument("--min-seconds", type=float, default=5.0, help="drop pieces shorter than this")
    p.add_argument("--image-size", type=int, default=64, help="frames are stored square, this many pixels a side")
    p.add_argument("--robot", default=robot, help="the robot named in the episodes' metadata")


def cmd_import_tartandrive(args) -> int:
    try:
        cfg = _import_config(args)
        missing = [p for p in args.runs if not Path(p).is_dir()]
        if missing:
            raise FileNotFoundError(f"no such run folder: {', '.join(missing)}")
        summary = import_runs([Path(p) for p in args.runs], args.out, cfg, args.hazard_threshold, args.imu, args.odom)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    return _report_import(args, summary)

def cmd_collect(args) -> int:
    valid = ["all", *list_routes()]
    if args.route not in valid:
        raise UserError(f"unknown route {args.route!r}; valid: {', '.join(valid)}")
    if args.robot not in ROBOTS:
        raise UserError(f"unknown robot {args.robot!r}; valid: {', '.join(ROBOTS)}")
    for name, v in (("--episodes", args.episodes), ("--seconds", args.seconds), ("--worlds", args.worlds),
                    ("--chunk-seconds", args.chunk_seconds)):
        if v <= 0:
            raise UserError(f"{name} must be positive, got {v}")
    try:
        explore = ExploreConfig(line_offset=args.line_offset)
    except ValueError as e:  # the config's own check, named by its flag
        raise UserError(f"--line-offset: {e}") from e
    try:
        s = collect_mod.collect(args.out, args.episodes, args.seconds, route=args.route, robot=args.robot,
                                num_worlds=args.worlds, seed=args.seed, chunk_seconds=args.chunk_seconds,
                                explore=explore, start_yaw=args.start_yaw)
    except (collect_mod.CollectError, SpecError) as e:
        raise UserError(str(e)) from e
    run = s["this_run"]
    print(f"{s['episodes']} episodes in {s['out']} ({run['new_episodes']} new this run, round {run['round']}, "
          f"{run['wall_s']:.1f} s wall)")
    print("end reasons: " + ", ".join(f"{k} {v}" for k, v in s["end_reasons"].items()))
    print("failures: " + ", ".join(f"{k} {v}" for k, v in s["failures"].items())
          + f" ({s['episodes_with_failure']} of {s['episodes']} episodes end in a failure)")
    print(f"positive rate: {s['positive_fraction_1s']:.4f} of {s['samples']} 100 Hz samples lie within "
          f"{collect_mod.POSITIVE_WINDOW_S:g} s before a failure")
    return 0


def _register_collect(add) -> None:
    c = add(('collect',))
    c.add_argument("--robot", default="husky", help="husky (wheeled) or anymal (legged)")
    c.add_argument("--route", "--world", dest="route", default="all",
                   help="route to start on (park, forest, hill) or all (--world: its old name)")
    c.add_argument("--episodes", type=int, required=True, help="stop when the folder holds this many episodes")
    c.add_argument("--seconds", type=float, default=30.0, help="time limit of one episode (s)")
    c.add_argument("--worlds", type=int, default=8, help="parallel worlds")
    c.add_argument("--out", required=True, help="folder of episode_NNNNN.mcap files (rerun to resume)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--chunk-seconds", type=float, default=2.0, help="simulated seconds per compiled chunk")
    c.add_argument("--line-offset", type=float, default=0.0,
                   help="m: follow and wander segments track the reference line shifted sideways by up to this "
                        "(drawn per segment), for data at the off-line states a closed loop visits")
    c.add_argument("--start-yaw", type=float, default=EnvConfig.start_noise_yaw,
                   help="rad: each episode starts turned from the line's heading by up to this (uniform; pi: any "
                        "heading), for data facing away from the route, where a closed loop that turned plans")
    c.set_defaults(func=cmd_collect)


def register(add) -> None:
    _register_build_dataset(add)
    _register_build_views(add)
    _register_import(add)
    _register_collect(add)
