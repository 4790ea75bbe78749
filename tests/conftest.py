"""Shared, module-scoped setups: compiled functions are reused across tests (XLA compiles dominate)."""

import dataclasses
import os
from pathlib import Path

# One persistent XLA compilation cache for the whole run: the pytest workers (each test file on one of two
# processes) and the subprocesses they start (CLI runs, the sharded checks) compile many of the same programs
# (the tiny train step, env steps, planners); with the cache only the first compiles. A user's own
# JAX_COMPILATION_CACHE_DIR wins. Entries are keyed by the program, the compile options and the jax version.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))

import jax  # after the cache variable, which jax reads when it is imported
import pytest

from feelwm_jax import config, model, train
from feelwm_jax.data.synthetic import SyntheticSource

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])  # if jax came in earlier

# Steps of the shared tiny training run; one compiled train_step serves every test using it.
TOTAL_STEPS = 200


@pytest.fixture(scope="session")
def tiny_cfg() -> config.Config:
    return config.tiny()


@pytest.fixture(scope="session")
def tiny_params(tiny_cfg):
    init = jax.jit(model.init_params, static_argnums=1)
    return {v: init(jax.random.key(0), tiny_cfg.model.with_variant(v)) for v in config.VARIANTS}


@pytest.fixture(scope="session")
def tiny_source(tiny_cfg):
    return SyntheticSource(tiny_cfg.model, batch_size=8, seed=0)


@dataclasses.dataclass
class TrainSetup:
    cfg: config.Config
    optimizer: object
    train_step: object
    source: SyntheticSource

    def fresh_state(self, seed: int = 0):
        return train.init_train_state(jax.random.key(seed), self.cfg, self.optimizer)


@pytest.fixture(scope="session")
def tiny_train(tiny_cfg, tiny_source) -> TrainSetup:
    cfg = dataclasses.replace(tiny_cfg, train=dataclasses.replace(tiny_cfg.train, batch_size=8))
    optimizer = train.make_optimizer(cfg.train, TOTAL_STEPS)
    return TrainSetup(cfg, optimizer, train.make_train_step(cfg, optimizer, TOTAL_STEPS), tiny_source)
