"""patch_conv: shapes, files and errors, the registry, the shipped encoder, and that its ranking loss
trains: on toy groups whose nearest candidate is the one whose bright bar sits where the goal's does."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import encoders
from feelwm_jax.encoders import conv

SMALL = conv.ConvConfig(image_size=16, grid=2, dim=8, channels=(8, 8))


def test_encode_shapes_and_flops():
    cfg = conv.ConvConfig()
    params = conv.init_params(jax.random.key(0), cfg)
    tokens = jax.jit(lambda p, x: conv.encode(p, x, cfg))(params, jnp.zeros((3, 64, 64, 4)))
    assert tokens.shape == (3, 16, 64)
    assert conv.flops_per_frame(cfg) == 2 * 9 * (32**2 * 4 * 16 + 16**2 * 16 * 32 + 8**2 * 32 * 64 + 4**2 * 64 * 64)
    with pytest.raises(ValueError, match="grid"):
        conv.ConvConfig(image_size=64, grid=8, channels=(16, 32, 64))
    with pytest.raises(ValueError, match=r"\[B, 64, 64, 4\]"):
        conv.encode(params, jnp.zeros((1, 64, 64, 3)), cfg)


def test_save_load_roundtrip_and_errors(tmp_path):
    params = conv.init_params(jax.random.key(1), SMALL)
    path = conv.save(tmp_path / "e.safetensors", params, SMALL, {"terrain_seeds": [1]})
    back, cfg, meta = conv.load(path)
    assert cfg == SMALL and meta == {"terrain_seeds": [1]}
    x = jax.random.uniform(jax.random.key(2), (2, 16, 16, 4))
    np.testing.assert_array_equal(np.asarray(conv.encode(back, x, cfg)), np.asarray(conv.encode(params, x, SMALL)))
    enc = encoders.load("patch_conv", path)
    assert (enc.spec.tokens_per_frame, enc.spec.token_dim, enc.spec.channels) == (4, 8, "rgbd")
    with pytest.raises(ValueError, match="trained for another size"):
        encoders.load("patch_conv", path, grid=4)
    with pytest.raises(FileNotFoundError, match="fit-encoder"):
        conv.load(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="not a readable"):
        conv.load(tmp_path / "junk.safetensors")


def test_the_shipped_encoder_fits_the_cpu_preset_and_was_trained_off_the_evaluation_world():
    from feelwm_jax import config

    enc = encoders.load(encoders.DEFAULT_CPU, **encoders.options_for(config.cpu().model))
    assert enc.spec.name == "patch_conv" and enc.spec.weights == str(encoders.default_conv_weights())
    _, _, meta = conv.load(encoders.default_conv_weights())
    assert 0 not in meta["terrain_seeds"] and meta["groups"] > 1000
    tokens = jax.jit(enc.encode)(enc.params, jnp.zeros((2, 64, 64, 4)))
    assert tokens.shape == (2, 16, 64) and bool(jnp.all(jnp.isfinite(tokens)))


def _toy_groups(n, a=6, seed=0):
    """Frames with a bright vertical bar at column c (+ noise); the distance of a candidate is |c - c_goal|."""
    rng = np.random.default_rng(seed)

    def frame(c):
        img = rng.uniform(0.3, 0.5, (16, 16, 4)).astype(np.float32)
        img[:, c, :3] = 1.0
        return img

    cols = rng.integers(0, 16, (n, a))
    goal_cols = rng.integers(0, 16, n)
    cand = np.stack([[frame(c) for c in row] for row in cols])
    goal = np.stack([frame(c) for c in goal_cols])
    return cand, goal, np.abs(cols - goal_cols[:, None]).astype(np.float32) * 0.25


def test_ranking_training_learns_to_pick_the_nearest_candidate():
    cand, goal, dist = _toy_groups(64)
    fit = conv.FitConfig(steps=120, batch=16, lr=3e-3, log_every=1000)
    sample = lambda i: tuple(a[(np.arange(16) + 16 * i) % 64] for a in (cand, goal, dist))
    params, losses = conv.fit(sample, SMALL, fit, log=lambda m: None)
    assert np.mean(losses[-20:]) < 0.8 * np.mean(losses[:20])
    test = _toy_groups(200, seed=1)

    def hit_rate(p):
        from feelwm_jax import similarity

        c = conv.encode(p, jnp.asarray(test[0].reshape(-1, 16, 16, 4)), SMALL).reshape(200, 6, 4, 8)
        g = conv.encode(p, jnp.asarray(test[1]), SMALL)
        best = np.argmax(np.asarray(jax.vmap(similarity.goal_similarity)(c, g)), 1)
        return np.mean(test[2][np.arange(200), best] == test[2].min(1))

    assert hit_rate(params) > hit_rate(conv.init_params(jax.random.key(0), SMALL)) + 0.2


def test_fit_stops_on_a_non_finite_loss():
    cand, goal, dist = _toy_groups(4)
    bad = lambda i: (cand, goal, np.full_like(dist, np.nan))
    with pytest.raises(FloatingPointError, match="diverged at step 1"):
        conv.fit(bad, SMALL, dataclasses.replace(conv.FitConfig(), steps=3, batch=4), log=lambda m: None)


def test_dataset_manifest_records_the_shipped_file(tmp_path):
    # What a dataset built with the default encoder stores, so that eval.models reloads the same file.
    from feelwm_jax.eval.models import encoder_from_manifest

    spec = encoders.load("patch_conv").spec
    manifest = {"encoder": {**spec.to_dict(), "weights": spec.weights}}
    assert encoder_from_manifest(tmp_path, json.loads(json.dumps(manifest))).spec == spec
