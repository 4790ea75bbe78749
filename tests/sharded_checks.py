"""Run in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4 (``run_checks``, used by
tests/test_parallel.py and tests/test_parallel_loop.py): sharded vs one-device results on this CPU, printed
as one JSON line. Not collected by pytest."""

import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# The training run of the multi-process checks: one process over 4 devices here, two processes over 2
# each in tests/test_parallel.py.
DISTRIBUTED_TRAIN = ["train", "--synthetic", "--preset", "tiny", "--steps", "2", "--batch-size", "8", "--distributed",
                     "--eval-batches", "1"]


def run_checks(name: str, devices: int = 4, timeout: int = 900, **env_vars) -> dict:
    """Run check ``name`` of this file in a subprocess with ``devices`` forced host devices; its JSON result."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", **env_vars)
    proc = subprocess.run([sys.executable, str(Path(__file__)), name], capture_output=True, text=True,
                          env=env, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    tail = f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0 and lines, f"sharded checks {name} failed:\n{tail}"
    return json.loads(lines[-1][len("RESULT "):])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def max_diff(a, b) -> float:
    return max(float(jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


def distributed_checks() -> dict:
    """``feelwm train --distributed`` in one process, with the coordinator variables the test sets: JAX's
    multi-process runtime comes up before any other JAX call and training runs over the global mesh.
    Called first by ``train_checks``."""
    from feelwm_jax import parallel
    from feelwm_jax.cli import main

    with tempfile.TemporaryDirectory() as d:
        rc = main(DISTRIBUTED_TRAIN + ["--out", str(Path(d) / "run")])
        summary = json.loads((Path(d) / "run" / "summary.json").read_text()) if rc == 0 else None
        ckpts = sorted(p.name for p in (Path(d) / "run" / "checkpoints").iterdir()) if rc == 0 else []
    again = parallel.initialize_distributed()  # idempotent
    return {"rc": rc, "summary_devices": summary and summary["devices"], "checkpoints": ckpts,
            "final_loss": summary and summary["final_loss"],
            "initialized": jax.distributed.is_initialized(), "again": again}


def train_checks() -> dict:
    """First ``feelwm train --distributed`` (its runtime must come up before any other JAX work), then the
    data-parallel step against the one-device step."""
    from feelwm_jax import checkpoint, config, parallel, train
    from feelwm_jax.data.synthetic import SyntheticSource

    out = {"distributed": distributed_checks()}

    cfg = config.tiny()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=8),
                              model=dataclasses.replace(cfg.model, dropout=0.1))
    opt = train.make_optimizer(cfg.train, 10)
    mesh = parallel.make_mesh(4, parallel.DATA)
    source = SyntheticSource(cfg.model, batch_size=8, seed=0)
    one = train.make_train_step(cfg, opt, 10)
    four = train.make_train_step(cfg, opt, 10, mesh)
    s1 = train.init_train_state(jax.random.key(0), cfg, opt)
    s4 = parallel.replicate(train.init_train_state(jax.random.key(0), cfg, opt), mesh)
    pw = jnp.asarray(3.0)
    losses1, losses4 = [], []
    for step in range(3):
        batch = source.batch(step)
        s1, m1 = one(s1, batch, pw)
        s4, m4 = four(s4, jax.device_get(batch), pw)
        losses1.append(float(m1["loss"]))
        losses4.append(float(m4["loss"]))
    out |= {"devices": len(jax.devices()), "losses_one": losses1, "losses_four": losses4,
           "param_max_diff": max_diff(s1.params, s4.params),
           "param_max_abs": max(float(jnp.max(jnp.abs(x))) for x in jax.tree_util.tree_leaves(s1.params)),
           "opt_max_diff": max_diff(s1.opt_state, s4.opt_state),
           "params_sharding_replicated": all(x.sharding.is_fully_replicated
                                             for x in jax.tree_util.tree_leaves(s4.params)),
           "compiles": four.jitted._cache_size()}
    ev1, ev4 = train.make_eval_step(cfg), train.make_eval_step(cfg, mesh)
    batch = source.batch(0, stream=1)
    (e1, o1), (e4, o4) = ev1(s1.params, batch, pw), ev4(s4.params, batch, pw)
    out["eval_loss"] = [float(e1["loss"]), float(e4["loss"])]
    out["eval_outputs_max_diff"] = max_diff(o1, o4)
    try:
        four(s4, source.batch(0)._replace(**{k: v[:6] for k, v in source.batch(0)._asdict().items()
                                             if v is not None}), pw)
        out["indivisible_error"] = None
    except ValueError as err:
        out["indivisible_error"] = str(err)
    with tempfile.TemporaryDirectory() as d:
        path = checkpoint.save_checkpoint(d, s4, cfg)
        template = jax.eval_shape(lambda: train.init_train_state(jax.random.key(0), cfg, opt))
        loaded, _ = checkpoint.load_checkpoint(path, cfg, template)
        out["checkpoint_max_diff"] = max_diff(loaded.params, s4.params)
        out["checkpoint_devices"] = sorted({d.id for x in jax.tree_util.tree_leaves(loaded.params)
                                            for d in x.devices()})
        from feelwm_jax.cli import main

        out["cli_bad_rc"] = main(["train", "--synthetic", "--preset", "tiny", "--steps", "2", "--batch-size", "6",
                                  "--devices", "4", "--out", str(Path(d) / "bad")])
        out["cli_too_many_rc"] = main(["train", "--synthetic", "--preset", "tiny", "--steps", "2",
                                       "--devices", "5", "--out", str(Path(d) / "bad2")])
    return out


def loop_checks() -> dict:
    """The compiled closed loop (a tiny world model at random init, the reference follower, straight-to-goal
    and the oracle, 2 worlds each) unsharded and with its 8 worlds over 4 devices."""
    from feelwm_jax import encoders, model, parallel, plan
    from feelwm_jax.config import get_preset
    from feelwm_jax.eval.closed_loop import ClosedLoop, LoopConfig, Method
    from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

    b, steps = 8, 6
    mcfg = dataclasses.replace(get_preset("tiny").model, proprio_channels=21)
    params = (model.init_params(jax.random.key(0), mcfg), None, None, None)
    enc = encoders.load("patch_dct", grid=2, dim=16)
    env = RoughTerrainEnv(EnvConfig(start="park", start_mode="route_start"), num_worlds=b)
    benv = BatchedEnv(env)
    pcfg = dataclasses.replace(plan.PlannerConfig(), num_candidates=8, iterations=1)
    goal_xy = jnp.asarray(np.array(env.world.routes["park"].goals, np.float32))[None].repeat(b, 0)
    stats = (np.zeros(21), np.ones(21))
    methods = [Method("wm", "model", mcfg, 1.0), Method("ref", "reference"), Method("straight", "straight"),
               Method("oracle", "oracle")]
    goal_tokens = jax.random.normal(jax.random.key(3), (b, goal_xy.shape[1], 4, 16))
    loop = ClosedLoop(benv, enc, methods, (2, 2, 2, 2), pcfg, LoopConfig(), goal_tokens, goal_xy,
                      jnp.full(b, goal_xy.shape[1]), stats, goal_route=np.arange(b))
    state = benv.reset_keys(jax.random.key(0))
    ls0 = loop.init(state, jax.random.key(1))
    run1 = loop.make_run(steps)
    ls1, log1 = run1(params, ls0)
    ls1, log1b = run1(params, ls1)
    mesh = parallel.make_mesh(4, parallel.WORLDS)
    loop4 = loop.with_mesh(mesh)
    p4, ls4 = loop4.place(params, ls0)
    run4 = loop4.make_run(steps)
    ls4, log4 = run4(p4, ls4)
    ls4, log4b = run4(p4, ls4)
    out = {"devices": len(jax.devices()),
           "pose_max_diff": max(max_diff(log1["pose"], log4["pose"]), max_diff(log1b["pose"], log4b["pose"])),
           "action_max_diff": max(max_diff(log1["action"], log4["action"]),
                                  max_diff(log1b["action"], log4b["action"])),
           "goal_index_equal": bool(np.array_equal(log1b["goal_index"], log4b["goal_index"])),
           "moved_m": float(jnp.max(jnp.linalg.norm(log1b["pose"][-1, :, :2] - log1["pose"][0, :, :2], axis=-1))),
           "state_split": ls4.tokens.sharding.spec[0] == parallel.WORLDS,
           "compiles": run4._cache_size()}
    from feelwm_jax.bench.closed_loop import bench_closed_loop

    # The benchmark's JSON at a tiny size (the loop, its parts and the sharded loop, 4 worlds on 4 devices).
    bench = bench_closed_loop(worlds=(4,), steps=4, reps=1, part_reps=1, preset="tiny", candidates=16,
                              iterations=1, devices=4)
    out["bench_row"] = bench["rows"][0]
    out["bench_devices"] = bench["config"]["devices"]
    try:
        parallel.shard_worlds({"x": jnp.zeros((6, 2))}, mesh, 6)
        out["indivisible_error"] = None
    except ValueError as err:
        out["indivisible_error"] = str(err)
    return out


if __name__ == "__main__":
    checks = {"train": train_checks, "loop": loop_checks}
    result = checks[sys.argv[1]]()
    print("RESULT " + json.dumps(result, default=lambda x: np.asarray(x).tolist()))
