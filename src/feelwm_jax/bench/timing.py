"""Benchmark helpers: the machine's description, compile vs steady-state timing, the in-process matmul
peak (the MFU baseline), and progress on stderr so that stdout stays one JSON object."""

from __future__ import annotations

import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def progress(msg: str) -> None:
    """Progress on stderr, so that stdout stays one JSON object."""
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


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
