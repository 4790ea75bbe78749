"""The model's benchmarks: train-step and planner throughput (MFU against the in-process matmul peak), and
the FLOPs of one candidate step they count.

Every benchmark reports compile time and steady-state time separately, and a ratio against a
baseline measured in the same process (here: a dense matmul of similar size, for MFU).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import model, parallel, plan, planner_model, train
from feelwm_jax.bench.timing import machine, matmul_peak_gflops, progress, time_compiled
from feelwm_jax.config import ModelConfig, build_config, get_preset
from feelwm_jax.data.synthetic import SyntheticSource


def candidate_step_flops(cfg: ModelConfig, fast: bool = False) -> float:
    """Matmul FLOPs of one rollout step of one candidate, averaged over the H steps.

    Both paths run the last layer for the current frame only (``model.dynamics(current_only=True)``:
    keys and values for the whole window, queries and MLP for one frame). ``fast=False``: the plain step
    (every window frame through the other layers), what training and ``model.rollout`` run.
    ``fast=True``: what ``candidates.rollout_candidates`` runs per candidate (shared context frames are
    per robot, not per candidate, and left out). Counts dense layers, attention scores and heads; norms,
    FiLM and elementwise work are left out, so MFU computed from it slightly understates the work done.
    """
    t, n, e, d, s = cfg.context_frames, cfg.num_tokens, cfg.token_dim, cfg.width, cfg.tokens_per_frame
    hm = cfg.mlp_hidden
    total = 0.0
    for j in range(cfg.horizon):
        p = max(t - 1 - j, 0) if fast else 0
        q = t - p
        rows, keys = q * s, t * s
        full_layer = 2 * rows * (4 * d * d + 2 * d * hm) + 2 * 2 * rows * keys * d
        last = 2 * rows * 2 * d * d + 2 * s * (2 * d * d + 2 * d * hm) + 2 * 2 * s * keys * d
        total += (cfg.depth - 1) * full_layer + last
        total += 2 * q * n * e * d + 2 * n * d * e  # input projection of the frames run, visual head
        if cfg.resampler_latents:
            m = cfg.resampler_latents
            cross = lambda nq, nk: 2 * nq * 2 * d * d + 2 * nk * 2 * d * d + 4 * nq * nk * d + 4 * nq * d * hm
            total += q * cross(m, n) + cross(n, m)
    return total / cfg.horizon


def bench_train_step(presets: list[str], batch_size: int | None = None, steps: int = 5,
                     devices: int | None = None, variant: str = "full", model_overrides: tuple[str, ...] = ()) -> dict:
    """compile_s and steady-state samples/s of ``train_step`` per preset, with an MFU estimate.

    ``variant`` and ``model_overrides`` (``FIELD=VALUE``, as ``feelwm train --model``) time a training
    recipe rather than the bare preset, e.g. ``depth=2`` at batch 16.

    ``devices`` N > 1: each preset is also timed data-parallel over N devices (``train.make_train_step``
    with a mesh; the same global batch), in the same process, with the scaling efficiency
    (samples/s at N) / (N x samples/s at 1). MFU stays against one device's matmul peak.
    """

    peak = matmul_peak_gflops()
    mesh = None if devices is None or devices == 1 else parallel.make_mesh(devices, parallel.DATA)
    rows = []
    for name in presets:
        progress(f"train_step: {name}")
        cfg = build_config(name, variant, batch_size=batch_size, model_overrides=model_overrides,
                           model_label="--model")
        b = cfg.train.batch_size
        batch = SyntheticSource(cfg.model, batch_size=b).batch(0)
        optimizer = train.make_optimizer(cfg.train, 1000)
        state = train.init_train_state(jax.random.key(0), cfg, optimizer)
        step = train.make_train_step(cfg, optimizer, 1000)
        timing = time_compiled(step, (state, batch, jnp.float32(1.0)), steps, donate_first=True)
        # Forward + backward ~ 3x the forward matmul FLOPs, H steps per sample.
        flops = 3.0 * cfg.model.horizon * candidate_step_flops(cfg.model) * b
        achieved = flops / timing["step_s_median"] / 1e9
        row = {
            "preset": name,
            "variant": variant,
            "model_overrides": list(model_overrides),
            "batch_size": b,
            "compile_s": round(timing["compile_s"], 3),
            "step_ms_median": round(1e3 * timing["step_s_median"], 2),
            "samples_per_s": round(b / timing["step_s_median"], 2),
            "model_gflop_per_step": round(flops / 1e9, 3),
            "achieved_gflops": round(achieved, 2),
            "mfu": round(achieved / peak, 3),
        }
        if mesh is not None:
            progress(f"train_step: {name} data-parallel over {mesh.devices.size} devices")
            parallel.check_divisible(b, mesh, "batch size")
            sharded = train.make_train_step(cfg, optimizer, 1000, mesh)
            state = parallel.replicate(train.init_train_state(jax.random.key(0), cfg, optimizer), mesh)
            args = (state, parallel.shard_leading(jax.device_get(batch), mesh),
                    parallel.replicate(jnp.float32(1.0), mesh))
            t = time_compiled(sharded.jitted, args, steps, donate_first=True)
            rate = b / t["step_s_median"]
            row["sharded"] = {
                **parallel.describe(mesh),
                "compile_s": round(t["compile_s"], 3),
                "step_ms_median": round(1e3 * t["step_s_median"], 2),
                "samples_per_s": round(rate, 2),
                "speedup_vs_one_device": round(rate / row["samples_per_s"], 3),
                "scaling_efficiency": round(rate / row["samples_per_s"] / mesh.devices.size, 3),
            }
        rows.append(row)
    return {"benchmark": "train_step", "machine": machine(), "peak_gflops": round(peak, 2), "results": rows,
            "devices": parallel.describe(mesh)}


def _planner_inputs(cfg: ModelConfig, envs: int, seed: int = 0):
    """Random weights (FiLM made non-identity so candidates differ) and random robot contexts."""

    params = model.init_params(jax.random.key(seed), cfg)
    film_w = params["film"]["fc2"]["w"]
    params["film"]["fc2"]["w"] = 0.1 * jax.random.normal(jax.random.key(seed + 1), film_w.shape)
    t = cfg.context_frames
    k = jax.random.split(jax.random.key(seed + 2), 5)
    tokens = jax.random.normal(k[0], (envs, t, cfg.num_tokens, cfg.token_dim))
    proprio = jax.random.normal(k[1], (envs, t, cfg.proprio_window, cfg.proprio_channels))
    past = 0.1 * jax.random.uniform(k[2], (envs, t - 1, 4))
    goals = jax.random.normal(k[3], (envs, cfg.num_tokens, cfg.token_dim))
    keys = jax.random.split(k[4], envs)
    ctx = jax.jit(jax.vmap(lambda a, b, c: planner_model.model_context(params, cfg, a, b, c)))(tokens, proprio, past)
    return params, ctx, goals, keys, (tokens, proprio, past)


def _time_planner(cfg: ModelConfig, pcfg, envs: int, reps: int, fast: bool = True) -> dict:
    params, ctx, goals, keys, _ = _planner_inputs(cfg, envs)
    planner = planner_model.make_batched_planner(cfg, pcfg, fast=fast)
    timing = time_compiled(planner, (params, ctx, goals, keys, jnp.float32(1.0)), reps)
    cand_steps = envs * pcfg.num_candidates * pcfg.iterations * pcfg.horizon
    return {
        "candidates": pcfg.num_candidates,
        "envs": envs,
        "compile_s": round(timing["compile_s"], 3),
        "replan_ms_median": round(1e3 * timing["step_s_median"], 2),
        "candidate_steps_per_s": round(cand_steps / timing["step_s_median"], 1),
    }


def _torch_replans(cfg: ModelConfig, pcfg, inputs, reps: int, jax_plan, compile_rollout: bool) -> dict:
    """Time the PyTorch reference on the JAX run's own ``_planner_inputs`` (one robot after another,
    as the PyTorch codebases plan)."""
    import torch

    from feelwm_jax.bench.torch_reference import TorchFeelWM, cem_plan  # torch: a dev dependency only

    torch.set_grad_enabled(False)
    params, _, goals, keys, (tokens, proprio, past) = inputs
    envs = goals.shape[0]
    ref = TorchFeelWM(jax.device_get(params), cfg)
    as_t = lambda x: torch.from_numpy(np.array(x, np.float32))
    noise = [as_t(plan.sampling_noise(keys[b], pcfg)) for b in range(envs)]
    rollout = ref.rollout
    compile_s = None
    if compile_rollout:
        rollout = torch.compile(ref.rollout, dynamic=False)
    args = [(as_t(tokens[b]), as_t(proprio[b]), as_t(past[b]), as_t(goals[b]), noise[b]) for b in range(envs)]

    def replan():
        return [cem_plan(ref, rollout, *a[:4], a[4], pcfg, 1.0) for a in args]

    t0 = time.perf_counter()
    rates = replan()  # warm-up (and torch.compile's compilation)
    if compile_rollout:
        compile_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        replan()
        times.append(time.perf_counter() - t0)
    parity = float(max(np.abs(r.numpy() - np.asarray(jax_plan.rates[b])).max() for b, r in enumerate(rates)))
    return {"replan_ms_median": 1e3 * float(np.median(times)), "compile_s": compile_s, "plan_max_abs_diff": parity}


def bench_planner(
    preset: str,
    candidates: int = 64,
    iterations: int = 2,
    envs: int = 1,
    reps: int = 5,
    with_torch: bool = True,
    scaling_candidates: tuple[int, ...] = (16, 64, 256),
    scaling_envs: tuple[int, ...] = (1, 16, 64),
    scaling_budget_s: float = 60.0,
) -> dict:
    """Replanning speed of the compiled CEM against the PyTorch reference, with a scaling table.

    The PyTorch reference gets the same weights and the same sampling noise and must return the
    same plan (``torch_plan_max_abs_diff``) before its time counts. Scaling entries whose estimated
    run time exceeds ``scaling_budget_s`` are listed as skipped, with the estimate.
    """

    cfg = get_preset(preset).model.with_variant("full")
    pcfg = plan.PlannerConfig(num_candidates=candidates, iterations=iterations)
    peak = matmul_peak_gflops()
    inputs = _planner_inputs(cfg, envs)
    params, ctx, goals, keys, _ = inputs
    fast = planner_model.make_batched_planner(cfg, pcfg, fast=True)
    plain = planner_model.make_batched_planner(cfg, pcfg, fast=False)
    args = (params, ctx, goals, keys, jnp.float32(1.0))
    progress(f"{preset}: compiling and timing the compiled CEM ({candidates} x {iterations}, {envs} envs)")
    t_fast = time_compiled(fast, args, reps)
    progress(f"fast rollout: compile {t_fast['compile_s']:.1f} s, replan {1e3 * t_fast['step_s_median']:.1f} ms")
    t_plain = time_compiled(plain, args, reps)
    progress(f"plain rollout: replan {1e3 * t_plain['step_s_median']:.1f} ms")
    plan_fast, plan_plain = fast(*args), plain(*args)
    cand_steps = envs * candidates * iterations * pcfg.horizon
    flops = candidate_step_flops(cfg, fast=True)
    replan_s = t_fast["step_s_median"]
    achieved = flops * cand_steps / replan_s / 1e9
    result = {
        "benchmark": "planner",
        "machine": machine(),
        "preset": preset,
        "candidates": candidates,
        "iterations": iterations,
        "horizon": pcfg.horizon,
        "envs": envs,
        "compile_s": round(t_fast["compile_s"], 3),
        "replan_ms_median": round(1e3 * replan_s, 2),
        "candidate_steps_per_s": round(cand_steps / replan_s, 1),
        "flops_per_candidate_step": flops,
        "achieved_gflops": round(achieved, 2),
        "peak_gflops": round(peak, 2),
        "mfu": round(achieved / peak, 3),
        "plain_rollout_replan_ms": round(1e3 * t_plain["step_s_median"], 2),
        "plain_flops_per_candidate_step": candidate_step_flops(cfg, fast=False),
        "speedup_fast_vs_plain_rollout": round(t_plain["step_s_median"] / replan_s, 3),
        "fast_vs_plain_plan_max_abs_diff": float(jnp.max(jnp.abs(plan_fast.actions - plan_plain.actions))),
        "torch_eager_replan_ms": None,
        "speedup_vs_torch_eager": None,
        "torch_compile_replan_ms": None,
        "speedup_vs_torch_compile": None,
        "torch_plan_max_abs_diff": None,
        "torch_note": None,
    }
    if with_torch and jax.default_backend() == "cpu" and not cfg.resampler_latents:
        progress("PyTorch eager reference")
        eager = _torch_replans(cfg, pcfg, inputs, reps, plan_fast, compile_rollout=False)
        result["torch_plan_max_abs_diff"] = eager["plan_max_abs_diff"]
        if eager["plan_max_abs_diff"] > 1e-3:
            result["torch_note"] = "PyTorch reference plan differs from the JAX plan: timings withheld"
        else:
            result["torch_eager_replan_ms"] = round(eager["replan_ms_median"], 2)
            result["speedup_vs_torch_eager"] = round(eager["replan_ms_median"] / 1e3 / replan_s, 3)
            try:
                progress("PyTorch torch.compile reference")
                comp = _torch_replans(cfg, pcfg, inputs, reps, plan_fast, compile_rollout=True)
                result["torch_compile_replan_ms"] = round(comp["replan_ms_median"], 2)
                result["torch_compile_compile_s"] = round(comp["compile_s"], 2)
                result["speedup_vs_torch_compile"] = round(comp["replan_ms_median"] / 1e3 / replan_s, 3)
            except Exception as err:  # torch.compile needs a working C++ toolchain: report, don't fail
                result["torch_note"] = f"torch.compile did not run: {type(err).__name__}: {str(err)[:200]}"
    else:
        result["torch_note"] = (
            "PyTorch reference not run: --no-torch" if not with_torch
            else "PyTorch reference not run: it is CPU-only and has no resampler"
        )
    per_cand_step = replan_s / cand_steps
    table = []
    for k in scaling_candidates:
        for b in scaling_envs:
            estimate = per_cand_step * b * k * iterations * pcfg.horizon
            if estimate > scaling_budget_s:
                table.append({"candidates": k, "envs": b, "skipped": f"estimated {estimate:.0f} s > budget"})
                continue
            progress(f"scaling: {k} candidates x {b} envs (estimated {estimate:.0f} s)")
            table.append(_time_planner(cfg, plan.PlannerConfig(num_candidates=k, iterations=iterations), b, 1))
    result["scaling"] = table
    return result
