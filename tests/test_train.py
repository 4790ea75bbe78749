"""Training: schedules, optimizer masks, the jitted step, overfitting, NaN handling, the paper's claim
in miniature (proprio input raises failure AUC on the synthetic source) and, on the same runs, that
every variant conditions on its actions."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from feelwm_jax import config, train
from feelwm_jax.checkpoint import list_checkpoints
from feelwm_jax.eval.fidelity import synthetic_fidelity
from feelwm_jax.plan import PlannerConfig, planner_prior_actions


@pytest.mark.parametrize("frac,want", [(0.0, 1.0), (0.25, 1.0), (0.5, 0.75), (0.75, 0.5), (1.0, 0.5)])
def test_teacher_forcing_schedule(frac, want):
    cfg = config.paper().train
    assert float(train.teacher_forcing_prob(frac * 1000, 1000, cfg)) == pytest.approx(want)


def test_teacher_forcing_schedule_shape():
    cfg = config.paper().train
    p = np.asarray([train.teacher_forcing_prob(s, 100, cfg) for s in range(101)])
    assert np.all(p[:26] == 1.0) and np.all(p[75:] == 0.5) and np.all(np.diff(p) <= 0)


def test_learning_rate_warmup_then_cosine():
    cfg = config.paper().train
    lr = train.learning_rate_schedule(cfg, 2000)
    assert train.warmup_steps(cfg, 2000) == 100  # one of 20 epochs
    assert float(lr(0)) == 0.0
    assert float(lr(100)) == pytest.approx(6e-4)
    assert float(lr(50)) == pytest.approx(3e-4)
    assert float(lr(1050)) == pytest.approx(3e-4, rel=1e-2)  # half-way through the cosine
    assert float(lr(2000)) == pytest.approx(0.0, abs=1e-9)


def test_weight_decay_only_on_kernels(tiny_params):
    mask = train.decay_mask(tiny_params["full"])
    assert mask["in_proj"]["w"] and mask["blocks"]["attn"]["q"]["w"] and mask["proprio_enc"]["conv0"]["w"]
    assert not mask["in_proj"]["b"] and not mask["final_norm"]["scale"] and not mask["final_norm"]["bias"]
    assert not mask["emb_spatial"] and not mask["emb_temporal"]


def test_weight_decay_applied_by_the_optimizer(tiny_cfg, tiny_params):
    """With zero gradients only decayed leaves move."""
    cfg = dataclasses.replace(tiny_cfg.train, grad_clip_norm=1e9)
    opt = train.make_optimizer(cfg, 100)
    params = tiny_params["full"]
    state = opt.init(params)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    update = jax.jit(opt.update)
    for _ in range(10):  # past the warm-up, so the learning rate is non-zero
        updates, state = update(zeros, state, params)
    assert float(jnp.abs(updates["in_proj"]["w"]).max()) > 0
    assert float(jnp.abs(updates["final_norm"]["scale"]).max()) == 0.0
    assert float(jnp.abs(updates["emb_spatial"]).max()) == 0.0


def test_train_step_donates_and_does_not_recompile(tiny_train):
    state = tiny_train.fresh_state()
    old_leaf = state.params["in_proj"]["w"]
    state, m1 = tiny_train.train_step(state, tiny_train.source.batch(0), jnp.float32(2.0))
    assert old_leaf.is_deleted()  # the state was donated
    state, m2 = tiny_train.train_step(state, tiny_train.source.batch(1), jnp.float32(3.0))
    assert tiny_train.train_step._cache_size() == 1
    assert int(state.step) == 2
    assert float(m1["finite"]) == 1.0 and set(m1) >= {"loss", "loss_vis", "loss_prop", "loss_fail", "tf_prob"}


def test_tiny_batch_overfits(tiny_train):
    """A fixed tiny batch: the loss falls at least 10x. Judged on the best of the last 50 of 200 steps: the
    scheduled teacher forcing re-draws which samples roll out on their own predictions every step, so
    single steps are noisy (and the residual token head starts near the copy baseline, not far above it)."""
    state = tiny_train.fresh_state(seed=1)
    batch = tiny_train.source.batch(7)
    losses = []
    for _ in range(200):
        state, m = tiny_train.train_step(state, batch, jnp.float32(1.0))
        losses.append(float(m["loss"]))
    assert min(losses[-50:]) < losses[0] / 10, (losses[0], losses[-50:])


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(tiny_train, tmp_path):
    state = tiny_train.fresh_state()
    good = tiny_train.source.batch(0)
    bad = good._replace(tokens=good.tokens.at[0, 0, 0, 0].set(jnp.nan))
    batches = iter([good, good, bad, good])
    with pytest.raises(train.NonFiniteLossError, match="non-finite loss or gradient at step 3"):
        train.train_loop(
            state, tiny_train.train_step, batches, num_steps=4, pos_weight=1.0, log_every=0,
            checkpoint_dir=tmp_path, checkpoint_every=1, config=tiny_train.cfg,
        )
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000001", "step_00000002"]


def test_non_finite_step_leaves_state_unchanged(tiny_train):
    state = tiny_train.fresh_state()
    before = jax.tree_util.tree_map(np.asarray, state)
    good = tiny_train.source.batch(0)
    bad = good._replace(targets=good.targets.at[0].set(jnp.inf))
    state, m = tiny_train.train_step(state, bad, jnp.float32(1.0))
    assert float(m["finite"]) == 0.0
    for a, b in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def synthetic_runs():
    """Each variant trained once (300 steps, tiny), shared by the AUC and action-sensitivity tests."""
    return {v: synthetic_fidelity(v) for v in ("visual", "noprop", "full")}


def test_proprio_input_raises_failure_auc_on_synthetic_source(synthetic_runs):
    """The failure cause is visible only through proprioception: Feel-WM must beat w/o-proprio."""
    full, noprop = synthetic_runs["full"]["auc"], synthetic_runs["noprop"]["auc"]
    assert full > 0.85, full
    assert noprop < 0.65, noprop
    assert full - noprop > 0.25


def test_proprio_input_raises_physical_r2_and_auc_at_every_lead_time_on_synthetic_source(synthetic_runs):
    """The paper's Fig. 3 claim where it must hold: the synthetic physical targets and failures depend only on
    what the proprio window shows, so Feel-WM's rollout predicts them (R^2, AUC) and w/o proprio cannot."""
    full, noprop = synthetic_runs["full"]["physical"], synthetic_runs["noprop"]["physical"]
    assert "physical" not in synthetic_runs["visual"]
    assert full["within"]["r2_mean"] > 0.5 and noprop["within"]["r2_mean"] < 0.2, (full["within"], noprop["within"])
    assert set(full["by_lead"]) == set(noprop["by_lead"]) and len(full["by_lead"]) >= 8
    r2 = {lead: (f["r2_mean"], noprop["by_lead"][lead]["r2_mean"]) for lead, f in full["by_lead"].items()
          if f["r2_mean"] is not None}
    auc = {lead: (f["auc"], noprop["by_lead"][lead]["auc"]) for lead, f in full["by_lead"].items()
           if f["auc"] is not None and f["unsafe"] >= 3}
    assert len(r2) >= 8 and all(f > n + 0.1 for f, n in r2.values()), r2
    assert len(auc) >= 4 and all(f > n for f, n in auc.values()), auc


def test_every_variant_uses_its_actions_and_proprio_input_costs_no_visual_fidelity(synthetic_runs):
    """The synthetic tokens depend only on the actions: another sample's actions must at least double
    every variant's held-out visual loss, and the full model (whose proprio input is irrelevant to the
    tokens) must predict them within 1.2x as well as the w/o-proprio model. With the paper's joint heads
    (``head_coupling="joint"``) the full model's loss was 2.6x and its shuffle gap 1.4x (README)."""
    for variant, run in synthetic_runs.items():
        assert run["visual_shuffled"] >= 2.0 * run["visual"], (variant, run)
    assert synthetic_runs["full"]["visual"] <= 1.2 * synthetic_runs["noprop"]["visual"], synthetic_runs


def test_fidelity_benchmark_tells_a_trained_model_from_an_untrained_one(synthetic_runs):
    """The offline fidelity benchmark on the synthetic source (known dynamics): every trained variant beats
    the copy-the-last-frame baseline at every step duration and shows an action-shuffle gap; an untrained
    model does neither."""
    for variant, run in synthetic_runs.items():
        assert run["copy_ratio"] < 0.5, (variant, run["copy_ratio"])
        for dt, curves in run["per_dt"].items():
            assert max(curves["copy_ratio"]) < 1.0, (variant, dt, curves["copy_ratio"])
    untrained = synthetic_fidelity("full", steps=0)
    assert untrained["copy_ratio"] > 1.0 and untrained["copy_ratio_at_1s"] > 1.0, untrained
    assert untrained["ratio"] < 1.1, untrained
    assert set(untrained["per_dt"]) == {"0.1", "0.2", "0.5", "1"}


def test_module_clipping_keeps_a_spike_in_one_module_from_shrinking_the_others():
    grads = {"head_risk": {"w": jnp.full((4,), 10.0)}, "blocks": {"w": jnp.full((4,), 0.1)}}
    out, _ = train.clip_by_module_norm(1.0).update(grads, optax.EmptyState())
    np.testing.assert_allclose(np.linalg.norm(out["head_risk"]["w"]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(out["blocks"]["w"], 0.1)  # untouched: its own norm is 0.2
    glob, _ = optax.clip_by_global_norm(1.0).update(grads, optax.clip_by_global_norm(1.0).init(grads))
    assert float(glob["blocks"]["w"][0]) < 0.006  # the global norm scales it by 1/20


def test_planner_prior_actions_keep_the_context_and_durations_and_stay_in_the_rate_limits(tiny_source):
    batch = tiny_source.batch(0)
    t = tiny_source.model.context_frames
    planner = PlannerConfig()
    other = planner_prior_actions(jax.random.key(0), batch.actions, t, planner)
    np.testing.assert_array_equal(other[:, :t - 1], batch.actions[:, :t - 1])
    np.testing.assert_array_equal(other[:, t - 1:, 3], batch.actions[:, t - 1:, 3])
    rates = other[:, t - 1:, :3] / other[:, t - 1:, 3:]
    assert np.all(rates >= np.asarray(planner.rate_low) - 1e-5)
    assert np.all(rates <= np.asarray(planner.rate_high) + 1e-5)
    assert float(jnp.std(rates[..., 2])) > 0.2  # yaw rates spread as the CEM's first iteration (std 0.5)


def test_action_contrast_enters_the_train_step_with_its_weight(tiny_cfg, tiny_train):
    """The same state and batch through the plain step and a step with the contrast at weight 1: the loss
    differs by exactly the contrast term, which is reported with the share of steps the recorded actions win."""
    cfg = dataclasses.replace(tiny_train.cfg, train=dataclasses.replace(tiny_train.cfg.train,
                                                                         action_contrast_weight=1.0))
    step = train.make_train_step(cfg, tiny_train.optimizer, 100)
    batch = tiny_train.source.batch(3)
    _, plain = tiny_train.train_step(tiny_train.fresh_state(), batch, jnp.float32(1.0))
    _, m = step(tiny_train.fresh_state(), batch, jnp.float32(1.0))
    assert float(m["loss_contrast"]) > 0 and 0.0 <= float(m["loss_contrast_wins"]) <= 1.0
    np.testing.assert_allclose(float(m["loss"]), float(plain["loss"]) + float(m["loss_contrast"]), rtol=1e-5)
