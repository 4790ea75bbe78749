"""feelwm_jax: Feel-WM, an off-road navigation world model that feels the terrain, in pure JAX.

The names below are the core API; they load on first use (PEP 562), so that importing a submodule, or
running ``feelwm --help``, does not pay for JAX and the model.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Batch": "feelwm_jax.batch", "check_batch": "feelwm_jax.batch",
    "Config": "feelwm_jax.config", "ModelConfig": "feelwm_jax.config", "TrainConfig": "feelwm_jax.config",
    "get_preset": "feelwm_jax.config",
    "encode_context": "feelwm_jax.model", "init_params": "feelwm_jax.model", "rollout": "feelwm_jax.model",
    "step": "feelwm_jax.model", "unroll": "feelwm_jax.model",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'feelwm_jax' has no attribute {name!r}")
