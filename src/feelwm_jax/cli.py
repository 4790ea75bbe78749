"""The ``feelwm`` command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from feelwm_jax.config import tupleize


def _override(cfg, item: str, flag: str):
    """``cfg`` with one field set from ``FIELD=VALUE`` (bool: true/false; int, float, str; tuples: a JSON list)."""
    name, sep, text = item.partition("=")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    current = getattr(cfg, name, None)
    if not sep or name not in fields:
        raise SystemExit(f"error: {flag} {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
    try:
        if isinstance(current, tuple):
            try:
                value = tupleize(json.loads(text))
            except json.JSONDecodeError as e:
                raise ValueError(f"{name} is a tuple: give a JSON list, e.g. {list(current) or [[0.1, 0.5]]}") from e
            if not isinstance(value, tuple):
                raise ValueError(f"{name} is a tuple: give a JSON list, got {text!r}")
        elif isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{text!r} is not true or false")
            value = text.lower() in ("true", "1")
        else:
            value = type(current)(text)
        return dataclasses.replace(cfg, **{name: value})
    except ValueError as e:
        raise SystemExit(f"error: {flag} {item!r}: {e}") from e


def build_config(args):
    """The Config ``feelwm train`` builds from its arguments: preset, variant, batch size, seed, --model and
    --train-config overrides, and the proprio shape and target channels of --dataset."""
    from feelwm_jax.config import get_preset

    cfg = get_preset(args.preset)
    model = cfg.model.with_variant(args.variant)
    train = cfg.train
    if args.batch_size is not None:
        train = dataclasses.replace(train, batch_size=args.batch_size)
    if args.seed is not None:
        train = dataclasses.replace(train, seed=args.seed)
    for item in getattr(args, "model", None) or []:
        model = _override(model, item, "--model")
    for item in getattr(args, "train_config", None) or []:
        train = _override(train, item, "--train-config")
    if getattr(args, "dataset", None):
        # The proprio window's shape is the dataset's (the robot's sensors); the token shape must match the
        # encoder it was built with, which the dataset source checks.
        from feelwm_jax.data.dataset import DatasetError, load_manifest

        try:
            manifest = load_manifest(args.dataset)
        except DatasetError as e:
            raise SystemExit(f"error: {e}") from e
        model = dataclasses.replace(model, proprio_channels=len(manifest["proprio_channels"]),
                                    proprio_window=manifest["proprio_window"],
                                    num_targets=len(manifest["target_names"]))
    return dataclasses.replace(cfg, model=model, train=train)


def _make_source(args, cfg):
    """The batch source a run trains on. Each source offers iterate(start), batch(i, stream=1)
    for held-out evaluation, positive_fraction and a JSON-able description."""
    if args.synthetic:
        from feelwm_jax.synthetic import SyntheticSource

        src = SyntheticSource(cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed)
        return src, {"kind": "synthetic", "seed": cfg.train.seed}
    if args.dataset:
        from feelwm_jax.data.dataset import DatasetError
        from feelwm_jax.data.sampler import DatasetSource

        try:
            src = DatasetSource(args.dataset, cfg.model, batch_size=cfg.train.batch_size, seed=cfg.train.seed,
                                dts=cfg.train.step_durations_s, schedules=cfg.train.step_schedules_s)
        except DatasetError as e:
            raise SystemExit(f"error: {e}") from e
        return src, src.describe()
    raise SystemExit("feelwm train: choose a data source (--synthetic or --dataset DS)")


def _source_change(stored: dict | None, current: dict) -> str:
    """What differs between the data source a run was trained on and the one given now ('' if none).
    The dataset's path is not compared: a dataset moved to another folder is the same data."""
    if stored is None:  # checkpoints written before the source was recorded
        return ""
    current = json.loads(json.dumps(current))  # as stored in meta.json
    keys = sorted((set(stored) | set(current)) - {"path"})
    diff = [f"{k}: {stored.get(k)!r} != {current.get(k)!r}" for k in keys if stored.get(k) != current.get(k)]
    return "; ".join(diff)


def _evaluate(eval_step, params, source, pos_weight, num_batches: int, physical: bool, min_each: int = 20,
              max_batches: int = 200) -> dict:
    """Held-out losses averaged over ``num_batches`` batches and, for models with physical heads, the failure
    AUC. Failures are rare, so a few batches often hold no unsafe step and the AUC would be undefined: the
    AUC keeps drawing held-out batches until it has ``min_each`` unsafe and safe valid steps (or
    ``max_batches`` batches). ``failure_auc`` is None when the held-out data has only one class then;
    ``failure_auc_counts`` says what it was computed on."""
    import jax

    from feelwm_jax.metrics import roc_auc

    sums: dict[str, float] = {}
    labels, scores = [], []
    positives = negatives = 0
    i = 0
    while i < num_batches or (physical and min(positives, negatives) < min_each and i < max_batches):
        batch = source.batch(i, stream=1)
        metrics, outputs = eval_step(params, batch, pos_weight)
        if i < num_batches:
            for k, v in jax.device_get(metrics).items():
                sums[k] = sums.get(k, 0.0) + float(v) / num_batches
        if physical:
            mask = np.asarray(batch.valid) > 0
            labels.append(np.asarray(batch.labels)[mask])
            scores.append(np.asarray(outputs.risk_logit)[mask])
            positives += int(np.sum(labels[-1] > 0.5))
            negatives += int(np.sum(labels[-1] <= 0.5))
        i += 1
    if physical:
        both = positives > 0 and negatives > 0
        sums["failure_auc"] = float(roc_auc(np.concatenate(labels), np.concatenate(scores))) if both else None
        sums["failure_auc_counts"] = {"unsafe": positives, "safe": negatives, "batches": i}
    return sums


def cmd_train(args) -> int:
    import jax

    from feelwm_jax import checkpoint, parallel, train
    from feelwm_jax.losses import pos_weight_from_frequency

    if args.steps < 1:
        print("error: --steps must be >= 1", file=sys.stderr)
        return 2
    try:
        mesh = parallel.mesh_for(args.devices, parallel.DATA, args.distributed)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cfg = build_config(args)
    if mesh is not None:
        try:
            parallel.check_divisible(cfg.train.batch_size, mesh, "--batch-size")
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    out = Path(args.out)
    ckpt_dir = out / "checkpoints"
    source, source_desc = _make_source(args, cfg)
    total_steps = args.steps
    optimizer = train.make_optimizer(cfg.train, total_steps)
    state = train.init_train_state(jax.random.key(cfg.train.seed), cfg, optimizer)
    existing = checkpoint.latest_checkpoint(ckpt_dir)
    if existing is not None and not args.resume:
        print(f"error: {ckpt_dir} already holds checkpoints ({existing.name}); pass --resume to continue "
              "that run or choose another --out", file=sys.stderr)
        return 2
    if existing is not None:
        try:  # a damaged newest checkpoint (cut short, overwritten) falls back to the newest intact one
            existing = checkpoint.latest_intact_checkpoint(ckpt_dir)
        except checkpoint.DamagedCheckpointError as err:
            print(f"error: cannot resume: {err}", file=sys.stderr)
            return 2
        meta = checkpoint.read_meta(existing)
        if meta["extra"].get("total_steps") != total_steps:
            print(f"error: {existing} belongs to a {meta['extra'].get('total_steps')}-step run; "
                  f"resume it with --steps {meta['extra'].get('total_steps')}", file=sys.stderr)
            return 2
        changed = _source_change(meta["extra"].get("source"), source_desc)
        if changed:
            print(f"error: {existing} was trained on another data source ({changed}); resuming on this one "
                  "would mix two runs: choose another --out", file=sys.stderr)
            return 2
        state, meta = checkpoint.load_checkpoint(existing, cfg, jax.eval_shape(lambda: state))
        print(f"resuming from {existing} at step {int(state.step)}")
    if mesh is not None:  # parameters and optimizer state live on every device
        state = parallel.replicate(state, mesh)
    pos_weight = pos_weight_from_frequency(source.positive_fraction)
    train_step = train.make_train_step(cfg, optimizer, total_steps, mesh)
    eval_step = train.make_eval_step(cfg, mesh)
    physical = cfg.model.physical_heads
    devices = parallel.describe(mesh)
    where = "" if mesh is None else f", data-parallel over {devices['devices']} {devices['platform']} devices"
    print(f"feelwm train: preset {cfg.name}, variant {cfg.model.variant}, {total_steps} steps, "
          f"batch {cfg.train.batch_size}, positive fraction {source.positive_fraction:.3f} "
          f"(pos_weight {pos_weight:.2f}), out {out}{where}", flush=True)
    initial = _evaluate(eval_step, state.params, source, pos_weight, args.eval_batches, physical)
    t0 = time.perf_counter()
    start_step = int(state.step)
    try:
        state, history = train.train_loop(
            state, train_step, source.iterate(start_step), num_steps=total_steps, pos_weight=pos_weight,
            log_every=args.log_every, checkpoint_dir=ckpt_dir, checkpoint_every=args.checkpoint_every,
            config=cfg, checkpoint_extra={"total_steps": total_steps, "source": source_desc},
            log=lambda s: print(s, flush=True),
        )
    except train.NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - t0
    final = _evaluate(eval_step, state.params, source, pos_weight, args.eval_batches, physical)
    summary = {
        "preset": cfg.name,
        "variant": cfg.model.variant,
        "steps": int(state.step),
        "batch_size": cfg.train.batch_size,
        "initial_loss": initial["loss"],
        "final_loss": final["loss"],
        **{k: v for k, v in final.items() if k.startswith("loss_") or k.startswith("failure_auc")},
        "initial_terms": {k: v for k, v in initial.items() if k.startswith("loss_")},
        "eval": "autoregressive rollout on held-out batches, no dropout",
        "train_loss_last": train.summarize(history).get("loss"),
        "steps_per_s_incl_compile": (len(history) / elapsed) if history else None,
        "devices": devices,
        "checkpoint": str(checkpoint.latest_checkpoint(ckpt_dir)),
    }
    if parallel.is_writer():  # one writer in a multi-process run
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


def cmd_config(args) -> int:
    import jax

    from feelwm_jax import model
    from feelwm_jax.config import get_preset

    cfg = get_preset(args.preset)
    cfg = dataclasses.replace(cfg, model=cfg.model.with_variant(args.variant))
    shapes = jax.eval_shape(lambda: model.init_params(jax.random.key(0), cfg.model))
    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    print(json.dumps({**cfg.to_dict(), "num_params": n}, indent=2))
    return 0


def cmd_bench(args) -> int:
    from feelwm_jax import benchmarking

    if args.bench == "train-step":
        try:
            result = benchmarking.bench_train_step(args.presets, batch_size=args.batch_size, steps=args.iters,
                                                   devices=args.devices)
        except ValueError as err:  # a device count JAX does not have, or a batch it does not divide
            print(f"error: {err}", file=sys.stderr)
            return 2
    else:
        result = benchmarking.bench_planner(
            args.preset, candidates=args.candidates, iterations=args.iterations, envs=args.envs, reps=args.reps,
            with_torch=not args.no_torch, scaling_budget_s=args.scaling_budget_s,
            scaling_candidates=tuple(args.scaling_candidates), scaling_envs=tuple(args.scaling_envs),
        )
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from feelwm_jax import parallel
    from feelwm_jax.config import PRESETS, VARIANTS

    parser = argparse.ArgumentParser(prog="feelwm", description="Feel-WM world model in pure JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a world model and write checkpoints")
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
    t.add_argument("--devices", type=int, default=None, help="data-parallel: " + parallel.DEVICES_HELP)
    t.add_argument("--distributed", action="store_true", help=parallel.DISTRIBUTED_HELP)
    t.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override ModelConfig fields of the preset, e.g. residual_tokens=false head_coupling=joint")
    t.add_argument("--train-config", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override TrainConfig fields of the preset, e.g. grad_clip_scope=module learning_rate=1e-3")
    t.set_defaults(func=cmd_train)

    c = sub.add_parser("config", help="print a preset's config and parameter count")
    c.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    c.add_argument("--variant", choices=sorted(VARIANTS), default="full")
    c.set_defaults(func=cmd_config)

    b = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = b.add_subparsers(dest="bench", required=True)
    bt = bsub.add_parser("train-step", help="train_step compile time and samples/s")
    bt.add_argument("--presets", nargs="+", default=["tiny", "cpu"], choices=sorted(PRESETS))
    bt.add_argument("--batch-size", type=int, default=None, help="default: each preset's batch size")
    bt.add_argument("--iters", type=int, default=5, help="timed steady-state steps")
    bt.add_argument("--devices", type=int, default=None,
                    help="also time the data-parallel step over N devices (same process, same global batch)")
    bt.add_argument("--json", action="store_true", help="one-line JSON")
    bt.set_defaults(func=cmd_bench)
    bp = bsub.add_parser("planner", help="CEM replanning speed vs a PyTorch reference, and scaling")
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

    from feelwm_jax.encoders.cli import register as register_encoders

    register_encoders(sub, bsub)  # `feelwm encode` and `feelwm bench encoders`
    from feelwm_jax.sim.cli import register as register_sim

    register_sim(sub, bsub)  # `feelwm sim` and `feelwm bench sim`
    from feelwm_jax.data.cli_dataset import register as register_dataset

    register_dataset(sub)  # `feelwm build-dataset`
    from feelwm_jax.data.cli_dataset import register_import

    register_import(sub)  # `feelwm import ros`
    from feelwm_jax.data.collect import register as register_collect

    register_collect(sub, bsub)  # `feelwm collect`
    from feelwm_jax.eval.cli import register as register_eval
    from feelwm_jax.eval.cli import register_bench as register_goal_signal_bench
    from feelwm_jax.eval.cli import register_fit_encoder

    register_eval(sub)  # `feelwm eval closed-loop`
    register_goal_signal_bench(bsub)  # `feelwm bench goal-signal`
    register_fit_encoder(sub)  # `feelwm fit-encoder`
    from feelwm_jax.eval.bench import register_bench as register_closed_loop_bench

    register_closed_loop_bench(bsub)  # `feelwm bench closed-loop`
    from feelwm_jax.demo import register as register_demo

    register_demo(sub)  # `feelwm demo`
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
