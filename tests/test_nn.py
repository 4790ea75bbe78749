"""Layers against numpy references with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import nn


def test_dense_and_layernorm_match_numpy():
    key = jax.random.key(0)
    p = nn.materialize(key, nn.init_dense(5, 3))
    p["b"] = jnp.arange(3.0)
    x = np.random.default_rng(0).normal(size=(2, 4, 5)).astype(np.float32)
    np.testing.assert_allclose(nn.dense(p, x), x @ np.asarray(p["w"]) + np.arange(3.0), rtol=1e-5, atol=1e-6)
    ln = {"scale": jnp.full((5,), 2.0), "bias": jnp.full((5,), 0.5)}
    ref = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5) * 2.0 + 0.5
    np.testing.assert_allclose(nn.layernorm(ln, x), ref, rtol=1e-5, atol=1e-5)


def _attention_ref(p, xq, xkv, mask, heads):
    q = xq @ np.asarray(p["q"]["w"]) + np.asarray(p["q"]["b"])
    k = xkv @ np.asarray(p["k"]["w"]) + np.asarray(p["k"]["b"])
    v = xkv @ np.asarray(p["v"]["w"]) + np.asarray(p["v"]["b"])
    hd = q.shape[-1] // heads
    out = np.zeros_like(q)
    for h in range(heads):
        sl = slice(h * hd, (h + 1) * hd)
        logits = q[:, sl] @ k[:, sl].T / np.sqrt(hd)
        logits = np.where(mask, logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        out[:, sl] = w @ v[:, sl]
    return out @ np.asarray(p["o"]["w"]) + np.asarray(p["o"]["b"])


def test_attention_with_mask_matches_reference():
    p = nn.materialize(jax.random.key(1), nn.init_attention(8))
    rng = np.random.default_rng(1)
    x = rng.normal(size=(6, 8)).astype(np.float32)
    mask = np.tril(np.ones((6, 6), bool))
    got = nn.attention(p, x, x, jnp.asarray(mask), 2)
    np.testing.assert_allclose(got, _attention_ref(p, x, x, mask, 2), rtol=1e-4, atol=1e-5)
    # Masked keys have no influence: changing the last token leaves earlier rows unchanged.
    x2 = x.copy()
    x2[-1] += 10.0
    got2 = nn.attention(p, x2, x2, jnp.asarray(mask), 2)
    np.testing.assert_array_equal(np.asarray(got)[:-1], np.asarray(got2)[:-1])
    with pytest.raises(ValueError, match="mask shape"):
        nn.attention(p, x, x, jnp.ones((5, 6), bool), 2)


def test_conv1d_same_padding_matches_numpy():
    p = nn.materialize(jax.random.key(2), nn.init_conv1d(3, 4, 5))
    x = np.random.default_rng(2).normal(size=(11, 3)).astype(np.float32)
    w = np.asarray(p["w"])  # [K, Cin, Cout]
    pad = np.pad(x, ((2, 2), (0, 0)))
    ref = np.stack([np.einsum("kc,kco->o", pad[i : i + 5], w) for i in range(11)])
    np.testing.assert_allclose(nn.conv1d(p, x), ref, rtol=1e-4, atol=1e-5)
    strided = nn.conv1d(p, x, stride=2)
    assert strided.shape == (6, 4)
    np.testing.assert_allclose(strided, ref[::2], rtol=1e-4, atol=1e-5)


def test_film_starts_as_identity_and_is_trainable():
    p = nn.materialize(jax.random.key(3), nn.init_film(6, 8, 16))
    x = jax.random.normal(jax.random.key(4), (3, 5, 8))
    c = jax.random.normal(jax.random.key(5), (3, 6))
    np.testing.assert_array_equal(nn.film(p, x, c), x)
    g = jax.grad(lambda q: jnp.sum(nn.film(q, x, c) ** 2))(p)
    assert float(jnp.abs(g["fc2"]["w"]).sum()) > 0  # the zero layer still receives gradient
    # Non-zero output layer: gamma scales, beta shifts, per frame.
    p["fc2"]["b"] = jnp.concatenate([jnp.full((8,), 1.0), jnp.full((8,), 2.0)])
    np.testing.assert_allclose(nn.film(p, x, c), x * 2.0 + 2.0, rtol=1e-6)


def test_dropout_identity_in_eval_and_scaled_in_training():
    x = jnp.ones((1000,))
    np.testing.assert_array_equal(nn.dropout(None, x, 0.5), x)
    y = np.asarray(nn.dropout(jax.random.key(0), x, 0.5))
    assert set(np.unique(y)) <= {0.0, 2.0}
    assert 0.4 < (y == 0).mean() < 0.6
    # At the paper's rate: ~10 % dropped (binomial std at n = 200k: 0.00067) and the mean kept.
    z = np.asarray(nn.dropout(jax.random.key(1), jnp.ones((200_000,)), 0.1))
    assert abs((z == 0).mean() - 0.1) < 0.003
    assert abs(z.mean() - 1.0) < 0.005


def test_hashed_dropout_masks_are_uniform_and_independent():
    """The counter-hash bits behind dropout: uniform bytes, no correlation between neighbours, between keys
    (split, or one fold_in apart), or along any axis of a batched draw (what vmap over keys gives)."""
    n = 1 << 18
    bits = np.asarray(nn.hashed_bits(jax.random.key(0), (n,)))
    counts = np.bincount(bits >> 24, minlength=256)  # top byte: chi-square with 255 dof, mean 255, sd 22.6
    chi2 = ((counts - n / 256) ** 2 / (n / 256)).sum()
    assert 150 < chi2 < 380, chi2
    u = bits / 2.0**32
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.01
    k0, k1 = jax.random.split(jax.random.key(3))
    others = [nn.hashed_bits(k1, (n,)), nn.hashed_bits(jax.random.fold_in(k0, 1), (n,))]
    for other in others:
        v = np.asarray(other) / 2.0**32
        assert abs(np.corrcoef(u, v)[0, 1]) < 0.01
        assert abs(((u < 0.1) == (v < 0.1)).mean() - (0.1**2 + 0.9**2)) < 0.005  # masks agree as chance does
    batched = np.asarray(jax.vmap(lambda k: nn.hashed_bits(k, (4096,)))(jax.random.split(jax.random.key(4), 64)))
    rows = batched / 2.0**32
    assert np.abs(np.corrcoef(rows)[np.triu_indices(64, 1)]).max() < 0.08  # 2016 pairs, sd 0.0156 each
    assert abs(rows.mean() - 0.5) < 0.005


def test_materialize_draws_independent_leaves_with_their_std():
    spec = {"a": nn.normal((200, 100), 0.5), "b": nn.normal((200, 100), 0.02), "c": nn.Init((3,), value=1.0)}
    spec["stacked"] = nn.stack(nn.init_dense(4, 5), 3)
    p = nn.materialize(jax.random.key(0), spec)
    assert abs(float(p["a"].std()) - 0.5 * 0.965) < 0.01  # clipping at 2 std shrinks std to ~0.965
    assert abs(float(p["b"].std()) - 0.02 * 0.965) < 0.0005
    assert abs(float(np.corrcoef(np.asarray(p["a"]).ravel(), np.asarray(p["b"]).ravel())[0, 1])) < 0.02
    np.testing.assert_array_equal(p["c"], np.ones(3))
    assert p["stacked"]["w"].shape == (3, 4, 5) and not np.allclose(p["stacked"]["w"][0], p["stacked"]["w"][1])
    q = nn.materialize(jax.random.key(0), spec)
    np.testing.assert_array_equal(p["a"], q["a"])  # deterministic given the key
