"""A synthetic sequence source with known dynamics and a hidden, proprio-only failure cause.

The world, per sample:
- tokens follow a known linear map of the current tokens and the action:
  ``z[i+1] = alpha * z[i] + einsum('a,ane->ne', action[i], G)`` with a fixed random ``G``;
- a hidden terrain roughness ``rho`` and the robot's speed ``v`` (both U(0, 1), ``v`` jittering per
  frame) never enter the tokens or the actions. They show only in the proprio window: the
  vertical-acceleration channel vibrates with standard deviation ``rho * v`` and a speed channel
  reads ``v``;
- a step fails when ``rho * v`` at its target frame exceeds ``fail_threshold``.

So a model that reads proprioception can predict failures and one that does not can only guess
the base rate: the paper's central claim in miniature, and a check that the proprio path works.
Batches are a pure function of (seed, step): a resumed run sees the same data order.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.batch import Batch
from feelwm_jax.config import ModelConfig
from feelwm_jax.schema import ACTION_DIM

SAMPLE_RATE_HZ = 100.0


@dataclass(frozen=True)
class SyntheticSource:
    model: ModelConfig
    batch_size: int
    seed: int = 0
    alpha: float = 0.9
    fail_threshold: float = 0.4
    step_durations_s: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0)
    noise: float = 0.05

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.model.proprio_channels < 2:
            raise ValueError("the synthetic source needs >= 2 proprio channels (a_z and speed)")

    @cached_property
    def _generate(self):
        cfg = self.model
        g = jax.random.normal(jax.random.key(self.seed), (ACTION_DIM, cfg.num_tokens, cfg.token_dim))
        g = g / jnp.sqrt(ACTION_DIM)
        return jax.jit(jax.vmap(lambda k: _sample(k, g, self)))

    def batch(self, step: int, *, stream: int = 0) -> Batch:
        """The batch for ``step``; ``stream`` > 0 gives held-out batches (evaluation)."""
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(self.seed), 1 + stream), step)
        return self._generate(jax.random.split(key, self.batch_size))

    def describe(self) -> dict:
        return {"kind": "synthetic", "seed": self.seed}

    def iterate(self, start_step: int = 0) -> Iterator[Batch]:
        step = start_step
        while True:
            yield self.batch(step)
            step += 1

    @cached_property
    def positive_fraction(self) -> float:
        """Failure-label frequency, measured on a fixed set of batches of its own stream."""
        labels = [np.asarray(self.batch(i, stream=99).labels) for i in range(max(1, 2048 // self.batch_size))]
        return float(np.mean(np.concatenate(labels)))


def _sample(key, g: jax.Array, src: SyntheticSource) -> Batch:
    cfg = src.model
    t, h = cfg.context_frames, cfg.horizon
    n_frames = t + h
    k = dict(zip(["z0", "dt", "act", "rho", "v", "vj", "phase", "noise"], jax.random.split(key, 8), strict=True))
    dt = jax.random.choice(k["dt"], jnp.asarray(src.step_durations_s, jnp.float32))
    u = jax.random.uniform(k["act"], (n_frames - 1, 3), minval=-1.0, maxval=1.0)
    # Rates (forward 0..1 m/s, lateral +-0.2 m/s, yaw +-0.5 rad/s) times dt: increments scale with dt.
    rates = jnp.stack([0.5 * (u[:, 0] + 1.0), 0.2 * u[:, 1], 0.5 * u[:, 2]], axis=-1)
    actions = jnp.concatenate([rates * dt, jnp.full((n_frames - 1, 1), dt)], axis=-1)

    def advance(z, a):
        z_next = src.alpha * z + jnp.einsum("a,ane->ne", a, g)
        return z_next, z_next

    z0 = jax.random.normal(k["z0"], (cfg.num_tokens, cfg.token_dim))
    _, zs = jax.lax.scan(advance, z0, actions)
    tokens = jnp.concatenate([z0[None], zs], axis=0)  # [T+H, N, E]

    rho = jax.random.uniform(k["rho"])
    v = jnp.clip(jax.random.uniform(k["v"]) * (1.0 + 0.1 * jax.random.normal(k["vj"], (n_frames,))), 0.0, 1.2)
    amp = rho * v  # [T+H] the hidden failure cause, seen only through the proprio window

    w = cfg.proprio_window
    times = jnp.arange(w) / SAMPLE_RATE_HZ
    phase = jax.random.uniform(k["phase"], (n_frames, 1), maxval=2 * jnp.pi)
    a_z = amp[:, None] * jnp.sqrt(2.0) * jnp.sin(2 * jnp.pi * 7.0 * times[None] + phase)  # std = amp
    noise = src.noise * jax.random.normal(k["noise"], (n_frames, w, cfg.proprio_channels))
    # Standardized-looking channels: a_z scaled x3, speed centered; the rest is sensor noise.
    proprio = noise.at[:, :, 0].add(3.0 * a_z).at[:, :, 1].add(2.0 * v[:, None] - 1.0)

    fut = slice(t, n_frames)
    base = jnp.stack([amp, v, jnp.broadcast_to(rho, v.shape), amp * v, v * v], axis=-1)[fut]  # [H, 5]
    targets = 3.0 * (base[:, jnp.arange(cfg.num_targets) % base.shape[-1]] - 0.3)
    labels = (amp[fut] > src.fail_threshold).astype(jnp.float32)
    return Batch(tokens, proprio, actions, targets, labels, jnp.ones((h,), jnp.float32))
