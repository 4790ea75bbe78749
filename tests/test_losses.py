"""The objective on hand-computed inputs."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import config, losses
from feelwm_jax.batch import Batch
from feelwm_jax.model import StepOutput
from feelwm_jax.similarity import goal_distance, goal_score


def test_visual_loss_hand_computed():
    # One step, two patches, E = 2. Patch 0: pred (1, 0) vs target (0, 1): se = 1, cos = 0.
    # Patch 1: pred (2, 0) vs target (1, 0): se = 0.5, cos = 1.
    pred = jnp.array([[[[1.0, 0.0], [2.0, 0.0]]]])
    target = jnp.array([[[[0.0, 1.0], [1.0, 0.0]]]])
    got = losses.visual_loss(pred, target, jnp.ones((1, 1)), cosine_weight=0.1)
    want = ((1.0 + 0.1 * 1.0) + (0.5 + 0.1 * 0.0)) / 2
    assert float(got) == pytest.approx(want, rel=1e-6)


def test_visual_loss_masks_invalid_steps():
    pred = jnp.stack([jnp.zeros((1, 2)), 10 * jnp.ones((1, 2))])[None]  # [1, 2, 1, 2]
    target = jnp.zeros_like(pred)
    mask = jnp.array([[1.0, 0.0]])
    # Step 0: se 0, cos of the zero vector guarded to 0 -> 0.1 * 1; step 1 is masked out.
    assert float(losses.visual_loss(pred, target, mask, 0.1)) == pytest.approx(0.1)


def test_proprio_loss_channel_weights():
    pred = jnp.array([[[1.0, 2.0]], [[0.0, 0.0]]])  # [B=2, H=1, P=2]
    target = jnp.zeros_like(pred)
    got = losses.proprio_loss(pred, target, jnp.ones((2, 1)), jnp.array([3.0, 1.0]))
    # Sample 0: (3*1 + 1*4) / 4 = 1.75; sample 1: 0. Mean 0.875.
    assert float(got) == pytest.approx(0.875)


def test_failure_loss_class_weighting():
    logits = jnp.array([[0.0, 2.0, -1.0]])
    labels = jnp.array([[1.0, 0.0, 1.0]])
    pw = 4.0
    want = (
        pw * -math.log(0.5)  # positive, p = 0.5
        + -math.log(1 - 1 / (1 + math.exp(-2.0)))  # negative, p = sigmoid(2)
        + pw * -math.log(1 / (1 + math.exp(1.0)))  # positive, p = sigmoid(-1)
    ) / 3
    got = losses.failure_loss(logits, labels, jnp.ones((1, 3)), pw)
    assert float(got) == pytest.approx(want, rel=1e-6)
    # Weight 1 is plain BCE; the weight scales only the positive terms.
    plain = losses.failure_loss(logits, labels, jnp.ones((1, 3)), 1.0)
    neg_only = -math.log(1 - 1 / (1 + math.exp(-2.0))) / 3
    assert float(got - plain) == pytest.approx((pw - 1) * (float(plain) - neg_only), rel=1e-5)


def test_pos_weight_from_label_frequency():
    assert losses.pos_weight_from_frequency(0.2) == pytest.approx(4.0)
    assert losses.pos_weight_from_frequency(0.5) == pytest.approx(1.0)
    assert losses.pos_weight_from_frequency(1e-6) == 100.0  # capped
    with pytest.raises(ValueError):
        losses.pos_weight_from_frequency(1.5)


def _batch_and_outputs(cfg, dt):
    rng = np.random.default_rng(0)
    t, h, b = cfg.context_frames, cfg.horizon, 2
    actions = np.zeros((b, t + h - 1, 4), np.float32)
    actions[..., 3] = dt
    batch = Batch(
        tokens=jnp.asarray(rng.normal(size=(b, t + h, cfg.num_tokens, cfg.token_dim)), jnp.float32),
        proprio=jnp.zeros((b, t + h, cfg.proprio_window, cfg.proprio_channels)),
        actions=jnp.asarray(actions),
        targets=jnp.asarray(rng.normal(size=(b, h, cfg.num_targets)), jnp.float32),
        labels=jnp.asarray(rng.random((b, h)) < 0.3, jnp.float32),
        valid=jnp.ones((b, h)),
    )
    out = StepOutput(
        tokens=jnp.asarray(rng.normal(size=(b, h, cfg.num_tokens, cfg.token_dim)), jnp.float32),
        proprio=jnp.asarray(rng.normal(size=(b, h, cfg.num_targets)), jnp.float32),
        risk_logit=jnp.asarray(rng.normal(size=(b, h)), jnp.float32),
    )
    return batch, out


@pytest.mark.parametrize("dt,n_within", [(0.1, 8), (0.2, 5), (0.5, 2), (1.0, 1)])
def test_physical_mask_keeps_steps_within_h_p(dt, n_within):
    cfg = config.tiny().model
    batch, _ = _batch_and_outputs(cfg, dt)
    mask = np.asarray(losses.physical_mask(batch, cfg, 1.0))
    assert mask.shape == (2, cfg.horizon)
    np.testing.assert_array_equal(mask[0], [1.0] * n_within + [0.0] * (cfg.horizon - n_within))


@pytest.mark.parametrize("dt", [0.2, 0.5, 1.0])
def test_targets_beyond_h_p_do_not_change_the_loss(dt):
    cfg = config.tiny()
    batch, out = _batch_and_outputs(cfg.model, dt)
    base, terms = losses.total_loss(out, batch, cfg.model, cfg.train, 3.0)
    n_within = int(round(1.0 / dt))
    changed = batch._replace(
        targets=batch.targets.at[:, n_within:].add(100.0),
        labels=batch.labels.at[:, n_within:].set(1.0 - batch.labels[:, n_within:]),
    )
    again, _ = losses.total_loss(out, changed, cfg.model, cfg.train, 3.0)
    assert float(again) == float(base)
    # ...while a change within H_p does change it (so this test can fail).
    inside = batch._replace(targets=batch.targets.at[:, 0].add(1.0))
    assert float(losses.total_loss(out, inside, cfg.model, cfg.train, 3.0)[0]) != float(base)
    # The visual loss still applies at every step.
    far = batch._replace(tokens=batch.tokens.at[:, -1].add(1.0))
    assert float(losses.total_loss(out, far, cfg.model, cfg.train, 3.0)[1]["vis"]) != float(terms["vis"])


def test_risk_horizon_extends_only_the_failure_loss():
    """TrainConfig.risk_horizon_s: labels beyond H_p then count (the planner averages risk over 3.4 s),
    the proprio targets there still do not."""
    cfg = config.tiny()
    batch, out = _batch_and_outputs(cfg.model, 0.5)  # H_p = 1 s: steps 1-2 of 8
    far_labels = batch._replace(labels=batch.labels.at[:, 2:].set(1.0 - batch.labels[:, 2:]))
    far_targets = batch._replace(targets=batch.targets.at[:, 2:].add(100.0))
    longer = dataclasses.replace(cfg.train, risk_horizon_s=3.0)  # steps 1-6
    fail = lambda b, t: float(losses.total_loss(out, b, cfg.model, t, 3.0)[1]["fail"])
    prop = lambda b, t: float(losses.total_loss(out, b, cfg.model, t, 3.0)[1]["prop"])
    assert fail(far_labels, cfg.train) == fail(batch, cfg.train)
    assert fail(far_labels, longer) != fail(batch, longer)
    assert prop(far_targets, longer) == prop(batch, longer)
    beyond = batch._replace(labels=batch.labels.at[:, 6:].set(1.0 - batch.labels[:, 6:]))
    assert fail(beyond, longer) == fail(batch, longer)  # 3.5 s and 4 s lie beyond 3 s
    with pytest.raises(ValueError, match="risk_horizon_s"):
        dataclasses.replace(cfg.train, risk_horizon_s=-1.0)


def test_total_loss_combines_terms_with_paper_weights():
    cfg = config.tiny()
    batch, out = _batch_and_outputs(cfg.model, 0.1)
    loss, terms = losses.total_loss(out, batch, cfg.model, cfg.train, 2.0)
    assert set(terms) == {"vis", "prop", "fail"}
    assert float(loss) == pytest.approx(float(terms["vis"] + 0.5 * terms["prop"] + 1.0 * terms["fail"]), rel=1e-6)
    visual = dataclasses.replace(cfg.model, proprio_input=False, physical_heads=False)
    loss_v, terms_v = losses.total_loss(out._replace(proprio=None, risk_logit=None), batch, visual, cfg.train, 2.0)
    assert set(terms_v) == {"vis"} and float(loss_v) == float(terms["vis"])


def test_goal_distance_is_the_planners_neg_l1_term_by_hand():
    pred = np.asarray(jax.random.normal(jax.random.key(0), (5, 6, 8)))
    goal = np.asarray(jax.random.normal(jax.random.key(1), (6, 8)))

    def ln(x):
        return (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-6)

    by_hand = np.abs(ln(pred) - ln(goal)[None]).mean(axis=(1, 2))
    np.testing.assert_allclose(goal_distance(jnp.asarray(pred), jnp.asarray(goal)[None]), by_hand, rtol=1e-5)
    np.testing.assert_allclose(-goal_score(jnp.asarray(pred), jnp.asarray(goal), "neg_l1"), by_hand, rtol=1e-5)


def test_action_contrast_rewards_the_rollout_that_matches_the_recorded_future():
    target = jax.random.normal(jax.random.key(0), (2, 3, 4, 8))
    other = target + jax.random.normal(jax.random.key(1), target.shape)
    mask = jnp.ones((2, 3))
    right, wins_right = losses.action_contrast_loss(target, other, target, mask, 0.01)
    wrong, wins_wrong = losses.action_contrast_loss(other, target, target, mask, 0.01)
    assert float(wins_right) == 1.0 and float(wins_wrong) == 0.0
    assert float(right) < 1e-6  # far past the margin: nothing left to learn
    # Wrong way round: the smooth hinge is the distance gap itself (plus at most temperature * log 2).
    gap = jnp.mean(goal_distance(other, target))
    assert abs(float(wrong) - float(gap)) < 0.01 * np.log(2) + 1e-6
    # Masked steps do not count: only the first sample's first step, and there the recorded actions lose.
    mixed = jnp.concatenate([other[:1], target[1:]])
    only = jnp.zeros((2, 3)).at[0, 0].set(1.0)
    _, wins = losses.action_contrast_loss(mixed, target, target, only, 0.01)
    assert float(wins) == 0.0
    with pytest.raises(ValueError, match="temperature"):
        losses.action_contrast_loss(target, other, target, mask, 0.0)
