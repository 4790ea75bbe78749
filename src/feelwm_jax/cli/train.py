"""``feelwm train``, ``feelwm config``, ``feelwm bench train-step`` and ``feelwm bench planner``."""

from __future__ import annotations

import dataclasses
import json
import sys

import jax
import numpy as np

from feelwm_jax import model, parallel, train
from feelwm_jax.bench import model as benchmarking
from feelwm_jax.cli import UserError
from feelwm_jax.config import PRESETS, VARIANTS, ConfigError, get_preset
from feelwm_jax.config import build_config as build
from feelwm_jax.data.dataset import DatasetError, load_manifest, model_shape
from feelwm_jax.data.sources import open_source


def build_config(args):
    """The Config ``feelwm train`` builds from its arguments: preset, variant, batch size, seed, --model and
    --train-config overrides, and the proprio shape and target channels of --dataset."""

    shape = None
    if getattr(args, "dataset", None):

        try:
            shape = model_shape(load_manifest(args.dataset))
        except DatasetError as e:
            raise UserError(str(e)) from e
    try:
        return build(args.preset, args.variant, batch_size=args.batch_size, seed=args.seed,
                     model_overrides=getattr(args, "model", None) or (),
                     train_overrides=getattr(args, "train_config", None) or (), data_shape=shape,
                     model_label="--model", train_label="--train-config")
    except ConfigError as e:
        raise UserError(str(e)) from e


def cmd_train(args) -> int:
    try:
        mesh = parallel.mesh_for(args.devices, parallel.DATA, args.distributed)
    except ValueError as err:
        raise UserError(str(err)) from err
    cfg = build_config(args)
    try:
        source = open_source(cfg, args.dataset, args.views, args.views_per_batch, args.risk_views_per_batch)
    except (DatasetError, ValueError) as err:  # unreadable data, or views without their weight (or the reverse)
        raise UserError(str(err)) from err
    try:
        summary = train.run_training(
            cfg, source, args.out, steps=args.steps, resume=args.resume, init_from=args.init_from, mesh=mesh,
            log_every=args.log_every,
            checkpoint_every=args.checkpoint_every, eval_batches=args.eval_batches,
            log=lambda s: print(s, flush=True))
    except (train.RunRefused, DatasetError) as err:
        raise UserError(str(err)) from err
    except train.NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


def cmd_config(args) -> int:
    cfg = get_preset(args.preset)
    cfg = dataclasses.replace(cfg, model=cfg.model.with_variant(args.variant))
    shapes = jax.eval_shape(lambda: model.init_params(jax.random.key(0), cfg.model))
    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    print(json.dumps({**cfg.to_dict(), "num_params": n}, indent=2))
    return 0


def cmd_bench(args) -> int:
    if args.bench == "train-step":
        try:
            result = benchmarking.bench_train_step(args.presets, batch_size=args.batch_size, steps=args.iters,
                                                   devices=args.devices, variant=args.variant,
                                                   model_overrides=tuple(args.model))
        except ValueError as err:  # a bad --model item (ConfigError), a device count JAX lacks, a batch it won't divide
            raise UserError(str(err)) from err
    else:
        result = benchmarking.bench_planner(
            args.preset, candidates=args.candidates, iterations=args.iterations, envs=args.envs, reps=args.reps,
            with_torch=not args.no_torch, scaling_budget_s=args.scaling_budget_s,
            scaling_candidates=tuple(args.scaling_candidates), scaling_envs=tuple(args.scaling_envs),
        )
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def register(add) -> None:
    t = add(('train',))
    src = t.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", action="store_true", help="train on the synthetic sequence source")
    src.add_argument("--dataset", default=None, help="train on a dataset folder built by feelwm build-dataset")
    t.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    t.add_argument("--variant", choices=sorted(VARIANTS), default="full")
    t.add_argument("--steps", type=int, required=True, help="total optimizer steps of the run")
    t.add_argument("--out", required=True, help="run folder (checkpoints/, summary.json)")
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--log-every", type=int, default=50)
    t.add_argument("--checkpoint-every", type=int, default=500)
    t.add_argument("--eval-batches", type=int, default=4)
    t.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    t.add_argument("--init-from", default=None, metavar="CKPT",
                   help="warm start: a fresh run from this checkpoint's (or run folder's latest) parameters, with a "
                        "new optimizer and schedule over --steps (the model config must match)")
    t.add_argument("--devices", type=int, default=None, help="data-parallel: " + parallel.DEVICES_HELP)
    t.add_argument("--distributed", action="store_true", help=parallel.DISTRIBUTED_HELP)
    t.add_argument("--views", default=None, metavar="DIR",
                   help="counterfactual endpoint views of --dataset (feelwm build-views), fitted with weight "
                        "--train-config counterfactual_weight=W")
    t.add_argument("--views-per-batch", type=int, default=8, help="counterfactual samples per step (with --views)")
    t.add_argument("--risk-views-per-batch", type=int, default=0,
                   help="risk-only samples per step from the views' risk pool (build-views --risk-candidates), "
                        "fitted with --train-config counterfactual_risk_weight=W; half of them hit an obstacle")
    t.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override ModelConfig fields of the preset, e.g. residual_tokens=false head_coupling=joint")
    t.add_argument("--train-config", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override TrainConfig fields of the preset, e.g. grad_clip_scope=module learning_rate=1e-3")
    t.set_defaults(func=cmd_train)

    c = add(('config',))
    c.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    c.add_argument("--variant", choices=sorted(VARIANTS), default="full")
    c.set_defaults(func=cmd_config)

    bt = add(('bench', 'train-step'))
    bt.add_argument("--presets", nargs="+", default=["tiny", "cpu"], choices=sorted(PRESETS))
    bt.add_argument("--batch-size", type=int, default=None, help="default: each preset's batch size")
    bt.add_argument("--iters", type=int, default=5, help="timed steady-state steps")
    bt.add_argument("--devices", type=int, default=None,
                    help="also time the data-parallel step over N devices (same process, same global batch)")
    bt.add_argument("--variant", choices=sorted(VARIANTS), default="full")
    bt.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="ModelConfig overrides of every preset timed, as feelwm train --model (e.g. depth=2)")
    bt.add_argument("--json", action="store_true", help="one-line JSON")
    bt.set_defaults(func=cmd_bench)
    bp = add(('bench', 'planner'))
    bp.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    bp.add_argument("--candidates", type=int, default=64)
    bp.add_argument("--iterations", type=int, default=2)
    bp.add_argument("--envs", type=int, default=1)
    bp.add_argument("--reps", type=int, default=5, help="timed replans per measurement")
    bp.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    bp.add_argument("--scaling-candidates", type=int, nargs="*", default=[16, 64, 256])
    bp.add_argument("--scaling-envs", type=int, nargs="*", default=[1, 16, 64])
    bp.add_argument("--scaling-budget-s", type=float, default=60.0,
                    help="skip scaling entries estimated to take longer than this")
    bp.add_argument("--json", action="store_true", help="one-line JSON")
    bp.set_defaults(func=cmd_bench)
