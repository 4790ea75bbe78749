"""World-model structure: shapes, causality, identity FiLM, shared step for training and rollout."""

import dataclasses

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import config, model, train
from feelwm_jax.batch import Batch, check_batch


def _inputs(cfg, key=0):
    k1, k2, k3 = jax.random.split(jax.random.key(key), 3)
    t, h = cfg.context_frames, cfg.horizon
    tokens = jax.random.normal(k1, (t + h, cfg.num_tokens, cfg.token_dim))
    proprio = jax.random.normal(k2, (t + h, cfg.proprio_window, cfg.proprio_channels))
    actions = jax.random.uniform(k3, (t + h - 1, 4), minval=0.05, maxval=0.5)
    return tokens, proprio, actions


@pytest.mark.parametrize("preset", ["tiny", "cpu", "paper", "onboard"])
@pytest.mark.parametrize("variant", ["visual", "noprop", "full"])
def test_rollout_shapes_for_every_preset_and_variant(preset, variant):
    """Shape-only (jax.eval_shape): the paper preset is never allocated."""
    cfg = config.get_preset(preset).model.with_variant(variant)
    t, h = cfg.context_frames, cfg.horizon
    params = jax.eval_shape(lambda: model.init_params(jax.random.key(0), cfg))
    tok = jax.ShapeDtypeStruct((t, cfg.num_tokens, cfg.token_dim), jnp.float32)
    pro = jax.ShapeDtypeStruct((t, cfg.proprio_window, cfg.proprio_channels), jnp.float32)
    act = jax.ShapeDtypeStruct((t + h - 1, 4), jnp.float32)
    out = jax.eval_shape(lambda p, a, b, c: model.rollout(p, cfg, a, b, c), params, tok, pro, act)
    assert out.tokens.shape == (h, cfg.num_tokens, cfg.token_dim)
    if variant == "visual":
        assert out.proprio is None and out.risk_logit is None
        assert "head_risk" not in params and "proprio_enc" not in params
    else:
        assert out.proprio.shape == (h, cfg.num_targets)
        assert out.risk_logit.shape == (h,)
    assert ("proprio_enc" in params) == (variant == "full")
    assert ("resampler" in params) == (preset == "onboard")


def test_paper_train_forward_shapes_batched():
    cfg = config.paper()
    b, t, h, m = 2, cfg.model.context_frames, cfg.model.horizon, cfg.model
    params = jax.eval_shape(lambda: model.init_params(jax.random.key(0), m))
    batch = Batch(
        tokens=jax.ShapeDtypeStruct((b, t + h, m.num_tokens, m.token_dim), jnp.float32),
        proprio=jax.ShapeDtypeStruct((b, t + h, m.proprio_window, m.proprio_channels), jnp.float32),
        actions=jax.ShapeDtypeStruct((b, t + h - 1, 4), jnp.float32),
        targets=jax.ShapeDtypeStruct((b, h, m.num_targets), jnp.float32),
        labels=jax.ShapeDtypeStruct((b, h), jnp.float32),
        valid=jax.ShapeDtypeStruct((b, h), jnp.float32),
    )
    tf = jax.ShapeDtypeStruct((b,), jnp.bool_)
    out = jax.eval_shape(lambda p, x, f: train.batched_forward(p, cfg, x, f, None), params, batch, tf)
    assert out.tokens.shape == (b, h, 256, 768) and out.risk_logit.shape == (b, h)


def test_paper_size_is_the_papers_transformer():
    cfg = config.paper().model
    params = jax.eval_shape(lambda: model.init_params(jax.random.key(0), cfg))
    assert params["blocks"]["attn"]["q"]["w"].shape == (6, 768, 768)
    assert params["blocks"]["mlp"]["fc1"]["w"].shape == (6, 768, 3072)
    assert params["proprio_enc"]["out"]["w"].shape[1] == 128


def test_dynamics_is_frame_block_causal(tiny_cfg, tiny_params):
    """d(output at frame i) / d(input at frame j > i) is exactly zero, and non-zero for j <= i."""
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    x = jax.random.normal(jax.random.key(1), (cfg.context_frames, cfg.num_tokens, cfg.width))
    grad = jax.jit(jax.grad(lambda x, i: jnp.sum(model.dynamics(params, cfg, x)[i] ** 2)))
    for i in range(cfg.context_frames):
        g = np.abs(np.asarray(grad(x, i))).sum(axis=(1, 2))
        assert np.all(g[i + 1 :] == 0.0), f"frame {i} sees later frames: {g}"
        assert np.all(g[: i + 1] > 0.0), f"frame {i} ignores its own or earlier frames: {g}"


@pytest.mark.parametrize("depth", [1, 2])
def test_current_frame_dynamics_equals_the_full_passes_last_frame(depth):
    """``current_only`` (what ``step`` runs: the last layer for the current frame alone) changes nothing
    of the current frame's output, adaLN modulation included (its zero init is perturbed away)."""
    cfg = dataclasses.replace(config.tiny().model, depth=depth)
    params = model.init_params(jax.random.key(0), cfg)
    flat, unflatten = jax.flatten_util.ravel_pytree(params)  # one draw: one compiled threefry call
    params = unflatten(flat + 0.1 * jax.random.normal(jax.random.key(1), flat.shape))
    x = jax.random.normal(jax.random.key(2), (cfg.context_frames, cfg.num_tokens, cfg.width))
    emb = model.action_embedding(params, cfg, jax.random.normal(jax.random.key(3), (cfg.context_frames, 4)))
    full = model.dynamics(params, cfg, x, act_emb=emb)
    current = model.dynamics(params, cfg, x, act_emb=emb, current_only=True)
    assert current.shape == (cfg.num_tokens, cfg.width)
    np.testing.assert_allclose(np.asarray(current), np.asarray(full[-1]), rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(full[-1] - full[0]))) > 1e-2  # the frames differ: the check can fail


def test_frame_causal_mask_layout():
    m = np.asarray(model.frame_causal_mask(3, 2))
    want = np.array([[1, 1, 0, 0, 0, 0]] * 2 + [[1, 1, 1, 1, 0, 0]] * 2 + [[1] * 6] * 2, bool)
    np.testing.assert_array_equal(m, want)


def test_training_prediction_never_sees_its_own_target(tiny_cfg, tiny_params):
    """Teacher-forced step h must not depend on ground-truth frames T+h onward (its target)."""
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames

    @jax.jit
    def grads(tok, pro, h):
        def f(tok, pro):
            out = model.forward_train(params, cfg, tok, pro, actions, True)
            return jnp.sum(out.tokens[h] ** 2) + jnp.sum(out.risk_logit[h]) + jnp.sum(out.proprio[h])

        return jax.grad(f, argnums=(0, 1))(tok, pro)

    for h in (0, 3, cfg.horizon - 1):
        g_tok, g_pro = grads(tokens, proprio, h)
        assert float(jnp.abs(g_tok[t + h :]).sum()) == 0.0
        assert float(jnp.abs(g_pro[t + h :]).sum()) == 0.0
        assert float(jnp.abs(g_tok[h + t - 1]).sum()) > 0.0  # the current frame matters


def _trained_film(params):
    """FiLM is the identity at init; give it weights so actions and proprio matter."""
    film = jax.tree_util.tree_map(lambda x: x, params["film"])
    film["fc2"]["w"] = 0.1 * jax.random.normal(jax.random.key(9), film["fc2"]["w"].shape)
    return {**params, "film": film}


def test_rollout_step_ignores_later_actions(tiny_cfg, tiny_params):
    cfg = tiny_cfg.model
    params = _trained_film(tiny_params["full"])
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames
    g = jax.jit(jax.grad(lambda a: jnp.sum(model.rollout(params, cfg, tokens[:t], proprio[:t], a).tokens[2] ** 2)))(
        actions
    )
    g = np.abs(np.asarray(g)).sum(axis=1)
    assert np.all(g[t - 1 + 3 :] == 0.0) and np.all(g[: t - 1 + 3] > 0.0)


def test_film_is_identity_at_init(tiny_cfg, tiny_params):
    """At init the step's prediction does not depend on actions or proprio at all."""
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames
    cond = model.encode_proprio(params, cfg, proprio[:t])
    a = model.step(params, cfg, tokens[:t], cond, actions[:t])
    b = model.step(params, cfg, tokens[:t], cond * 0 + 3.0, actions[:t] * 0 - 1.0)
    np.testing.assert_array_equal(a.tokens, b.tokens)


def test_action_blocks_start_as_identity_then_read_the_current_action():
    cfg = dataclasses.replace(config.tiny().model, action_blocks=True)
    params = model.init_params(jax.random.key(0), cfg)
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames
    cond = model.encode_proprio(params, cfg, proprio[:t])
    other = actions[:t].at[-1].set(jnp.array([0.8, 0.0, -0.5, 1.0]))
    step = lambda p, a: model.step(p, cfg, tokens[:t], cond, a).tokens
    np.testing.assert_array_equal(step(params, actions[:t]), step(params, other))  # zero-initialised
    ada = params["blocks"]["ada"]
    params["blocks"] = {**params["blocks"], "ada": {**ada, "w": 0.1 * jnp.ones_like(ada["w"])}}
    assert float(jnp.abs(step(params, actions[:t]) - step(params, other)).max()) > 1e-4


@pytest.mark.parametrize("pool", ["mean", "patches"])
def test_patch_pooled_heads_see_where_in_the_view(pool):
    """head_pool "patches": the physical heads read every patch, so swapping two patches of h_t (a rock moved
    from dead ahead to beside) changes the predicted risk; the paper's mean pool cannot tell."""
    cfg = dataclasses.replace(config.tiny().model, head_pool=pool)
    params = model.init_params(jax.random.key(0), cfg)
    h = jax.random.normal(jax.random.key(1), (cfg.num_tokens, cfg.width))
    tokens = jnp.zeros((cfg.num_tokens, cfg.token_dim))
    cond = jnp.ones((cfg.proprio_embed_dim,))
    risk = lambda x: float(model.readout(params, cfg, x, x, cond, tokens).risk_logit)
    swapped = h[jnp.array([1, 0] + list(range(2, cfg.num_tokens)))]
    moved = abs(risk(h) - risk(swapped))
    assert moved > 1e-4 if pool == "patches" else moved < 1e-5
    with pytest.raises(ValueError, match="head_pool"):
        dataclasses.replace(cfg, head_pool="max")
    # With the resampler the heads read h_t after it is restored to the N-token grid.
    rcfg = dataclasses.replace(cfg, resampler_latents=2)
    rparams = model.init_params(jax.random.key(0), rcfg)
    x_in = jax.random.normal(jax.random.key(2), (cfg.num_tokens, cfg.width))
    out = model.readout(rparams, rcfg, h[:2], x_in, cond, tokens)
    assert out.risk_logit.shape == () and np.isfinite(float(out.risk_logit))


def test_teacher_forced_step_one_equals_rollout_step_one(tiny_cfg, tiny_params):
    cfg = tiny_cfg.model
    t = cfg.context_frames
    for variant in ("visual", "noprop", "full"):
        c = cfg.with_variant(variant)
        params = tiny_params[variant]
        tokens, proprio, actions = _inputs(c, key=3)
        tf = model.forward_train(params, c, tokens, proprio, actions, True)
        ro = model.rollout(params, c, tokens[:t], proprio[:t], actions)
        np.testing.assert_allclose(tf.tokens[0], ro.tokens[0], rtol=1e-6, atol=1e-6)
        if c.physical_heads:
            np.testing.assert_allclose(tf.risk_logit[0], ro.risk_logit[0], rtol=1e-6, atol=1e-6)
        # ...and afterwards the two modes differ (so this test can fail): different inputs.
        assert float(jnp.abs(tf.tokens[1:] - ro.tokens[1:]).max()) > 1e-4


def test_teacher_forcing_runs_step_on_ground_truth_windows(tiny_cfg, tiny_params):
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    tokens, proprio, actions = _inputs(cfg, key=4)
    t = cfg.context_frames
    out = model.forward_train(params, cfg, tokens, proprio, actions, True)
    cond = model.encode_proprio(params, cfg, proprio)
    for h in range(cfg.horizon):
        one = model.step(params, cfg, tokens[h : h + t], cond[h : h + t], actions[h : h + t])
        np.testing.assert_allclose(out.tokens[h], one.tokens, rtol=1e-5, atol=1e-5)


def test_one_teacher_forcing_decision_per_sample(tiny_cfg, tiny_params, tiny_source):
    """Each sample of a mixed batch is exactly its all-teacher-forced or all-autoregressive run."""
    cfg = tiny_cfg
    params = tiny_params["full"]
    batch = tiny_source.batch(0)
    decision = jnp.array([True, False] * (batch.tokens.shape[0] // 2))
    fwd = jax.jit(lambda d: train.batched_forward(params, cfg, batch, d, None))
    mixed, all_tf, all_ar = fwd(decision), fwd(jnp.ones_like(decision)), fwd(jnp.zeros_like(decision))
    for i, d in enumerate(np.asarray(decision)):
        ref = all_tf if d else all_ar
        np.testing.assert_array_equal(mixed.tokens[i], ref.tokens[i])
        np.testing.assert_array_equal(mixed.risk_logit[i], ref.risk_logit[i])
    assert float(jnp.abs(all_tf.tokens - all_ar.tokens).max()) > 1e-4


def test_resampler_keeps_full_resolution_outputs():
    cfg = dataclasses.replace(config.tiny().model, num_tokens=8, resampler_latents=2)
    params = jax.jit(model.init_params, static_argnums=1)(jax.random.key(0), cfg)
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames
    out = jax.jit(lambda x: model.rollout(params, cfg, x, proprio[:t], actions))(tokens[:t])
    assert out.tokens.shape == (cfg.horizon, 8, cfg.token_dim)
    assert params["resampler"]["emb_latents"].shape == (2, cfg.width)
    # Every input patch of the current frame reaches the output grid through the latents.
    g = jax.jit(jax.grad(lambda x: jnp.sum(model.rollout(params, cfg, x, proprio[:t], actions).tokens[0, 0])))(
        tokens[:t]
    )
    assert np.all(np.abs(np.asarray(g[-1])).sum(-1) > 0)


def test_bad_inputs_raise_value_error_naming_shapes(tiny_cfg, tiny_params, tiny_source):
    cfg = tiny_cfg.model
    params = tiny_params["full"]
    tokens, proprio, actions = _inputs(cfg)
    t = cfg.context_frames
    with pytest.raises(ValueError, match=r"context tokens must be \[T, N, E\] = \(4, 4, 16\)"):
        model.rollout(params, cfg, tokens[: t - 1], proprio[:t], actions)
    with pytest.raises(ValueError, match="pass proprio windows"):
        model.rollout(params, cfg, tokens[:t], None, actions)
    with pytest.raises(ValueError, match=r"proprio window must be \[\.\.\., 50, 4\]"):
        model.encode_proprio(params, cfg, proprio[..., :3])
    with pytest.raises(ValueError, match=r"actions must be \[T\+H-1, 4\]"):
        model.rollout(params, cfg, tokens[:t], proprio[:t], actions[:, :3])
    batch = tiny_source.batch(0)
    with pytest.raises(ValueError, match=r"targets: expected shape \(8, 8, 4\), got \(8, 8, 3\)"):
        check_batch(batch._replace(targets=batch.targets[..., :3]), cfg)
    with pytest.raises(ValueError, match="expected a floating dtype"):
        check_batch(batch._replace(labels=batch.labels.astype(jnp.int32)), cfg)
