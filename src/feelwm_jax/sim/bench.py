"""Simulator throughput: our env step against plain ``mjx.step`` on the same model, the camera, and C MuJoCo.

Each row: ``steps_per_s`` (physics steps x worlds per second through ``RoughTerrainEnv.step``, which adds
the controller, sensors, ring buffer, failure monitors and auto-reset), ``raw_mjx_steps_per_s`` (a scan of
vmapped ``mjx.step`` on the same model and batch, in the same process), their ratio, batched
``render_frames_per_s`` and ``c_mujoco_steps_per_s`` from ``mujoco.rollout`` with 2 threads.
"""

from __future__ import annotations

import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.benchmarking import machine, progress, time_compiled


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # Linux reports KiB


def _c_mujoco_rate(model, qpos0: np.ndarray, num_worlds: int, nstep: int, threads: int = 2) -> float:
    import mujoco
    from mujoco import rollout

    datas = [mujoco.MjData(model) for _ in range(threads)]
    state = np.zeros((num_worlds, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    d = mujoco.MjData(model)
    for i in range(num_worlds):
        d.qpos[:] = qpos0[i]
        d.qvel[:] = 0
        mujoco.mj_getState(model, d, state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    ctrl = np.full((num_worlds, nstep, model.nu), 3.0)
    with rollout.Rollout(nthread=threads) as r:
        r.rollout(model, datas, state, ctrl[:, :10], nstep=min(nstep, 10))  # warm-up (thread pool)
        t0 = time.perf_counter()
        r.rollout(model, datas, state, ctrl, nstep=nstep)
        wall = time.perf_counter() - t0
    return num_worlds * nstep / wall


def _raw_mjx_scan(model, n_phys: int):
    from mujoco import mjx

    @jax.jit
    def raw(d):
        def body(c, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(model, c), None
        return jax.lax.scan(body, d, None, length=n_phys)[0]

    return raw


def _bench_worlds(w: int, control_steps: int, reps: int, render_reps: int, impl: str, with_c: bool) -> dict:
    from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

    progress(f"[bench sim] {w} worlds: building the env")
    env = RoughTerrainEnv(EnvConfig(impl=impl), num_worlds=w)
    benv = BatchedEnv(env)
    state = benv.reset_keys(jax.random.key(0))
    n_phys = control_steps * env.cfg.substeps
    actions = jnp.tile(jnp.array([0.08, 0.0, 0.02, 0.1], jnp.float32), (control_steps, w, 1))

    progress(f"[bench sim] {w} worlds: compiling the env step ({control_steps} control steps = {n_phys} physics "
             "steps) and the raw mjx.step scan")
    data = state.data.replace(ctrl=jnp.full((w, env.mj_model.nu), 3.0))
    t0 = time.perf_counter()
    env_fn = benv.rollout.lower(state, actions).compile()
    env_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw_fn = _raw_mjx_scan(env.mjx_model, n_phys).lower(data).compile()
    raw_compile = time.perf_counter() - t0
    jax.block_until_ready(env_fn(state, actions))
    jax.block_until_ready(raw_fn(data))
    # Alternate the two so that a change in machine load hits both alike; medians of each.
    env_times, raw_times = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(env_fn(state, actions))
        env_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(raw_fn(data))
        raw_times.append(time.perf_counter() - t0)
    steps_per_s = w * n_phys / float(np.median(env_times))
    raw_per_s = w * n_phys / float(np.median(raw_times))
    env_t, raw_t = {"compile_s": env_compile}, {"compile_s": raw_compile}
    row = {"worlds": w, "physics_steps_per_call": n_phys, "compile_s": round(env_t["compile_s"], 2),
           "steps_per_s": round(steps_per_s, 1), "raw_mjx_compile_s": round(raw_t["compile_s"], 2),
           "raw_mjx_steps_per_s": round(raw_per_s, 1), "overhead_vs_raw_mjx": round(raw_per_s / steps_per_s, 3),
           "control_steps_per_s": round(steps_per_s / env.cfg.substeps, 1)}
    if impl == "warp":
        progress(f"[bench sim] {w} worlds: render {env.cfg.camera_size[0]}x{env.cfg.camera_size[1]}")
        rc = env.render_context(w)
        ren_t = time_compiled(jax.jit(lambda d: env.render_batch(d, rc)), (state.data,), iters=render_reps)
        row["render_compile_s"] = round(ren_t["compile_s"], 2)
        row["render_frames_per_s"] = round(w / ren_t["step_s_median"], 1)
        row["camera"] = list(env.cfg.camera_size)
    if with_c:
        progress(f"[bench sim] {w} worlds: C MuJoCo rollout, 2 threads")
        row["c_mujoco_steps_per_s"] = round(_c_mujoco_rate(env.mj_model, np.asarray(state.data.qpos), w, n_phys), 1)
    row["peak_rss_gb"] = round(_peak_rss_gb(), 2)
    progress(f"[bench sim] {row}")
    return row


def bench_sim(worlds=(1, 64, 256, 512), control_steps: int = 10, reps: int = 3, render_reps: int = 3,
              impl: str = "warp", with_c: bool = True) -> dict:
    rows = [_bench_worlds(w, control_steps, reps, render_reps, impl, with_c) for w in worlds]
    return {"benchmark": "sim", "impl": impl, "machine": machine(), "model": "offroad husky (envs/worlds/offroad.json)",
            "timestep_s": 0.01, "rows": rows,
            "notes": "steps = physics steps x worlds; env step = control + 10 physics substeps + sensors + monitors"}
