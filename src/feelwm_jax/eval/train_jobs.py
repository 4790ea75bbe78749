"""Training runs side by side, one ``feelwm train`` process each, for the pipelines that train several models
(the three variants of the demo and the experiments, the seeds of the physical-future experiment).

Why processes: on a CPU with few cores one training uses them poorly. XLA:CPU gains little from a second
thread on these small matmuls: on the 2-core dev machine, the `cpu` preset at depth 2, batch 16, stepped 55
samples/s in one process with both cores, 43 pinned to one core, and 91 in total as two single-threaded
processes side by side (`feelwm bench train-step`, run one after another; data-parallel over two host devices
in one process was slower, 0.93x). End to end, startup and compile included, 2 and 3 trainings of 100 steps
finish 1.3x sooner side by side (benchmarks/README.md, train_side_by_side). Each child is single-threaded
(``SINGLE_THREAD_XLA``) and the OS spreads the children over the cores.
"""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import jax

from feelwm_jax.eval import say

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


@dataclass(frozen=True)
class TrainJob:
    """One ``feelwm train --dataset ...`` run: ``name`` labels its output lines, ``args`` follow ``train``."""

    name: str
    run: Path
    args: tuple[str, ...]


def auto_processes(jobs: int) -> int:
    """How many trainings to run at once: all of them on a CPU with no more cores than jobs (each child one
    thread), else one at a time in-process (a GPU, or a CPU with cores to spare for one process's threads)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, jobs) if jax.default_backend() == "cpu" and cores <= jobs else 1


def add_processes_arg(parser) -> None:
    """``--train-processes`` of the scripts that train several models (0: ``auto_processes``)."""
    parser.add_argument("--train-processes", type=int, default=0,
                        help="trainings side by side, single-threaded each (0: all at once on a CPU with no more "
                             "cores than trainings, else one at a time; eval.train_jobs)")


def run_side_by_side(jobs: list[TrainJob], processes: int, log=say) -> None:
    """Run ``jobs`` as ``python -m feelwm_jax.cli train`` subprocesses, at most ``processes`` at once, each
    single-threaded, relaying every output line prefixed with the job's name. A failed job does not stop the
    others (their checkpoints are written either way, and a rerun resumes them); after all have ended, a
    RuntimeError names each failed job with the end of its output. Interrupted, it terminates the children."""
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} {SINGLE_THREAD_XLA}".strip())
    pending = list(jobs)
    running: dict[str, tuple[subprocess.Popen, threading.Thread, collections.deque, float]] = {}
    failed: list[str] = []
    try:
        while pending or running:
            while pending and len(running) < processes:
                job = pending.pop(0)
                proc = subprocess.Popen([sys.executable, "-m", "feelwm_jax.cli", "train", *job.args, "--out",
                                         str(job.run)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, bufsize=1)
                tail: collections.deque = collections.deque(maxlen=30)
                relay = threading.Thread(target=_relay, args=(proc.stdout, job.name, tail, log), daemon=True)
                relay.start()
                running[job.name] = (proc, relay, tail, time.perf_counter())
                log(f"[train] {job.name}: started (process {proc.pid}, {len(running)} of {processes} at once)")
            time.sleep(0.2)
            for name in [n for n, (p, *_) in running.items() if p.poll() is not None]:
                proc, relay, tail, t0 = running.pop(name)
                relay.join()
                if proc.returncode:
                    failed.append(f"{name} (exit {proc.returncode}):\n" + "".join(tail))
                else:
                    log(f"[train] {name} done in {time.perf_counter() - t0:.0f} s")
    finally:
        for proc, *_ in running.values():
            proc.terminate()
    if failed:
        raise RuntimeError("training failed for " + "\n".join(failed))


def _relay(stream, name: str, tail: collections.deque, log) -> None:
    for line in stream:
        tail.append(line)
        if not line.startswith("Warp CUDA warning"):  # mujoco-warp's notice on a machine without CUDA
            log(f"[{name}] {line.rstrip()}")
