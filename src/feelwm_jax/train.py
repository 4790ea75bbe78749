"""Training: scheduled sampling, AdamW, a jitted donating train step, an eval step, the loop and a whole
run (``run_training``: resume, held-out evaluation before and after, summary.json).

The train step is a pure function of (state, batch, pos_weight); its randomness (the per-sample
teacher-forcing decisions and dropout) is ``fold_in(key(seed), step)``, so a run resumed from a
checkpoint continues bit-for-bit given the same data order.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from feelwm_jax import checkpoint, model, parallel
from feelwm_jax.batch import Batch, Views, check_batch
from feelwm_jax.config import Config, TrainConfig
from feelwm_jax.losses import action_contrast_loss, failure_loss, pos_weight_from_frequency, total_loss, visual_loss
from feelwm_jax.plan import planner_prior_actions
from feelwm_jax.stats import roc_auc


class TrainState(NamedTuple):
    params: dict  # model parameters
    opt_state: Any  # optax state of the chain (clip, adamw)
    step: jax.Array  # [] int32, updates applied so far


class NonFiniteLossError(RuntimeError):
    """Raised by ``train_loop`` when a step produced a NaN/inf loss or gradient."""


class RunRefused(ValueError):
    """``run_training`` will not write into this run folder (it holds another run, or nothing intact)."""


# ----------------------------------------------------------------------------------------------
# Schedules and optimizer


def teacher_forcing_prob(step, total_steps: int, cfg: TrainConfig) -> jax.Array:
    """tf_start for the first tf_hold_frac of training, linear to tf_end by tf_decay_end_frac."""
    frac = jnp.asarray(step, jnp.float32) / max(total_steps, 1)
    span = max(cfg.tf_decay_end_frac - cfg.tf_hold_frac, 1e-9)
    ramp = jnp.clip((frac - cfg.tf_hold_frac) / span, 0.0, 1.0)
    return cfg.tf_start + (cfg.tf_end - cfg.tf_start) * ramp


def warmup_steps(cfg: TrainConfig, total_steps: int) -> int:
    """One warm-up epoch of ``epochs``, in steps."""
    return max(1, round(total_steps * cfg.warmup_epochs / cfg.epochs))


def learning_rate_schedule(cfg: TrainConfig, total_steps: int) -> optax.Schedule:
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=warmup_steps(cfg, total_steps),
        decay_steps=max(total_steps, warmup_steps(cfg, total_steps) + 1),
        end_value=0.0,
    )


def decay_mask(params) -> Any:
    """Weight decay on dense/conv kernels (leaves named ``w``) only: not norms, biases, embeddings."""

    def is_kernel(path, _leaf):
        last = path[-1]
        return getattr(last, "key", None) == "w"

    return jax.tree_util.tree_map_with_path(is_kernel, params)


def clip_by_module_norm(max_norm: float) -> optax.GradientTransformation:
    """Global-norm clipping applied to each top-level entry of the gradient dict on its own."""
    clip = optax.clip_by_global_norm(max_norm)

    def update(updates, state, params=None):
        del params
        return {k: clip.update(v, clip.init(v))[0] for k, v in updates.items()}, state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(cfg: TrainConfig, total_steps: int) -> optax.GradientTransformation:
    clip = (optax.clip_by_global_norm(cfg.grad_clip_norm) if cfg.grad_clip_scope == "global"
            else clip_by_module_norm(cfg.grad_clip_norm))
    return optax.chain(
        clip,
        optax.adamw(
            learning_rate_schedule(cfg, total_steps),
            b1=cfg.adam_b1,
            b2=cfg.adam_b2,
            weight_decay=cfg.weight_decay,
            mask=decay_mask,
        ),
    )


def init_train_state(key, cfg: Config, optimizer: optax.GradientTransformation) -> TrainState:
    params = model.init_params(key, cfg.model)
    return TrainState(params, optimizer.init(params), jnp.zeros((), jnp.int32))


# ----------------------------------------------------------------------------------------------
# Steps


def batched_forward(params, cfg: Config, batch: Batch, teacher_force: jax.Array, keys) -> model.StepOutput:
    """vmap of ``model.forward_train`` over the batch; teacher_force [B] bool, keys [B] or None."""
    fwd = lambda tok, pro, act, tf, k: model.forward_train(params, cfg.model, tok, pro, act, tf, k)
    return jax.vmap(fwd)(batch.tokens, batch.proprio, batch.actions, teacher_force, keys)


def counterfactual_loss(params, cfg: Config, views: Views) -> tuple[jax.Array, jax.Array | None]:
    """(visual, risk) losses of the counterfactual samples, rolled out as the planner rolls out (no teacher
    forcing: only the context is recorded; no dropout). Visual: the autoregressive endpoint against the rendered
    endpoint view, on the samples that have one. Risk (None without labels or a failure head, or at weight 0):
    the failure head's unweighted BCE on the hazard labels of every step of every sample, rendered or not (the
    planner averages all H steps' risk)."""
    c = views.tokens.shape[0]
    out = batched_forward(params, cfg, Batch(views.tokens, views.proprio, views.actions, None, None, None),
                          jnp.zeros((c,), bool), None)
    has_view = jnp.ones((c,)) if views.has_view is None else views.has_view
    l_vis = visual_loss(out.tokens[:, -1:], views.end_tokens[:, None], has_view[:, None], cfg.train.cosine_weight)
    if views.labels is None or out.risk_logit is None or cfg.train.counterfactual_risk_weight == 0:
        return l_vis, None
    return l_vis, failure_loss(out.risk_logit, views.labels, jnp.ones_like(views.labels), 1.0)


def make_train_step(cfg: Config, optimizer: optax.GradientTransformation, total_steps: int,
                    mesh: Mesh | None = None) -> Callable:
    """Jitted ``train_step(state, batch, pos_weight) -> (state, metrics)``; donates ``state``.

    Non-finite losses or gradients leave the state unchanged and set ``metrics['finite']`` to 0,
    so the host can stop with the last good parameters intact.
    With a ``mesh`` (``parallel.make_mesh``): data-parallel; each batch is split over the mesh axis (the
    global batch is what the caller passes), the state stays replicated, and XLA averages the gradients.
    The step's randomness is drawn for the global batch, so it matches the one-device step.
    """
    base_key = jax.random.key(cfg.train.seed)

    def train_step(state: TrainState, batch: Batch, pos_weight) -> tuple[TrainState, dict]:
        check_batch(batch, cfg.model)
        b = batch.tokens.shape[0]
        step_key = jax.random.fold_in(base_key, state.step)
        k_tf, k_drop = jax.random.split(step_key)  # as before the contrast existed: default runs draw the same
        k_other = jax.random.fold_in(step_key, 2)
        tf_prob = teacher_forcing_prob(state.step, total_steps, cfg.train)
        # ONE teacher-forcing decision per sample, for its whole multi-step rollout.
        teacher_force = jax.random.bernoulli(k_tf, tf_prob, (b,))
        keys = jax.random.split(k_drop, b) if cfg.model.dropout > 0 else None

        contrast = cfg.train.action_contrast_weight
        other = (batch._replace(actions=planner_prior_actions(k_other, batch.actions, cfg.model.context_frames))
                 if contrast > 0 else None)

        def loss_fn(params):
            outputs = batched_forward(params, cfg, batch, teacher_force, keys)
            loss, terms = total_loss(outputs, batch, cfg.model, cfg.train, pos_weight)
            if other is not None:  # the same samples, teacher forcing and dropout, other actions
                other_out = batched_forward(params, cfg, other, teacher_force, keys)
                l_con, wins = action_contrast_loss(outputs.tokens, other_out.tokens,
                                                   batch.tokens[:, cfg.model.context_frames:], batch.valid,
                                                   cfg.train.action_contrast_temperature)
                loss = loss + contrast * l_con
                terms = {**terms, "contrast": l_con, "contrast_wins": jax.lax.stop_gradient(wins)}
            if batch.views is not None and cfg.train.counterfactual_weight > 0:
                l_cf, l_cf_risk = counterfactual_loss(params, cfg, batch.views)
                loss = loss + cfg.train.counterfactual_weight * l_cf
                if l_cf_risk is not None:
                    loss = loss + cfg.train.counterfactual_risk_weight * l_cf_risk
                    terms = {**terms, "views_risk": l_cf_risk}
                terms = {**terms, "views": l_cf}
            return loss, terms

        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        new = TrainState(params, opt_state, state.step + 1)
        new = jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, state)
        metrics = {
            "loss": loss,
            **{f"loss_{k}": v for k, v in terms.items()},
            "grad_norm": grad_norm,
            "tf_prob": tf_prob,
            "tf_fraction": jnp.mean(teacher_force.astype(jnp.float32)),
            "finite": finite.astype(jnp.float32),
        }
        return new, metrics

    return _place(train_step, mesh, donate=True)


def _place(step: Callable, mesh: Mesh | None, donate: bool = False) -> Callable:
    """``step(state_or_params, batch, pos_weight)`` jitted; with a mesh, sharded as ``make_train_step`` says."""
    if mesh is None:
        return jax.jit(step, donate_argnums=0 if donate else ())
    repl, split = parallel.replicated(mesh), parallel.leading(mesh)
    jitted = jax.jit(step, in_shardings=(repl, split, repl), out_shardings=repl,
                     donate_argnums=0 if donate else ())

    def sharded(state, batch: Batch, pos_weight):
        return jitted(state, parallel.shard_leading(batch, mesh), parallel.replicate(pos_weight, mesh))

    sharded.jitted = jitted  # for compile-cache checks (one program per batch shape)
    return sharded


def make_eval_step(cfg: Config, mesh: Mesh | None = None) -> Callable:
    """Jitted ``eval_step(params, batch, pos_weight) -> (metrics, outputs)``.

    Evaluates the rollout the planner uses: no dropout, no teacher forcing. ``mesh``: as for
    ``make_train_step`` (the outputs come back replicated).
    """

    def eval_step(params, batch: Batch, pos_weight):
        check_batch(batch, cfg.model)
        b = batch.tokens.shape[0]
        outputs = batched_forward(params, cfg, batch, jnp.zeros((b,), bool), None)
        loss, terms = total_loss(outputs, batch, cfg.model, cfg.train, pos_weight)
        return {"loss": loss, **{f"loss_{k}": v for k, v in terms.items()}}, outputs

    return _place(eval_step, mesh)


# ----------------------------------------------------------------------------------------------
# The loop


def train_loop(
    state: TrainState,
    train_step: Callable,
    batches: Iterable[Batch],
    *,
    num_steps: int,
    pos_weight: float,
    log_every: int = 50,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 0,
    config: Config | None = None,
    checkpoint_extra: dict | None = None,
    log: Callable[[str], None] = print,
) -> tuple[TrainState, list[dict]]:
    """Run ``train_step`` until ``state.step == num_steps``, drawing one batch per step.

    ``batches`` must yield the batches for steps state.step, state.step + 1, ... (resume by
    starting the iterator at the checkpoint's step). Prints steps/s and every loss term every
    ``log_every`` steps, checkpoints every ``checkpoint_every`` steps and at the end. A non-finite
    loss raises NonFiniteLossError and leaves the last good checkpoint in place.
    Returns the final state and the per-step metrics history (host floats).
    """
    if checkpoint_dir is not None and config is None:
        raise ValueError("checkpointing needs the run's config")
    history: list[dict] = []
    start = int(state.step)
    last_ckpt = None
    t_log, n_log = time.perf_counter(), 0
    it = iter(batches)
    pw = jnp.asarray(pos_weight, jnp.float32)

    def save(s: TrainState) -> Path:
        return checkpoint.save_checkpoint(checkpoint_dir, s, config, extra=checkpoint_extra)

    for step_i in range(start, num_steps):
        try:
            batch = next(it)
        except StopIteration:
            log(f"batch source ended at step {step_i}")
            break
        state, metrics = train_step(state, batch, pw)
        m = {k: float(v) for k, v in jax.device_get(metrics).items()}
        m["step"] = step_i + 1
        history.append(m)
        n_log += 1
        if not m["finite"]:
            where = f"; last good checkpoint: {last_ckpt}" if last_ckpt else ""
            raise NonFiniteLossError(
                f"non-finite loss or gradient at step {step_i + 1} (loss={m['loss']}, "
                f"grad_norm={m['grad_norm']}); training stopped, parameters before the step kept{where}"
            )
        done = step_i + 1 == num_steps
        if log_every and ((step_i + 1) % log_every == 0 or done or step_i == start):
            dt = time.perf_counter() - t_log
            terms = "  ".join(f"{k[5:]} {m[k]:.4f}" for k in m if k.startswith("loss_"))
            rate = f"compiled+ran in {dt:.1f} s" if step_i == start else f"{n_log / max(dt, 1e-9):7.1f} steps/s"
            log(
                f"step {step_i + 1:>6}/{num_steps}  {rate}  "
                f"loss {m['loss']:.4f}  {terms}  tf {m['tf_prob']:.2f}  |g| {m['grad_norm']:.3f}"
            )
            t_log, n_log = time.perf_counter(), 0
        if checkpoint_dir is not None and (
            done or (checkpoint_every and (step_i + 1) % checkpoint_every == 0)
        ):
            last_ckpt = save(state)
    return state, history


def summarize(history: list[dict], last: int = 10) -> dict[str, float]:
    """Mean of each metric over the last ``last`` steps (NaN-free by construction of the loop)."""
    if not history:
        return {}
    tail = history[-last:]
    return {k: float(np.mean([h[k] for h in tail])) for k in tail[0] if k != "step"}


# ----------------------------------------------------------------------------------------------
# A whole run


def evaluate_held_out(eval_step: Callable, params, source, pos_weight, num_batches: int, physical: bool,
                      min_each: int = 20, max_batches: int = 200) -> dict:
    """Held-out losses averaged over ``num_batches`` batches and, for models with physical heads, the failure
    AUC. Failures are rare, so a few batches often hold no unsafe step and the AUC would be undefined: the
    AUC keeps drawing held-out batches until it has ``min_each`` unsafe and safe valid steps (or
    ``max_batches`` batches). ``failure_auc`` is None when the held-out data has only one class then;
    ``failure_auc_counts`` says what it was computed on."""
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


def source_change(stored: dict | None, current: dict) -> str:
    """What differs between the data source a run was trained on and the one given now ('' if none).
    The dataset's path is not compared: a dataset moved to another folder is the same data."""
    if stored is None:  # checkpoints written before the source was recorded
        return ""
    current = json.loads(json.dumps(current))  # as stored in meta.json
    keys = sorted((set(stored) | set(current)) - {"path"})
    diff = [f"{k}: {stored.get(k)!r} != {current.get(k)!r}" for k in keys if stored.get(k) != current.get(k)]
    return "; ".join(diff)


def _resume_point(ckpt_dir: Path, resume: bool, steps: int, source_desc: dict) -> Path | None:
    """The checkpoint a run continues from (None: a fresh run); RunRefused when the folder holds a run this one
    must not overwrite or continue."""
    existing = checkpoint.latest_checkpoint(ckpt_dir)
    if existing is None:
        return None
    if not resume:
        raise RunRefused(f"{ckpt_dir} already holds checkpoints ({existing.name}); pass --resume to continue "
                         "that run or choose another --out")
    try:  # a damaged newest checkpoint (cut short, overwritten) falls back to the newest intact one
        existing = checkpoint.latest_intact_checkpoint(ckpt_dir)
    except checkpoint.DamagedCheckpointError as err:
        raise RunRefused(f"cannot resume: {err}") from err
    extra = checkpoint.read_meta(existing)["extra"]
    if extra.get("total_steps") != steps:
        raise RunRefused(f"{existing} belongs to a {extra.get('total_steps')}-step run; "
                         f"resume it with --steps {extra.get('total_steps')}")
    changed = source_change(extra.get("source"), source_desc)
    if changed:
        raise RunRefused(f"{existing} was trained on another data source ({changed}); resuming on this one "
                         "would mix two runs: choose another --out")
    return existing


def _warm_start(init_from: str | Path, source_desc: dict, log: Callable[[str], None]) -> dict:
    """The checkpoint a run warm-starts from (``--init-from``), as recorded: {"checkpoint", "step"}; RunRefused
    when there is none. Its optimizer state and step are not taken."""
    try:
        path = checkpoint.resolve_checkpoint(init_from)
        meta = checkpoint.read_meta(path)
    except (FileNotFoundError, ValueError) as err:
        raise RunRefused(f"--init-from: {err}") from err
    changed = source_change(meta["extra"].get("source"), source_desc)
    if changed:
        log(f"note: {path} was trained on another data source ({changed})")
    return {"checkpoint": str(path), "step": int(meta.get("step", -1))}


def run_training(cfg: Config, source, out: str | Path, *, steps: int, resume: bool = False,
                 init_from: str | Path | None = None, mesh: Mesh | None = None, log_every: int = 50,
                 checkpoint_every: int = 500, eval_batches: int = 4, log: Callable[[str], None] = print) -> dict:
    """Train ``cfg`` on ``source`` (``data.sources.open_source``) for ``steps`` optimizer steps into the run
    folder ``out`` (checkpoints/, summary.json) and return the summary.

    With ``resume`` an interrupted run continues from its newest intact checkpoint, bit for bit; a folder
    holding another run (other step count, other data source, or checkpoints without ``resume``) raises
    RunRefused. ``init_from`` (a checkpoint or run folder) warm-starts a fresh run from its parameters with a
    new optimizer state and schedule over ``steps``; resuming such a run needs the same ``init_from``.
    Held-out losses and the failure AUC are measured before and after. ``mesh``: data-parallel
    over its ``data`` axis (``parallel.mesh_for``). A non-finite loss raises NonFiniteLossError, keeping the
    last good checkpoint.
    """
    if steps < 1:
        raise RunRefused("--steps must be >= 1")
    if mesh is not None:
        try:
            parallel.check_divisible(cfg.train.batch_size, mesh, "--batch-size")
        except ValueError as err:
            raise RunRefused(str(err)) from err
    out = Path(out)
    ckpt_dir = out / "checkpoints"
    source_desc = source.describe()
    optimizer = make_optimizer(cfg.train, steps)
    state = init_train_state(jax.random.key(cfg.train.seed), cfg, optimizer)
    existing = _resume_point(ckpt_dir, resume, steps, source_desc)
    warm = None if init_from is None else _warm_start(init_from, source_desc, log)
    if warm is not None and existing is None:  # a resumed run has its own parameters
        try:
            params, _ = checkpoint.load_params(warm["checkpoint"], cfg.model)
        except (ValueError, checkpoint.DamagedCheckpointError) as err:
            raise RunRefused(f"--init-from: {err}") from err
        state = state._replace(params=params, opt_state=optimizer.init(params))
        log(f"warm start from {warm['checkpoint']} (its step {warm['step']}); new optimizer and schedule")
    if existing is not None:
        stored_warm = checkpoint.read_meta(existing)["extra"].get("init_from")
        if stored_warm != warm:
            raise RunRefused(f"{existing} was started with --init-from {stored_warm and stored_warm['checkpoint']}; "
                             f"resume it with the same --init-from")
        state, _ = checkpoint.load_checkpoint(existing, cfg, jax.eval_shape(lambda: state))
        log(f"resuming from {existing} at step {int(state.step)}")
    if mesh is not None:  # parameters and optimizer state live on every device
        state = parallel.replicate(state, mesh)
    pos_weight = pos_weight_from_frequency(source.positive_fraction)
    train_step = make_train_step(cfg, optimizer, steps, mesh)
    eval_step = make_eval_step(cfg, mesh)
    physical = cfg.model.physical_heads
    devices = parallel.describe(mesh)
    where = "" if mesh is None else f", data-parallel over {devices['devices']} {devices['platform']} devices"
    log(f"feelwm train: preset {cfg.name}, variant {cfg.model.variant}, {steps} steps, "
        f"batch {cfg.train.batch_size}, positive fraction {source.positive_fraction:.3f} "
        f"(pos_weight {pos_weight:.2f}), out {out}{where}")
    initial = evaluate_held_out(eval_step, state.params, source, pos_weight, eval_batches, physical)
    t0 = time.perf_counter()
    state, history = train_loop(
        state, train_step, source.iterate(int(state.step)), num_steps=steps, pos_weight=pos_weight,
        log_every=log_every, checkpoint_dir=ckpt_dir, checkpoint_every=checkpoint_every, config=cfg,
        checkpoint_extra={"total_steps": steps, "source": source_desc, "init_from": warm}, log=log,
    )
    elapsed = time.perf_counter() - t0
    final = evaluate_held_out(eval_step, state.params, source, pos_weight, eval_batches, physical)
    summary = {
        "preset": cfg.name,
        "variant": cfg.model.variant,
        "steps": int(state.step),
        "batch_size": cfg.train.batch_size,
        "init_from": warm,
        "initial_loss": initial["loss"],
        "final_loss": final["loss"],
        **{k: v for k, v in final.items() if k.startswith("loss_") or k.startswith("failure_auc")},
        "initial_terms": {k: v for k, v in initial.items() if k.startswith("loss_")},
        "eval": "autoregressive rollout on held-out batches, no dropout",
        "train_loss_last": summarize(history).get("loss"),
        "steps_per_s_incl_compile": (len(history) / elapsed) if history else None,
        "devices": devices,
        "checkpoint": str(checkpoint.latest_checkpoint(ckpt_dir)),
    }
    if parallel.is_writer():  # one writer in a multi-process run
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
