"""Benchmark helpers: machine description, compile vs steady-state timing, model FLOPs, matmul peak.

Every benchmark reports compile time and steady-state time separately, and a ratio against a
baseline measured in the same process (here: a dense matmul of similar size, for MFU).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.config import ModelConfig, get_preset


def machine() -> dict:
    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
    }


def step_forward_flops(cfg: ModelConfig) -> float:
    """Matmul FLOPs of one world-model step (one window, one candidate), attention unmasked.

    Counts the dense layers, attention scores and the heads: what dominates; norms, FiLM and
    elementwise work are left out, so MFU computed from it is a slight underestimate.
    """
    t, n, e, d = cfg.context_frames, cfg.num_tokens, cfg.token_dim, cfg.width
    s = cfg.tokens_per_frame
    length = t * s
    per_layer = 2 * length * (4 * d * d + 2 * d * cfg.mlp_hidden) + 2 * 2 * length * length * d
    flops = cfg.depth * per_layer
    flops += 2 * t * n * e * d  # input projection
    flops += 2 * n * d * e  # visual head on the current frame
    if cfg.resampler_latents:
        m = cfg.resampler_latents
        cross = lambda q, k: 2 * q * 2 * d * d + 2 * k * 2 * d * d + 2 * 2 * q * k * d + 2 * q * 2 * d * cfg.mlp_hidden
        flops += t * cross(m, n) + cross(n, m)
    return float(flops)


def matmul_peak_gflops(m: int = 2048, k: int = 512, n: int = 512, iters: int = 20) -> float:
    """Dense fp32 matmul throughput measured now, in this process: the MFU baseline."""
    a = jnp.ones((m, k), jnp.float32)
    b = jnp.ones((k, n), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    f(a, b).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(iters):
        out = f(a, b)
    out.block_until_ready()
    return 2.0 * m * k * n * iters / (time.perf_counter() - t0) / 1e9


def time_compiled(fn, args: tuple, iters: int, donate_first: bool = False) -> dict:
    """Compile ``fn`` (a jitted function) ahead of time, then time ``iters`` steady-state calls.

    With ``donate_first`` the first argument is threaded through (fn returns (arg0, out)).
    """
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    args = list(args)
    result = compiled(*args)  # warm-up run
    if donate_first:
        args[0] = result[0]
    jax.block_until_ready(result)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        result = compiled(*args)
        jax.block_until_ready(result)
        times.append(time.perf_counter() - t0)
        if donate_first:
            args[0] = result[0]
    return {"compile_s": compile_s, "step_s_median": float(np.median(times)), "step_s_all": times}


def bench_train_step(presets: list[str], batch_size: int | None = None, steps: int = 5) -> dict:
    """compile_s and steady-state samples/s of ``train_step`` per preset, with an MFU estimate."""
    from feelwm_jax import train
    from feelwm_jax.synthetic import SyntheticSource

    peak = matmul_peak_gflops()
    rows = []
    for name in presets:
        cfg = get_preset(name)
        if batch_size is not None:
            cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=batch_size))
        b = cfg.train.batch_size
        batch = SyntheticSource(cfg.model, batch_size=b).batch(0)
        optimizer = train.make_optimizer(cfg.train, 1000)
        state = train.init_train_state(jax.random.key(0), cfg, optimizer)
        step = train.make_train_step(cfg, optimizer, 1000)
        timing = time_compiled(step, (state, batch, jnp.float32(1.0)), steps, donate_first=True)
        # Forward + backward ~ 3x the forward matmul FLOPs, H steps per sample.
        flops = 3.0 * cfg.model.horizon * step_forward_flops(cfg.model) * b
        achieved = flops / timing["step_s_median"] / 1e9
        rows.append({
            "preset": name,
            "batch_size": b,
            "compile_s": round(timing["compile_s"], 3),
            "step_ms_median": round(1e3 * timing["step_s_median"], 2),
            "samples_per_s": round(b / timing["step_s_median"], 2),
            "model_gflop_per_step": round(flops / 1e9, 3),
            "achieved_gflops": round(achieved, 2),
            "mfu": round(achieved / peak, 3),
        })
    return {"benchmark": "train_step", "machine": machine(), "peak_gflops": round(peak, 2), "results": rows}
