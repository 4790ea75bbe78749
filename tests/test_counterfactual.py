"""Counterfactual endpoint views: built from a small recorded dataset, rendered where the candidates end, fed to
training only with their weight, and refused for another dataset."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import config, train
from feelwm_jax.batch import check_batch
from feelwm_jax.data.dataset import DatasetError, load_manifest, model_shape
from feelwm_jax.data.sampler import DatasetSource
from feelwm_jax.data.sources import open_source
from feelwm_jax.eval.counterfactual_views import build_counterfactual_views, endpoint_renderer
from feelwm_jax.plan import PlannerConfig
from feelwm_jax.sim import control as ctl
from recorded import write_small_dataset

ANCHORS, CANDIDATES, RISK_CANDIDATES = 6, 3, 2


def tiny_config(dataset, weight: float = 0.0, risk_weight: float = 0.0) -> config.Config:
    cfg = config.build_config("tiny", data_shape=model_shape(load_manifest(dataset)))
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=4, counterfactual_weight=weight,
                                                              counterfactual_risk_weight=risk_weight))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    ds = tmp_path_factory.mktemp("ds") / "ds"
    write_small_dataset(tmp_path_factory.mktemp("episodes"), ds)
    out = tmp_path_factory.mktemp("views")
    summary = build_counterfactual_views(ds, out, tiny_config(ds).model, anchors=ANCHORS, candidates=CANDIDATES,
                                         risk_candidates=RISK_CANDIDATES, seed=1, batch=8, log=lambda m: None)
    return ds, out, summary


def test_views_hold_the_recorded_future_and_prior_draws_rendered_at_their_kinematic_endpoints(built):
    ds, out, summary = built
    z = dict(np.load(out / "views.npz"))
    assert z["actions"].shape == (ANCHORS, CANDIDATES, 8, 4) and z["end_tokens"].shape == (ANCHORS, CANDIDATES, 4, 16)
    assert json.loads((out / "summary.json").read_text()) == summary
    assert np.isfinite(summary["render_check"]["render_vs_recorded"])
    src = DatasetSource(ds, tiny_config(ds).model, 1, dts=(), schedules=(config.PLANNER_STEP_DURATIONS_S,),
                        prefetch=0)
    poses = np.asarray(src.arrays["poses"], np.float64)
    horizon_frames = int(src.offsets[0, -1])
    # Candidate 0 is the recorded future: composed from the present pose it lands on the recorded endpoint.
    kin = np.asarray(ctl.compose_pose_changes(jnp.asarray(poses[z["present"]]), jnp.asarray(z["actions"][:, 0])))
    np.testing.assert_allclose(kin[:, :2], poses[z["present"] + horizon_frames, :2], atol=2e-3)
    # The others are the planner's prior: its rates over the recorded step durations, inside its limits.
    dt = z["actions"][:, 1:, :, 3]
    np.testing.assert_allclose(dt, np.broadcast_to(config.PLANNER_STEP_DURATIONS_S, dt.shape), rtol=1e-6)
    rates = z["actions"][:, 1:, :, :3] / z["actions"][:, 1:, :, 3:]
    planner = PlannerConfig()
    assert np.all(rates >= np.asarray(planner.rate_low) - 1e-4)
    assert np.all(rates <= np.asarray(planner.rate_high) + 1e-4)
    assert not np.allclose(z["actions"][:, 1], z["actions"][:, 0])
    # Each stored view is the render at that candidate's kinematic endpoint (not at the present, not elsewhere).
    ends = np.asarray(ctl.compose_pose_changes(jnp.asarray(poses[z["present"]])[:, None].repeat(CANDIDATES, 1),
                                               jnp.asarray(z["actions"])))
    tokens_at = endpoint_renderer(ds, load_manifest(ds), batch=8)
    want = tokens_at(ends.reshape(-1, 3)).reshape(z["end_tokens"].shape)
    np.testing.assert_allclose(z["end_tokens"].astype(np.float32), want, atol=2e-2, rtol=2e-2)
    at_present = tokens_at(poses[z["present"]])
    assert np.abs(at_present - want[:, 1]).max() > 0.1


def test_views_reach_the_train_step_only_with_their_weight(built, tmp_path):
    ds, out, _ = built
    with pytest.raises(ValueError, match="go together"):
        open_source(tiny_config(ds), ds, out)
    with pytest.raises(ValueError, match="go together"):
        open_source(tiny_config(ds, 1.0), ds)
    cfg = tiny_config(ds, 1.0)
    source = open_source(cfg, ds, out, views_per_batch=2)
    batch = next(iter(source.iterate(0)))
    check_batch(batch, cfg.model)
    assert batch.views.tokens.shape[0] == 2 and source.batch(0, stream=1).views is None  # held out: unchanged
    stored = np.load(out / "views.npz")["actions"].reshape(-1, 8, 4)
    t = cfg.model.context_frames
    for future in batch.views.actions[:, t - 1:]:
        assert np.min(np.abs(stored - future).max(axis=(1, 2))) < 1e-6  # one of the stored candidates
    # The train step with these views (loss_views > 0) is checked with the risk samples below: one compile.
    other = tmp_path / "other"
    write_small_dataset(tmp_path / "episodes", other, episodes=4)
    with pytest.raises(DatasetError, match="was built from"):
        open_source(tiny_config(other, 1.0), other, out)


def test_the_risk_pool_holds_the_rendered_candidates_and_more_prior_draws_with_step_labels(built):
    _, out, summary = built
    z = dict(np.load(out / "views.npz"))
    k = CANDIDATES + RISK_CANDIDATES
    assert z["risk_actions"].shape == (ANCHORS, k, 8, 4) and z["risk_labels"].shape == (ANCHORS, k, 8)
    np.testing.assert_array_equal(z["risk_actions"][:, :CANDIDATES], z["actions"])
    assert not np.allclose(z["risk_actions"][:, CANDIDATES:], z["actions"][:, 1:1 + RISK_CANDIDATES])
    # Labels only turn on along a sequence (a contact stays unsafe), and the summary counts them.
    assert np.all(np.diff(z["risk_labels"].astype(int), axis=-1) >= 0)
    pool = summary["risk_pool"]
    assert pool["steps_unsafe"] == pytest.approx(z["risk_labels"].mean())
    assert 0 <= pool["recorded_both"] <= min(pool["recorded_hazard_hit"], pool["recorded_failure_ahead"])


def test_risk_views_are_drawn_half_from_hits_and_train_the_failure_head(built, tmp_path):
    ds, out, _ = built
    # The small dataset drives in the open: mark hits by hand, so the sampling has both kinds to draw from.
    views = tmp_path / "views"
    views.mkdir()
    (views / "summary.json").write_text((out / "summary.json").read_text())
    z = dict(np.load(out / "views.npz"))
    z["risk_labels"] = np.zeros_like(z["risk_labels"])
    z["risk_labels"][:, -1, 5:] = 1  # the last risk candidate of every anchor meets an obstacle at step 5
    np.savez(views / "views.npz", **z)
    with pytest.raises(ValueError, match="go together"):
        open_source(tiny_config(ds, 1.0), ds, views, risk_views_per_batch=4)
    cfg = tiny_config(ds, 1.0, 1.0)
    source = open_source(cfg, ds, views, views_per_batch=2, risk_views_per_batch=4)
    batch = next(iter(source.iterate(0)))
    check_batch(batch, cfg.model)
    v = batch.views
    np.testing.assert_array_equal(v.has_view, [1, 1, 0, 0, 0, 0])
    assert np.all(v.end_tokens[2:] == 0)
    np.testing.assert_array_equal(v.labels[2:].any(-1), [True, True, False, False])
    t = cfg.model.context_frames
    for future, lab in zip(v.actions[2:, t - 1:], v.labels[2:], strict=True):
        match = np.abs(z["risk_actions"].reshape(-1, 8, 4) - future).max(axis=(1, 2)) < 1e-6
        np.testing.assert_array_equal(z["risk_labels"].reshape(-1, 8)[np.argmax(match)], lab)
    optimizer = train.make_optimizer(cfg.train, 10)
    step = train.make_train_step(cfg, optimizer, 10)
    _, m = step(train.init_train_state(jax.random.key(0), cfg, optimizer), batch, jnp.float32(1.0))
    assert float(m["finite"]) == 1.0 and float(m["loss_views"]) > 0 and float(m["loss_views_risk"]) > 0
    without = tmp_path / "without"
    without.mkdir()
    (without / "summary.json").write_text((out / "summary.json").read_text())
    np.savez(without / "views.npz", **{k: a for k, a in z.items() if not k.startswith("risk_")})
    with pytest.raises(DatasetError, match="no risk pool"):
        open_source(cfg, ds, without, risk_views_per_batch=4)
