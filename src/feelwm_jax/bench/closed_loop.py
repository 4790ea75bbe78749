"""Closed-loop throughput (``feelwm bench closed-loop``): env-steps/s of the compiled ``ClosedLoop`` and the
share of its time spent in physics, rendering, encoding and planning.

Per world count B, in one process: the whole loop (``ClosedLoop.make_run(steps)``, one world model at random
init driving all B worlds, every run from the same start state) and each of its parts as its own function on
the same batch, all compiled ahead of time (compile times reported apart) and warmed up once, then timed
alternately (``reps`` rounds of one loop run and ``part_reps`` calls of each part; medians) so that a change
in machine load hits all of them alike. The parts:

* physics: ``jax.vmap(env.step)`` of one control step (``substeps`` physics steps), per control step;
* rendering: ``env.render_batch(data, rc)`` with the loop's own render context, per control step;
* encoding: ``encoder.encode(params, preprocess.rgbd(rgb, depth))`` of the rendered frames, per step;
* planning: one ``ClosedLoop._replan`` for all model worlds, times the replans in a timed run / its steps
  (= one replan / ``replan_every`` when ``steps`` is a multiple of it);
* other: the loop's time per control step minus those four (controllers, resets, context bookkeeping,
  ``lax.cond``); reported as measured, so timing noise can make it slightly negative.

Baseline (same process, same batch): the physics part alone, as env-steps/s; ``loop_vs_physics_only`` =
loop env-steps/s / physics-only env-steps/s. env-steps = worlds x control steps.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from feelwm_jax import encoders, model, parallel, plan
from feelwm_jax.bench.timing import machine, progress
from feelwm_jax.config import get_preset
from feelwm_jax.encoders import preprocess
from feelwm_jax.eval.closed_loop import ClosedLoop, LoopConfig, Method
from feelwm_jax.schema import PROPRIO_CHANNELS
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

PARTS = ("physics", "rendering", "encoding", "planning")


def bench_encoder(mcfg):
    """The encoder the closed loop uses on a CPU (``encoders.DEFAULT_CPU``), or ``patch_dct`` at the preset's
    size when the shipped weights' 4 x 4 x 64 tokens do not fit it."""

    enc = encoders.load(encoders.DEFAULT_CPU)
    if (enc.spec.tokens_per_frame, enc.spec.token_dim) != (mcfg.num_tokens, mcfg.token_dim):
        enc = encoders.load("patch_dct", **encoders.options_for(mcfg))
    return enc


def _setup(worlds: int, preset: str, candidates: int, iterations: int, route: str = "forest"):
    """Env, loop, parameters and start state for B worlds, as ``eval closed-loop`` would bind them."""
    import jax
    import jax.numpy as jnp

    c = len(PROPRIO_CHANNELS)
    mcfg = dataclasses.replace(get_preset(preset).model, proprio_channels=c)
    params = model.init_params(jax.random.key(0), mcfg)
    enc = bench_encoder(mcfg)
    env = RoughTerrainEnv(EnvConfig(start=route, start_mode="route_start"), num_worlds=worlds)
    benv = BatchedEnv(env)
    pcfg = dataclasses.replace(plan.PlannerConfig(), num_candidates=candidates, iterations=iterations)
    goal_xy = jnp.asarray(np.array(env.world.routes[route].goals, np.float32))[None].repeat(worlds, 0)
    n_goals = jnp.full(worlds, goal_xy.shape[1])
    stats = (np.zeros(c, np.float32), np.ones(c, np.float32))
    methods = [Method("wm", "model", mcfg, 1.0)]
    state = benv.reset_keys(jax.random.key(0))
    zeros = jnp.zeros((worlds, goal_xy.shape[1], mcfg.num_tokens, mcfg.token_dim))
    each = np.arange(worlds)  # one goal table per world: its own start view
    probe = ClosedLoop(benv, enc, methods, (worlds,), pcfg, LoopConfig(), zeros, goal_xy, n_goals, stats,
                       goal_route=each)
    ls0 = jax.jit(probe.init)(state, jax.random.key(1))
    goal_tokens = jnp.repeat(ls0.tokens[:, -1:], goal_xy.shape[1], axis=1)  # the start view as every goal
    loop = ClosedLoop(benv, enc, methods, (worlds,), pcfg, LoopConfig(), goal_tokens, goal_xy, n_goals, stats,
                      goal_route=each)
    jax.block_until_ready(ls0)
    return env, enc, loop, (params,), ls0, mcfg, pcfg


def _bench_worlds(worlds: int, steps: int, reps: int, part_reps: int, preset: str, candidates: int,
                  iterations: int, mesh=None) -> dict:
    import jax
    import jax.numpy as jnp

    t_start = time.perf_counter()
    progress(f"[closed-loop] {worlds} worlds: building the env, encoder and loop (first frame rendered)")
    t0 = time.perf_counter()
    env, enc, loop, params, ls0, mcfg, pcfg = _setup(worlds, preset, candidates, iterations)
    setup_s = time.perf_counter() - t0
    replan_every = loop.cfg.replan_every
    replans = math.ceil(steps / replan_every)  # the step counter starts at 0: replans at 0, k, 2k, ...

    progress(f"[closed-loop] {worlds} worlds: compiling the loop ({steps} control steps, {replans} replans)"
             f" [setup {setup_s:.1f} s]")
    state = ls0.env
    rates = jnp.broadcast_to(jnp.asarray(pcfg.prior_mean, jnp.float32), (worlds, len(pcfg.step_durations_s), 3))
    action = plan.to_actions(rates, pcfg)[:, 0]
    render = jax.jit(lambda d: env.render_batch(d, loop._rc))  # the loop's own render context
    rgb, depth = render(state.data)
    fns = {
        "loop": (loop.make_run(steps), (params, ls0)),
        "physics": (jax.jit(jax.vmap(env.step)), (state, action)),
        "rendering": (render, (state.data,)),
        "encoding": (jax.jit(lambda p, c, d: enc.encode(p, preprocess.rgbd(c, d))), (enc.params, rgb, depth)),
        # A common replan (no world restarting): every world plans from its warm start.
        "planning": (jax.jit(loop._replan), (params, ls0, jax.random.key(2), jnp.zeros(worlds, bool))),
    }
    if mesh is not None:  # the same loop with its worlds split over the mesh (ClosedLoop.place)
        sharded = loop.with_mesh(mesh)
        fns["loop_sharded"] = (sharded.make_run(steps), sharded.place(params, ls0))
    compiled, compile_s = {}, {}
    for name, (fn, args) in fns.items():
        if name not in ("loop", "loop_sharded"):
            progress(f"[closed-loop] {worlds} worlds: compiling {name} alone")
        t0 = time.perf_counter()
        compiled[name] = fn.lower(*args).compile()
        compile_s[name] = time.perf_counter() - t0
        jax.block_until_ready(compiled[name](*args))  # warm-up call
        if name == "loop":
            progress(f"[closed-loop] {worlds} worlds: loop compile {compile_s[name]:.1f} s")
    # Alternate the loop and its parts, so that a change in machine load hits all of them alike.
    times = {name: [] for name in fns}
    for r in range(reps):
        progress(f"[closed-loop] {worlds} worlds: timing round {r + 1}/{reps}")
        for name, (_, args) in fns.items():
            for _ in range(1 if name.startswith("loop") else part_reps):
                t0 = time.perf_counter()
                jax.block_until_ready(compiled[name](*args))
                times[name].append(time.perf_counter() - t0)
    med = {name: float(np.median(t)) for name, t in times.items()}
    loop_s = med["loop"]
    per_step = {
        "physics": med["physics"],
        "rendering": med["rendering"],
        "encoding": med["encoding"],
        "planning": med["planning"] * replans / steps,
    }
    loop_step = loop_s / steps
    per_step["other"] = loop_step - sum(per_step[k] for k in PARTS)
    env_steps_per_s = worlds * steps / loop_s
    physics_only = worlds / med["physics"]
    row = {
        "worlds": worlds,
        "setup_s": round(setup_s, 2),
        "compile_s": round(compile_s["loop"], 2),
        "loop_s_median": round(loop_s, 4),
        "loop_s_all": [round(t, 4) for t in times["loop"]],
        "control_step_ms": round(1e3 * loop_step, 3),
        "env_steps_per_s": round(env_steps_per_s, 2),
        "physics_steps_per_s": round(env_steps_per_s * env.cfg.substeps, 1),
        "physics_only_env_steps_per_s": round(physics_only, 2),
        "loop_vs_physics_only": round(env_steps_per_s / physics_only, 4),
        "ms_per_control_step": {k: round(1e3 * v, 3) for k, v in per_step.items()},
        "shares": {k: round(v / loop_step, 4) for k, v in per_step.items()},
        "parts_compile_s": {k: round(compile_s[k], 2) for k in PARTS},
        "parts_call_ms_median": {k: round(1e3 * med[k], 3) for k in PARTS},
        "replans_per_run": replans,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    if mesh is not None:
        one, split = (jax.device_get(compiled[n](*fns[n][1])[1]["pose"]) for n in ("loop", "loop_sharded"))
        rate = worlds * steps / med["loop_sharded"]
        text = compiled["loop_sharded"].as_text()
        row["sharded"] = {
            **parallel.describe(mesh),
            "compile_s": round(compile_s["loop_sharded"], 2),
            "loop_s_median": round(med["loop_sharded"], 4),
            "env_steps_per_s": round(rate, 2),
            "speedup_vs_one_device": round(rate / env_steps_per_s, 3),
            "scaling_efficiency": round(rate / env_steps_per_s / mesh.devices.size, 3),
            "pose_max_abs_diff_vs_one_device": float(np.max(np.abs(one - split))),
            # What XLA could not partition it gathers: collectives in the compiled program.
            "collectives": {op: text.count(f" {op}(") for op in ("all-gather", "all-reduce", "all-to-all",
                                                                  "collective-permute")},
        }
    row["_fixed_s"] = setup_s + sum(compile_s.values())
    progress(f"[closed-loop] {worlds} worlds: {row['env_steps_per_s']} env-steps/s "
             f"({row['loop_vs_physics_only']} of physics alone), shares {row['shares']}")
    return row


def bench_closed_loop(worlds=(1, 16, 64), steps: int = 8, reps: int = 2, part_reps: int = 3, preset: str = "cpu",
                      candidates: int = 16, iterations: int = 1, budget_s: float | None = None,
                      devices: int | None = None) -> dict:
    """The closed loop's env-steps/s and its time shares per world count (see the module docstring).

    ``devices`` N > 1: the whole loop is also timed with its worlds split over N devices (same process, same
    start state, alternated with the rest): env-steps/s, speedup and scaling efficiency vs one device, the
    largest pose difference from the one-device run, and the collectives XLA put in the program.

    ``budget_s``: skip a world count whose run time, estimated from the largest smaller one measured
    (its setup and compile times as they were, its timed work scaled by the world ratio), exceeds it.
    """

    if steps < 1 or reps < 1 or part_reps < 1:
        raise ValueError("steps, reps and part_reps must be positive")
    mesh = None if devices is None or devices == 1 else parallel.make_mesh(devices, parallel.WORLDS)
    for w in worlds:
        if mesh is not None:
            parallel.check_divisible(w, mesh, "worlds")
    mcfg = get_preset(preset).model
    pcfg = dataclasses.replace(plan.PlannerConfig(), num_candidates=candidates, iterations=iterations)
    ecfg = EnvConfig(start="forest", start_mode="route_start")
    rows, last = [], None
    for w in sorted(worlds):
        if budget_s is not None and last is not None:
            fixed = last["_fixed_s"]
            estimate = fixed + (last["wall_s"] - fixed) * w / last["worlds"]
            if estimate > budget_s:
                progress(f"[closed-loop] {w} worlds: skipped (estimated {estimate:.0f} s > budget {budget_s:.0f} s)")
                rows.append({"worlds": w, "skipped": f"estimated {estimate:.0f} s > budget {budget_s:.0f} s",
                             "estimated_s": round(estimate, 1)})
                continue
        last = _bench_worlds(w, steps, reps, part_reps, preset, candidates, iterations, mesh)
        rows.append(last)
    for r in rows:
        r.pop("_fixed_s", None)
    config = {
        "preset": preset, "encoder": bench_encoder(mcfg).spec.name, "tokens": mcfg.num_tokens,
        "token_dim": mcfg.token_dim,
        "width": mcfg.width, "depth": mcfg.depth, "context_frames": mcfg.context_frames,
        "candidates": candidates, "iterations": iterations, "horizon": len(pcfg.step_durations_s),
        "replan_every": LoopConfig().replan_every, "steps": steps, "reps": reps, "part_reps": part_reps,
        "route": ecfg.start, "start_mode": ecfg.start_mode, "substeps": ecfg.substeps,
        "control_dt_s": ecfg.control_dt, "camera": list(ecfg.camera_size), "impl": ecfg.impl,
        "budget_s": budget_s, "devices": parallel.describe(mesh),
    }
    return {
        "benchmark": "closed_loop", "machine": machine(), "config": config, "rows": rows,
        "notes": ("env-steps = worlds x control steps; each control step = 10 physics substeps; loop timed as a "
                  "compiled run of `steps` control steps; parts timed alone on the same batch, all AOT-compiled, "
                  "warmed up, then alternated (medians), per control step (planning = one replan x replans per "
                  "run / steps); other = loop - parts, as measured (may be slightly negative); baseline = the "
                  "physics part alone"),
    }
