"""feelwm_jax: Feel-WM, an off-road navigation world model that feels the terrain, in pure JAX."""

__version__ = "0.1.0"

from feelwm_jax.batch import Batch, check_batch
from feelwm_jax.config import Config, ModelConfig, TrainConfig, get_preset
from feelwm_jax.model import encode_context, init_params, rollout, step, unroll

__all__ = [
    "Batch",
    "Config",
    "ModelConfig",
    "TrainConfig",
    "check_batch",
    "encode_context",
    "get_preset",
    "init_params",
    "rollout",
    "step",
    "unroll",
]
