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

from feelwm_jax.bench.timing import machine, progress
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # Linux reports KiB


def _c_mujoco_rate(model, qpos0: np.ndarray, num_worlds: int, nstep: int, hold_ctrl, threads: int = 2) -> float:
    import mujoco
    from mujoco import rollout

    datas = [mujoco.MjData(model) for _ in range(threads)]
    state = np.zeros((num_worlds, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    d = mujoco.MjData(model)
    for i in range(num_worlds):
        d.qpos[:] = qpos0[i]
        d.qvel[:] = 0
        mujoco.mj_getState(model, d, state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    ctrl = np.broadcast_to(np.asarray(hold_ctrl, np.float64), (num_worlds, nstep, model.nu)).copy()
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


def _bench_worlds(w: int, control_steps: int, reps: int, render_reps: int, impl: str, with_c: bool,
                  robot: str = "husky") -> dict:
    progress(f"[bench sim] {w} worlds: building the {robot} env")
    env = RoughTerrainEnv(EnvConfig(impl=impl, robot=robot), num_worlds=w)
    benv = BatchedEnv(env)
    state = benv.reset_keys(jax.random.key(0))
    n_phys = control_steps * env.cfg.substeps
    actions = jnp.tile(jnp.array([0.08, 0.0, 0.02, 0.1], jnp.float32), (control_steps, w, 1))

    progress(f"[bench sim] {w} worlds: compiling the env step ({control_steps} control steps = {n_phys} physics "
             "steps) and the raw mjx.step scan")
    # The raw scan holds the actuators at fixed targets: the wheels at 3 rad/s, or the legs' standing pose.
    data = state.data.replace(ctrl=jnp.tile(jnp.asarray(env.body.hold_ctrl, jnp.float32), (w, 1)))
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
        row.update(_bench_render(env, env_fn(state, actions)[0].data, w, render_reps))
    if with_c:
        progress(f"[bench sim] {w} worlds: C MuJoCo rollout, 2 threads")
        row["c_mujoco_steps_per_s"] = round(_c_mujoco_rate(env.mj_model, np.asarray(state.data.qpos), w, n_phys,
                                                           env.body.hold_ctrl), 1)
    row["peak_rss_gb"] = round(_peak_rss_gb(), 2)
    progress(f"[bench sim] {row}")
    return row


def _bench_render(env, data, w: int, reps: int) -> dict:
    """Batched RGB-D frames/s of the world as the camera sees it (placed states: after the timed steps; a
    reset state's geoms still sit at the model's origin), and the same frames of the bare world (no
    scenery geoms, no skybox: the ground and obstacles alone) in the same process, timed alternately;
    best of ``reps`` calls each, since a rendering call has no warm state to wait for."""
    from mujoco import mjx

    h, wd = env.cfg.camera_size
    progress(f"[bench sim] {w} worlds: render {h}x{wd}, with the scenery and without it")
    rc = env.render_context(w)
    bare_rc = mjx.create_render_context(mjm=env.mj_model, nworld=w, cam_res=(wd, h), use_textures=True,
                                        use_shadows=False, render_rgb=[True], render_depth=[True],
                                        enabled_geom_groups=[0, 1], render_skybox=False)
    fns = {}
    for name, ctx in (("scene", rc), ("bare", bare_rc)):
        t0 = time.perf_counter()
        fns[name] = jax.jit(lambda d, ctx=ctx: env.render_batch(d, ctx)).lower(data).compile()
        fns[name + "_compile_s"] = time.perf_counter() - t0
        jax.block_until_ready(fns[name](data))
    times = {"scene": [], "bare": []}
    for _ in range(reps):
        for name in times:
            t0 = time.perf_counter()
            jax.block_until_ready(fns[name](data))
            times[name].append(time.perf_counter() - t0)
    fps = {k: w / min(v) for k, v in times.items()}
    return {"render_compile_s": round(fns["scene_compile_s"], 2), "render_frames_per_s": round(fps["scene"], 1),
            "render_bare_world_frames_per_s": round(fps["bare"], 1),
            "render_vs_bare_world": round(fps["scene"] / fps["bare"], 3),
            "scenery_geoms": len(env.world.terrain.scenery), "camera": [h, wd]}


def bench_sim(worlds=(1, 64, 256, 512), control_steps: int = 10, reps: int = 3, render_reps: int = 7,
              impl: str = "warp", with_c: bool = True, robot: str = "husky") -> dict:
    rows = [_bench_worlds(w, control_steps, reps, render_reps, impl, with_c, robot) for w in worlds]
    return {"benchmark": "sim", "impl": impl, "robot": robot, "machine": machine(),
            "model": f"offroad {robot} (envs/worlds/offroad.json, envs/robots/{robot}.xml)",
            "timestep_s": 0.01, "rows": rows,
            "notes": "steps = physics steps x worlds; env step = control (husky: wheel speeds; anymal: the trot, "
                     "every physics step) + 10 physics substeps + sensors + monitors; "
                     "render: frames of the states after the timed steps (the robots placed on the map), best of "
                     "render_reps calls, with and without the scenery (geom group 2 and the skybox)"}
