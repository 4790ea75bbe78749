"""``feelwm eval closed-loop`` (and the protocol flags it shares with ``experiments/closed_loop.py``),
``feelwm eval fidelity``, ``feelwm eval physical``, ``feelwm eval open-loop``, ``feelwm bench goal-signal`` and
``feelwm fit-encoder``."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np

from feelwm_jax import encoders, parallel, plan, similarity
from feelwm_jax.bench import closed_loop as closed_loop_bench
from feelwm_jax.bench.goal_basin import BasinBench, BasinConfig, ranking_groups, training_basin_views
from feelwm_jax.bench.goal_signal import GoalSignalConfig, bench_goal_signal, train_conv_encoder
from feelwm_jax.cli import UserError
from feelwm_jax.config import PRESETS, get_preset
from feelwm_jax.encoders import conv
from feelwm_jax.eval.candidate_fidelity import CandidateFidelityConfig
from feelwm_jax.eval.closed_loop import LoopConfig, Method
from feelwm_jax.eval.fidelity_report import evaluate_fidelity
from feelwm_jax.eval.goals import GOAL_SPACING_M
from feelwm_jax.eval.models import load_model
from feelwm_jax.eval.open_loop import check_query_request, evaluate_open_loop, load_queries, make_queries
from feelwm_jax.eval.physical import evaluate_physical
from feelwm_jax.eval.pipeline import CONTROLLER_BY_KIND, evaluate_routes, planner_for, shared_encoder
from feelwm_jax.parallel import DEVICES_HELP, DISTRIBUTED_HELP
from feelwm_jax.schema import robot_schema
from feelwm_jax.sim.env import EnvConfig
from feelwm_jax.sim.routes import from_goal, load_route, section
from feelwm_jax.sim.world import ROBOTS


def cmd_eval_closed_loop(args) -> int:
    if args.episodes < 1:
        raise UserError("--episodes must be >= 1")
    if not args.ckpt and not args.controllers:
        raise UserError("nothing to evaluate: give --ckpt and/or --controllers")
    try:
        models = [load_model(c, args.dataset) for c in args.ckpt]
        channels = len(robot_schema(args.robot).proprio_channels)
        if models:
            encoder, stats = shared_encoder(models, args.robot)
        else:  # model-free methods only: the encoder they see goal images with, no proprio statistics
            sizes = encoders.options_for(get_preset("cpu").model)  # the cpu preset's token grid and width
            encoder = encoders.load(args.encoder, args.encoder_weights,
                                    **(sizes if args.encoder != encoders.CONV else {}))
            stats = (np.zeros(channels, np.float32), np.ones(channels, np.float32))
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    methods, params = [], []
    for label, m in zip(_checkpoint_labels(args.ckpt), models, strict=True):
        lambdas = args.lambda_fail if m.model_cfg.physical_heads else [0.0]
        for lam in lambdas:
            name = f"{label} ({m.model_cfg.variant})" + (f" lambda={lam:g}" if m.model_cfg.physical_heads else "")
            methods.append(Method(name, "model", m.model_cfg, float(lam)))
            params.append(m.params)
    for kind in args.controllers:
        methods.append(CONTROLLER_BY_KIND[kind])
        params.append(None)
    loop = LoopConfig(replan_every=args.replan_every, goal_radius=args.goal_radius)
    if models:
        pcfg = _with_planner_args(planner_for(models[0].model_cfg, args.candidates, args.iterations), args)
    else:
        pcfg = _with_planner_args(plan.PlannerConfig(num_candidates=args.candidates, iterations=args.iterations),
                                  args)
    notes = [f"robot: {args.robot}", f"planner goal objective: {pcfg.goal_objective}",
             f"checkpoints: {', '.join(str(m.checkpoint) for m in models) or 'none (model-free methods)'}",
             f"encoder: {encoder.spec.name}" + (f"; dataset {models[0].dataset}" if models else
                                                 f" ({encoder.spec.weights or 'training-free'})")]
    mesh = worlds_mesh(args)
    if mesh is not None:
        try:
            parallel.check_divisible(len(methods) * args.episodes, mesh,
                                     f"worlds ({len(methods)} methods x {args.episodes} episodes)")
        except ValueError as e:
            raise UserError(str(e)) from e
    results = evaluate_routes(methods, tuple(params), encoder, stats,
                              routes_for(args.route, args.until_goal, args.from_goal),
                              args.episodes, args.out, pcfg, loop, seed=args.seed, goal_spacing_m=args.goal_spacing,
                              goals_dir=args.goals_dir, notes=notes,
                              time_limit_s=args.time_limit, mesh=mesh, env_cfg=EnvConfig(robot=args.robot),
                              **start_noise(args))
    print(json.dumps({"out": args.out, "report": str(Path(args.out) / "report.md"),
                      "success": {r.route: {m: a["success"]["mean"] for m, a in r.aggregate.items()}
                                  for r in results}}))
    return 0


def _checkpoint_label(path) -> str:
    """A run folder's name, or the run of a checkpoint folder (RUN/checkpoints/step_N)."""
    return Path(path).name if not (Path(path) / "meta.json").exists() else Path(path).parent.parent.name


def _checkpoint_labels(paths) -> list[str]:
    """One distinct label per --ckpt: its run's name; where several share a run (checkpoints of one training,
    a training-length curve), a checkpoint folder adds its step folder, anything else its position (#i)."""
    runs = [_checkpoint_label(p) for p in paths]
    labels: list[str] = []
    for i, (p, run) in enumerate(zip(paths, runs, strict=True)):
        label = run
        if runs.count(run) > 1:
            label = f"{run}/{Path(p).name}" if (Path(p) / "meta.json").exists() else f"{run} #{i}"
        labels.append(label if label not in labels else f"{label} #{i}")
    return labels


def cmd_eval_fidelity(args) -> int:
    try:
        ranking = CandidateFidelityConfig(worlds=args.worlds, snapshots=args.snapshots,
                                          snapshot_every_s=args.snapshot_every, seed=args.seed + 1,
                                          start_lateral_m=args.start_lateral, start_yaw_rad=args.start_yaw,
                                          start_state=not args.no_start_state, save_tokens=args.save_tokens)
        if args.batches < 1 or args.batch_size < 2:
            raise ValueError("--batches must be >= 1 and --batch-size >= 2 (the shuffle gap pairs samples)")
        models = {}
        for c, label in zip(args.ckpt, _checkpoint_labels(args.ckpt), strict=True):
            m = load_model(c, args.dataset)
            models[f"{label} ({m.model_cfg.variant})"] = m
        if args.driver == "model":
            ranking = dataclasses.replace(ranking, driver=next(iter(models)))
        pcfg = _with_planner_args(planner_for(next(iter(models.values())).model_cfg, args.candidates, 1), args)
        routes = routes_for(args.route, args.until_goal, args.from_goal)
        result = evaluate_fidelity(models, routes, args.out, pcfg, ranking,
                                   batches=args.batches, batch_size=args.batch_size, goals_dir=args.goals_dir,
                                   seed=args.seed, robot=args.robot)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    print(json.dumps({"out": args.out, "targets_met": result["targets_met"]}))
    return 0


def cmd_eval_physical(args) -> int:
    try:
        if args.batches < 1 or args.batch_size < 1:
            raise ValueError("--batches and --batch-size must be >= 1")
        models = {}
        for c, label in zip(args.ckpt, _checkpoint_labels(args.ckpt), strict=True):
            models[label] = load_model(c, args.dataset)
        result = evaluate_physical(models, args.out, args.horizon_steps, args.batches, args.batch_size, args.seed)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    print(json.dumps({"out": args.out, "groups": {v: {"within": g["within"]["r2_mean"]["mean"],
                                                      "beyond": g["beyond"]["r2_mean"]["mean"],
                                                      "auc_within": g["within"]["auc"]["mean"]}
                                                  for v, g in result["groups"].items()}}))
    return 0


def cmd_eval_open_loop(args) -> int:
    try:
        models = {}
        for c, label in zip(args.ckpt, _checkpoint_labels(args.ckpt), strict=True):
            m = load_model(c, args.dataset)
            models[f"{label} ({m.model_cfg.variant})"] = m
        dataset = Path(args.dataset) if args.dataset else (next(iter(models.values())).dataset if models else None)
        if dataset is None:
            raise ValueError("give --dataset (or a --ckpt that records its dataset)")
        for name, m in models.items():
            if Path(m.dataset).resolve() != dataset.resolve():
                raise ValueError(f"{name} was trained on {m.dataset}, not {dataset}: its tokens are another "
                                 "encoder's; evaluate it on its own dataset")
        qfile = Path(args.queries_file) if args.queries_file else Path(args.out) / "queries.json"
        if qfile.exists():
            queries = load_queries(qfile, dataset)
            check_query_request(queries, qfile, args.queries, args.horizon_s, args.step_durations)
            print(f"[open-loop] reusing the {len(queries['present_frames'])} queries of {qfile}", flush=True)
        else:
            context = next(iter(models.values())).model_cfg.context_frames if models else 4
            queries = make_queries(dataset, args.queries, args.horizon_s, 8, context, args.seed,
                                   tuple(args.step_durations) if args.step_durations else None)
            qfile.parent.mkdir(parents=True, exist_ok=True)
            qfile.write_text(json.dumps(queries, indent=1))
        pcfg = dataclasses.replace(plan.PlannerConfig(), num_candidates=args.candidates, iterations=args.iterations,
                          step_durations_s=tuple(queries["step_durations_s"]))
        result = evaluate_open_loop(models, dataset, queries, args.out, pcfg, args.lambda_fail, args.seed)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    print(json.dumps({"out": args.out, "queries": str(qfile),
                      "ade": {n: s["ade"]["mean"] for n, s in result["methods"].items()},
                      "rte": {n: s["rte"]["mean"] for n, s in result["methods"].items()}}))
    return 0


def cmd_bench_goal_signal(args) -> int:
    cfg = GoalSignalConfig.from_planner(plan.PlannerConfig(), point_spacing_m=args.point_spacing,
                                        perturbations=args.perturbations, seed=args.seed)
    result = bench_goal_signal(args.encoders, tuple(args.grids), args.dim, tuple(args.objectives), tuple(args.route),
                               cfg, eval_seed=args.terrain_seed, fit_seeds=tuple(args.fit_seeds),
                               conv_weights=args.conv_weights, dinov2_weights=args.dinov2_weights,
                               env_cfg=EnvConfig(camera_mount=args.camera_mount),
                               basin=None if args.no_basin else BasinBench(BasinConfig(tuple(args.basin_offsets))),
                               log=lambda m: print(m, file=sys.stderr, flush=True))
    text = json.dumps(result, indent=None if args.json else 2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)
    return 0


def cmd_fit_encoder(args) -> int:
    if args.steps < 1 or args.repeats < 1 or not args.seeds:
        raise UserError("--steps and --repeats must be >= 1 and --seeds non-empty")
    if 0 in args.seeds:
        print("warning: terrain seed 0 is the one the goal-signal benchmark and the closed loop use; an encoder "
              "trained on it is judged on its own training world", file=sys.stderr)

    size = EnvConfig().camera_size[0]
    convs = round(math.log2(size / args.grid)) if args.grid > 0 else 0
    try:
        hidden = (16, 32, 64, 64)[: max(convs - 1, 0)]
        ccfg = conv.ConvConfig(image_size=size, grid=args.grid, dim=args.dim, channels=hidden)
    except ValueError as e:
        raise UserError(str(e)) from e
    fcfg = conv.FitConfig(steps=args.steps, batch=args.batch_size, seed=args.seed)
    out = args.out or encoders.default_conv_weights()
    basin_groups = ranking_groups(training_basin_views(
        tuple(args.seeds), args.repeats, tuple(args.route))) if args.basin else None
    summary = train_conv_encoder(out, tuple(args.seeds), args.repeats, tuple(args.route), ccfg, fcfg,
                                 approach=args.approach, basin_groups=basin_groups)
    print(json.dumps(summary))
    return 0


def routes_for(names, until_goal: int | None, start_goal: int | None = None):
    """Routes by name, or their parts from route goal ``start_goal`` and / or up to route goal ``until_goal``."""

    try:
        routes = [load_route(n) for n in names]
        if until_goal is not None:
            routes = [section(r, until_goal) for r in routes]
        return routes if start_goal is None else [from_goal(r, start_goal) for r in routes]
    except ValueError as e:  # SpecError is a ValueError
        raise UserError(str(e)) from e


def _with_planner_args(pcfg, args):
    """The planner config with ``--risk-std-floor`` and ``--goal-objective`` applied where given."""
    given = {"risk_std_floor": args.risk_std_floor, "goal_objective": args.goal_objective}
    return dataclasses.replace(pcfg, **{k: v for k, v in given.items() if v is not None})


def _planner_args(p) -> None:
    p.add_argument("--risk-std-floor", type=float, default=None, help="floor of the risk term's spread in the "
                   "planner's score (default: plan.PlannerConfig's)")
    p.add_argument("--goal-objective", choices=similarity.GOAL_OBJECTIVES, default=None,
                   help="the planner's goal term (default: plan.PlannerConfig's; the paper's is cosine)")


def add_protocol_args(p, candidates: int, iterations: int, episodes: int) -> None:
    p.add_argument("--episodes", type=int, default=episodes, help="episodes per method per route")
    p.add_argument("--candidates", type=int, default=candidates, help="CEM candidates per iteration (paper: 64)")
    p.add_argument("--iterations", type=int, default=iterations, help="CEM iterations (paper: 2)")
    p.add_argument("--replan-every", type=int, default=4, help="control steps between replans (paper: 4)")
    p.add_argument("--goal-radius", type=float, default=1.0, help="m: advance to the next goal within this")
    p.add_argument("--goal-spacing", type=float, default=GOAL_SPACING_M,
                   help="m of reference traversal between goal images")
    p.add_argument("--goals-dir", default=None, help="cache of recorded goal sets (default OUT/goals)")
    p.add_argument("--time-limit", type=float, default=None, help="s: override the routes' time limits")
    p.add_argument("--until-goal", type=int, default=None, help="drive each route only up to this route goal "
                   "(routes.section: its reference line and goals up to there, time limit scaled by length)")
    p.add_argument("--from-goal", type=int, default=None, help="drive each route only from this route goal on "
                   "(routes.from_goal; with --start-lateral: the rest of the route from beside that goal)")
    p.add_argument("--start-lateral", type=float, default=0.3, help="m: episodes start up to this beside the "
                   "route start (seeded uniform, the same for every method)")
    p.add_argument("--start-yaw", type=float, default=0.1, help="rad: ... and turned by up to this")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", type=int, default=None, help="split the worlds over devices: " + DEVICES_HELP)
    p.add_argument("--distributed", action="store_true", help=DISTRIBUTED_HELP)


def start_noise(args) -> dict:
    """``evaluate_routes``'s start-noise arguments from ``--start-lateral`` / ``--start-yaw``, checked."""
    if args.start_lateral < 0 or not 0 <= args.start_yaw <= math.pi:
        raise UserError(f"--start-lateral must be >= 0 and --start-yaw in [0, pi], got {args.start_lateral}, "
                        f"{args.start_yaw}")
    return {"start_lateral_m": args.start_lateral, "start_yaw_rad": args.start_yaw}


def worlds_mesh(args):
    """The mesh of ``--devices`` / ``--distributed`` over the worlds axis (None: one device). A closed loop
    runs in one process: several devices of one host are fine, several processes are refused (tried on
    this CPU with two processes: the second process's world reset failed on an array spanning both
    processes that reached the compiled reset as a constant; README, "Beyond one device")."""

    try:
        mesh = parallel.mesh_for(args.devices, parallel.WORLDS, args.distributed)
    except ValueError as e:
        raise UserError(str(e)) from e
    if jax.process_count() > 1:
        raise UserError(f"the closed loop runs in one process ({jax.process_count()} were started): "
                         "use --devices on one host; multi-process closed loop is not supported yet")
    return mesh


def _register_eval(add) -> None:
    c = add(('eval', 'closed-loop'))
    c.add_argument("--ckpt", nargs="*", default=[], help="checkpoint folders or training run folders (none: only the "
                   "model-free methods of --controllers)")
    c.add_argument("--encoder", default="patch_conv", help="with no --ckpt: the encoder of the goal images")
    c.add_argument("--encoder-weights", default=None, help="with no --ckpt: its weights file, if it needs one")
    c.add_argument("--dataset", default=None, help="the dataset the checkpoints were trained on (default: the one "
                   "recorded in the checkpoint)")
    c.add_argument("--route", nargs="+", default=["forest"], help="park, forest, hill")
    c.add_argument("--robot", choices=ROBOTS, default="husky",
                   help="the simulated robot: husky (wheeled) or anymal (legged); checkpoints must be trained on it")
    c.add_argument("--lambda-fail", type=float, nargs="+", default=[1.0], help="risk weight(s) of the score")
    _planner_args(c)
    c.add_argument("--controllers", nargs="*", default=list(CONTROLLER_BY_KIND), choices=list(CONTROLLER_BY_KIND),
                   help="model-free methods to run alongside (none: --controllers)")
    c.add_argument("--out", required=True, help="report folder (report.md, metrics.json, figures, video)")
    add_protocol_args(c, candidates=64, iterations=2, episodes=10)
    c.set_defaults(func=cmd_eval_closed_loop)
    f = add(('eval', 'fidelity'))
    f.add_argument("--ckpt", nargs="+", required=True, help="checkpoint or training run folders (one encoder)")
    f.add_argument("--dataset", default=None, help="their dataset (default: the one recorded in the checkpoint)")
    f.add_argument("--route", nargs="+", default=["park", "forest", "hill"])
    f.add_argument("--robot", choices=ROBOTS, default="husky",
                   help="the simulated robot the checkpoints were trained on: the ranking half drives it")
    f.add_argument("--until-goal", type=int, default=None, help="only each route's section up to this route goal")
    f.add_argument("--from-goal", type=int, default=None, help="only the rest of each route from this route goal "
                   "(routes.from_goal): states on its last segments, with the goal images recorded for that part")
    f.add_argument("--out", required=True, help="folder: fidelity.json, fidelity_loss.png, fidelity_ranking.png")
    f.add_argument("--batches", type=int, default=16, help="held-out batches for the offline half")
    f.add_argument("--batch-size", type=int, default=16)
    f.add_argument("--candidates", type=int, default=64, help="candidates per state (the planner's first CEM "
                   "iteration)")
    f.add_argument("--worlds", type=int, default=8, help="reference-follower drives per route")
    f.add_argument("--snapshots", type=int, default=4, help="states taken per drive")
    f.add_argument("--snapshot-every", type=float, default=4.0, help="s of driving between states")
    f.add_argument("--start-yaw", type=float, default=0.1, help="rad: drives start turned by up to this from the "
                   "route (uniform); larger values score states off the route's heading, where a closed loop "
                   "that veered off plans")
    f.add_argument("--start-lateral", type=float, default=0.3, help="m: ... and shifted sideways by up to this")
    f.add_argument("--no-start-state", action="store_true", help="do not score the drives' first state")
    f.add_argument("--save-tokens", action="store_true",
                   help="also write every candidate's true and predicted endpoint tokens and the goal tokens into "
                   "OUT/ranking_ROUTE.npz (float16), to score other goal terms on the same states")
    f.add_argument("--driver", default="reference", choices=["reference", "model"],
                   help="who drives between the scored states: 'reference' (the reference-line follower) or "
                   "'model' (the first --ckpt, planning in closed loop as eval closed-loop does: the states its "
                   "own closed loop visits)")
    _planner_args(f)
    f.add_argument("--goals-dir", default=None, help="cache of recorded goal sets (default OUT/goals)")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=cmd_eval_fidelity)
    p = add(('eval', 'physical'))
    p.add_argument("--ckpt", nargs="+", required=True, help="checkpoint or training run folders (one dataset; "
                   "several of one variant are its seeds)")
    p.add_argument("--dataset", default=None, help="their dataset (default: the one recorded in the checkpoint)")
    p.add_argument("--out", required=True, help="folder: physical.json, physical_future.png, physical.md")
    p.add_argument("--horizon-steps", type=int, default=None, help="rollout steps (default: the training horizon "
                   "H; more rolls out beyond it)")
    p.add_argument("--batches", type=int, default=32, help="held-out batches")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out samples (the same for every model)")
    p.set_defaults(func=cmd_eval_physical)
    o = add(('eval', 'open-loop'))
    o.add_argument("--ckpt", nargs="*", default=[], help="checkpoint or training run folders (one dataset)")
    o.add_argument("--dataset", default=None, help="the dataset (default: the one recorded in the first checkpoint)")
    o.add_argument("--out", required=True, help="folder: open_loop.json, open_loop.md, open_loop_examples.png, and "
                   "queries.json unless --queries-file is given")
    o.add_argument("--queries", type=int, default=None, help="how many queries to draw (default and paper: 100; "
                   "a reused query file must hold this many)")
    o.add_argument("--queries-file", default=None, help="reuse (or write) the queries here, so that models "
                   "evaluated apart get identical queries")
    o.add_argument("--horizon-s", type=float, default=None, help="s from the present to the goal image (default "
                   "and paper: 3.2; a reused query file must have this horizon, and these step durations)")
    o.add_argument("--step-durations", type=float, nargs="+", default=None, help="the plan's 8 step durations, "
                   "summing to --horizon-s (default: 8 equal steps)")
    o.add_argument("--candidates", type=int, default=64)
    o.add_argument("--iterations", type=int, default=2)
    o.add_argument("--lambda-fail", type=float, default=0.0, help="risk weight (paper's table: 0, goal similarity "
                   "alone)")
    o.add_argument("--seed", type=int, default=0, help="seed of the queries and of the planner's keys")
    o.set_defaults(func=cmd_eval_open_loop)


def _register_bench_goal_signal(add) -> None:
    """``feelwm bench goal-signal``."""
    b = add(('bench', 'goal-signal'))
    b.add_argument("--encoders", nargs="+", default=["patch_conv", "patch_dct", "patch_pool", "patch_randproj",
                                                     "patch_pca", "patch_pca_white"])
    b.add_argument("--grids", type=int, nargs="+", default=[4, 8], help="patch grids of the training-free ones")
    b.add_argument("--dim", type=int, default=64, help="token width of the patch encoders")
    b.add_argument("--objectives", nargs="+", default=[plan.PlannerConfig.goal_objective],
                   choices=similarity.GOAL_OBJECTIVES, help="goal terms to score with (default: the planner's)")
    b.add_argument("--route", nargs="+", default=["park", "forest", "hill"])
    b.add_argument("--terrain-seed", type=int, default=0, help="the world the encoders are judged on")
    b.add_argument("--fit-seeds", type=int, nargs="+", default=[1, 2], help="terrain seeds the PCAs are fitted on")
    b.add_argument("--point-spacing", type=float, default=1.0, help="m between reference points")
    b.add_argument("--perturbations", type=int, default=2, help="perturbed poses per reference point")
    b.add_argument("--conv-weights", default=None, help="a trained patch_conv (default: envs/encoders)")
    b.add_argument("--camera-mount", choices=["gimbal", "fixed"], default="gimbal")
    b.add_argument("--dinov2-weights", default=None, help="also DINOv2 from this local file (224 px renders: slow)")
    b.add_argument("--basin-offsets", type=float, nargs="+", default=list(BasinConfig.offsets_m),
                   help="m sideways from the line (left positive) of the off-line basin measurement")
    b.add_argument("--no-basin", action="store_true", help="skip the off-line basin measurement")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", default=None, help="also write the JSON here")
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.set_defaults(func=cmd_bench_goal_signal)


def _register_fit_encoder(add) -> None:
    """``feelwm fit-encoder``."""
    f = add(('fit-encoder',))
    f.add_argument("--out", default=None, help="safetensors file (default: envs/encoders/patch_conv.safetensors)")
    f.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="terrain seeds to render views on")
    f.add_argument("--repeats", type=int, default=3, help="passes over each route per seed")
    f.add_argument("--route", nargs="+", default=["park", "forest", "hill"])
    f.add_argument("--steps", type=int, default=3000)
    f.add_argument("--batch-size", type=int, default=16, help="ranking groups per step")
    f.add_argument("--grid", type=int, default=4)
    f.add_argument("--dim", type=int, default=64)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--approach", action="store_true",
                   help="also train on approach groups (speed x yaw-rate arcs), alternating with the arc groups: "
                        "halves the approach regret, costs arc choice and heading sweep (README)")
    f.add_argument("--basin", action="store_true",
                   help="also train on arcs from poses up to 3 m beside the line (the off-line basin's groups)")
    f.set_defaults(func=cmd_fit_encoder)


def cmd_bench_closed_loop(args) -> int:
    try:
        result = closed_loop_bench.bench_closed_loop(
            tuple(args.worlds), steps=args.steps, reps=args.reps, part_reps=args.part_reps, preset=args.preset,
            candidates=args.candidates, iterations=args.iterations, budget_s=args.budget_s, devices=args.devices)
    except ValueError as err:
        raise UserError(str(err)) from err
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def _register_bench_closed_loop(add) -> None:
    """``feelwm bench closed-loop``."""

    b = add(('bench', 'closed-loop'))
    b.add_argument("--worlds", type=int, nargs="+", default=[1, 16, 64])
    b.add_argument("--steps", type=int, default=8, help="control steps per timed run (replan every 4)")
    b.add_argument("--reps", type=int, default=2, help="timed runs of the whole loop (median)")
    b.add_argument("--part-reps", type=int, default=3, help="timed calls of each part alone (median)")
    b.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    b.add_argument("--candidates", type=int, default=16)
    b.add_argument("--iterations", type=int, default=1)
    b.add_argument("--budget-s", type=float, default=None,
                   help="skip a world count estimated (from the smaller one) to take longer than this")
    b.add_argument("--devices", type=int, default=None, help="also time the loop with its worlds split over N "
                   "devices (on CPU: XLA_FLAGS=--xla_force_host_platform_device_count=N)")
    b.add_argument("--json", action="store_true", help="one-line JSON")
    b.set_defaults(func=cmd_bench_closed_loop)


def register(add) -> None:
    _register_eval(add)
    _register_bench_goal_signal(add)
    _register_fit_encoder(add)
    _register_bench_closed_loop(add)
