"""Drive a batch of worlds chunk by chunk until every world's first episode has ended: the loop that the
paired episodes (``eval.episodes``) and the goal-recording traversal (``eval.goals``) both run."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def drive_first_episodes(chunk: Callable[[Any], tuple[Any, dict]], carry, num_worlds: int, max_steps: int,
                         on_chunk: Callable[[int, dict, list[tuple[int, int]]], None] | None = None):
    """Call ``chunk(carry) -> (carry, out)`` until every world's first episode has ended or ``max_steps``
    control steps have run. ``out`` holds per-step arrays [steps, B]: ``done``, and ``episode`` when worlds
    restart inside a chunk (only episode 0's end counts). After each chunk, ``on_chunk(steps_so_far, out,
    ended)`` sees the worlds whose first episode ended in it, as (world, step index within the chunk).

    Returns (carry, outs: the host copies of every chunk's ``out``, end_step [B]: the step (from 0) at which
    each world's first episode ended, -1 if it did not, steps run, wall seconds of each chunk)."""
    end_step = np.full(num_worlds, -1)
    outs, chunk_s, steps = [], [], 0
    while (end_step < 0).any() and steps < max_steps:
        t0 = time.perf_counter()
        carry, out = chunk(carry)
        out = jax.device_get(out)
        chunk_s.append(time.perf_counter() - t0)
        done = np.asarray(out["done"])
        if "episode" in out:
            done = done & (np.asarray(out["episode"]) == 0)
        ended = []
        for w in np.flatnonzero(end_step < 0):
            if done[:, w].any():
                i = int(np.argmax(done[:, w]))
                end_step[w] = steps + i
                ended.append((int(w), i))
        outs.append(out)
        steps += done.shape[0]
        if on_chunk is not None:
            on_chunk(steps, out, ended)
    return carry, outs, end_step, steps, chunk_s
