"""The fidelity benchmark's measurements: rank correlation, the candidate-ranking summary on toy rollouts with a
known answer, and the candidate physics (each state's candidates driven as worlds of their own)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import encoders, plan, similarity
from feelwm_jax.eval import candidate_fidelity as cf
from feelwm_jax.eval.closed_loop import ClosedLoop, LoopConfig, Method
from feelwm_jax.schema import PROPRIO_CHANNELS
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.routes import load_route, section
from feelwm_jax.sim.world import build_world, with_routes
from feelwm_jax.stats import ranks, roc_auc, spearman


def test_spearman_and_ranks():
    x = np.arange(50.0)
    assert spearman(x, x ** 3) == pytest.approx(1.0)
    assert spearman(x, -np.exp(x / 10)) == pytest.approx(-1.0)
    rng = np.random.default_rng(0)
    assert abs(spearman(rng.normal(size=4000), rng.normal(size=4000))) < 0.05
    assert np.isnan(spearman(x, np.ones_like(x)))
    np.testing.assert_allclose(ranks([3.0, 1.0, 3.0, 2.0]), [3.5, 1.0, 3.5, 2.0])
    assert roc_auc([0, 0, 1, 1], [0.1, 0.2, 0.3, 0.4]) == 1.0  # the AUC still ranks with ties counted half
    assert roc_auc([0, 1], [0.5, 0.5]) == 0.5


def _toy_rollout(kind):
    """A rollout_fn whose endpoint tokens point more toward the goal the further a candidate drives ("known")
    or at random ("random"). Goal: token direction e_0; other direction e_1."""

    def rollout(ctx, actions):  # actions [K, H, 4]
        dist = jnp.sum(actions[..., 0], -1)  # m driven forward
        if kind == "known":
            angle = jnp.pi / 2 * (1 - (dist - dist.min()) / (dist.max() - dist.min() + 1e-6))
        else:
            angle = jax.random.uniform(ctx, dist.shape, maxval=jnp.pi / 2)
        tok = jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)[:, None, :]  # [K, 1, 2]
        return plan.Rollout(tok, None)

    return rollout


def test_ranking_summary_on_toy_rollouts():
    pcfg = plan.PlannerConfig()
    rates = cf.first_iteration_rates(jax.random.key(0), pcfg, 6)  # [6, K, H, 3]
    actions = plan.to_actions(rates, pcfg)
    goal = jnp.asarray([[1.0, 0.0]])
    true = np.stack([np.asarray(jnp.sum(a[..., 0], -1)) for a in actions])  # "truth": distance driven

    def predicted(kind):
        fn = _toy_rollout(kind)
        return np.stack([np.asarray(similarity.goal_score(fn(jax.random.key(i), a).final_tokens, goal))
                         for i, a in enumerate(actions)])

    known = cf.ranking_summary(predicted("known"), true)
    assert known["spearman"] == pytest.approx(1.0, abs=1e-6) and known["elite_overlap"] == 1.0
    rand = cf.ranking_summary(predicted("random"), true)
    assert abs(rand["spearman"]) < 0.25, rand
    assert len(rand["spearman_per_state"]) == 6
    # Heading bias: a model whose ranking prefers the candidates that turn most to the left, against a truth
    # that prefers driving straight, puts its elites left of the true ones.
    turn = np.stack([np.asarray(jnp.sum(a[..., 2], -1)) for a in actions])
    straight = -np.abs(turn)
    assert cf.ranking_summary(straight, straight, turn=turn)["heading_bias_rad"] == pytest.approx(0.0)
    left = cf.ranking_summary(turn, straight, turn=turn)
    assert left["heading_bias_rad"] > 0.3 and len(left["heading_bias_per_state"]) == 6
    assert cf.ranking_summary(-turn, straight, turn=turn)["heading_bias_rad"] < -0.3
    steps = np.stack([np.linspace(0, 1, 12).reshape(2, 6), np.zeros((2, 6))], -1)  # [S, K, H]: step 2 is blind
    risk = cf.risk_summary(steps, np.arange(12).reshape(2, 6) >= 9)
    assert risk["risk_auc"] == 1.0 and risk["risk_counts"] == {"failing": 3, "safe": 9}
    assert risk["risk_auc_per_step"] == [1.0, 0.5] and risk["risk_states_mixed"] == 1
    assert risk["risk_auc_within_state"] == 1.0 and [m[:3] for m in risk["risk_mixed_states"]] == [(1, 3, 1.0)]
    # Within a state: a model that ranks each pool's candidates backwards, but whose pools with failures sit
    # higher overall, looks good pooled and is caught within each state.
    level = np.array([[0.0], [0.0], [0.0], [1.0]])
    failing = np.array([[False] * 6] * 3 + [[True, True, False, False, False, False]])
    backwards = level + np.array([[0.0] * 6] * 3 + [[0.0, 0.0, 0.1, 0.2, 0.3, 0.4]])
    mixed = cf.risk_summary(backwards[..., None], failing)
    assert mixed["risk_auc"] > 0.7 and mixed["risk_auc_within_state"] == 0.0
    assert cf.risk_summary(None, np.zeros((2, 6), bool))["risk_auc"] is None


def test_control_actions_execute_the_plan_in_control_steps():
    pcfg = plan.PlannerConfig()
    rates = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (len(pcfg.step_durations_s), 3)), jnp.float32)
    acts = cf.control_actions(rates, pcfg, 0.1)
    assert acts.shape == (34, 4)
    # The same total pose change as the plan's own steps (straight-line sums of rate x dt).
    np.testing.assert_allclose(np.sum(acts[:, :3], 0), np.sum(plan.to_actions(rates, pcfg)[:, :3], 0), atol=1e-5)
    np.testing.assert_allclose(acts[:, 3], 0.1)


@pytest.fixture(scope="module")
def park_candidates():
    """Two reference-follower worlds on park's first stretch, 2 s in; K = 4 candidates per world driven in
    physics: stand still, 0.5 m/s, 1 m/s, and 1 m/s again (a replica must repeat a replica)."""
    route = section(load_route("park"), 1)
    cfg = EnvConfig(start=route.name, start_mode="route_start", episode_seconds=30.0)
    world = with_routes(build_world(cfg.world, cfg.terrain_seed, cfg.robot), route)
    n, k = 2, 4
    env = RoughTerrainEnv(cfg, num_worlds=n, world=world)
    starts = np.asarray([[*route.reference[0], 0.0]] * n, np.float32)
    starts[:, 2] = np.arctan2(route.reference[1][1] - route.reference[0][1],
                              route.reference[1][0] - route.reference[0][0])
    starts[1, 1] += 0.3
    state = BatchedEnv(env).reset_at(jax.random.split(jax.random.key(0), n), jnp.asarray(starts),
                                     jnp.zeros(n, jnp.int32))
    enc = encoders.load("patch_dct", grid=2, dim=16)
    zeros = np.zeros((1, 1) + (4, 16), np.float32)  # one route: its last goal
    stats = (np.zeros(len(PROPRIO_CHANNELS), np.float32), np.ones(len(PROPRIO_CHANNELS), np.float32))
    pcfg = plan.PlannerConfig(num_candidates=k, elite_fraction=0.5)
    loop = ClosedLoop(BatchedEnv(env), enc, [Method("ref", "reference")], [n], pcfg, LoopConfig(), zeros,
                      np.asarray([[route.goals[-1]]], np.float32), np.ones(1), stats, context_frames=2)
    ls = loop.init(state, jax.random.key(1))
    ls, _ = loop.make_run(20)((None,), ls)
    physics = RoughTerrainEnv(cfg, num_worlds=n * k, world=world)
    base = BatchedEnv(physics).reset_at(jax.random.split(jax.random.key(0), n * k),
                                        jnp.asarray(np.repeat(starts, k, 0)), jnp.zeros(n * k, jnp.int32))
    speeds = jnp.asarray([0.0, 0.5, 1.0, 1.0])
    rates = jnp.zeros((n, k, len(pcfg.step_durations_s), 3)).at[..., 0].set(speeds[None, :, None])
    failed, end = jax.jit(cf.drive_candidates, static_argnums=0)(physics, base, ls.env,
                                                                  cf.control_actions(rates, pcfg, 0.1))
    return ls, np.asarray(failed), np.asarray(end)


def test_candidates_are_driven_from_each_worlds_state(park_candidates):
    ls, failed, end = park_candidates
    start = np.asarray(ls.env.obs["pose"])[:, [0, 1, 5]]
    assert not failed.any()
    moved = np.linalg.norm(end[..., :2] - start[:, None, :2], axis=-1)  # [n, K]
    assert (moved[:, 0] < 0.3).all(), moved  # standing still (it may roll a little)
    assert ((moved[:, 2] > 2.0) & (moved[:, 2] > moved[:, 1] + 0.8) & (moved[:, 1] > moved[:, 0] + 0.8)).all(), moved
    np.testing.assert_allclose(end[:, 2], end[:, 3], atol=1e-4)  # replicas of one state drive alike
    assert np.linalg.norm(end[0, 0, :2] - end[1, 0, :2]) > 0.2  # and each world's candidates start from its own


def test_fidelity_cli_refuses_bad_input(tmp_path, capsys):
    from feelwm_jax.cli import main

    assert main(["eval", "fidelity", "--ckpt", str(tmp_path), "--out", str(tmp_path / "o"), "--batch-size", "1"]) == 2
    assert "--batch-size >= 2" in capsys.readouterr().err
    assert main(["eval", "fidelity", "--ckpt", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["eval", "fidelity", "--ckpt", str(tmp_path), "--out", str(tmp_path / "o"), "--worlds", "0"]) == 2
    assert "worlds and snapshots" in capsys.readouterr().err


def test_fidelity_targets_are_judged_per_checkpoint():
    from feelwm_jax.eval.fidelity_report import targets_met

    offline = {"a": {"visual": 1.0, "visual_shuffled": 1.5, "copy_ratio_at_1s": 0.6},
               "b": {"visual": 1.0, "visual_shuffled": 1.1, "copy_ratio_at_1s": None}}
    ranking = {"park": {"models": {"a": {"spearman": 0.7, "risk_auc": 0.8}, "b": {"spearman": 0.9, "risk_auc": None}}},
               "hill": {"models": {"a": {"spearman": 0.65, "risk_auc": 0.7}, "b": {"spearman": 0.5, "risk_auc": None}}}}
    met = targets_met(offline, ranking)
    assert met["a"]["copy_ratio_at_1s"] == (0.6, True) and met["a"]["shuffle_gap"][1]
    assert met["a"]["spearman_worst_route"] == (0.65, True) and met["a"]["risk_auc_mean"] == (0.75, True)
    assert not met["b"]["copy_ratio_at_1s"][1] and not met["b"]["shuffle_gap"][1]
    assert met["b"]["spearman_worst_route"] == (0.5, False) and met["b"]["risk_auc_mean"] == (None, False)


def test_arc_sweep_measures_where_the_similarity_peaks():
    pcfg = plan.PlannerConfig()
    rates = np.asarray(cf.arc_rates(pcfg))
    yaw = rates[:, 0, 2]
    assert rates.shape == (pcfg.num_candidates, pcfg.horizon, 3)
    assert yaw[0] == pcfg.rate_low[2] and yaw[-1] == pcfg.rate_high[2] and np.all(rates[..., 0] == pcfg.prior_mean[0])
    true = np.repeat(-np.abs(yaw - 0.2)[None], 3, 0)  # the true view peaks turning 0.2 rad/s left ...
    pred = np.repeat(-np.abs(yaw - 0.6)[None], 3, 0)  # ... the model's at 0.6 rad/s
    got = cf.arc_summary(pred, true, yaw)
    assert got["bias_rad_s"] == pytest.approx(0.4, abs=2.1 / len(yaw))
    assert got["abs_error_rad_s"] == pytest.approx(got["bias_rad_s"])
    assert np.argmax(got["curve_true_z"]) == np.argmax(true[0]) and len(got["best_yaw_rate_pred"]) == 3
    assert cf.arc_summary(true, true, yaw)["bias_rad_s"] == 0.0
    assert got["peak_fit"] is None  # every state peaks at the same true yaw rate: no line to fit


def test_arc_peak_fit_separates_an_under_turning_model_from_a_one_sided_pull():
    yaw = np.linspace(-1.0, 1.0, 201)
    true_peaks = np.array([-0.3, -0.1, 0.0, 0.2])
    curves = lambda peaks: np.stack([-np.abs(yaw - w) for w in peaks])
    weak = cf.arc_summary(curves(2.0 * true_peaks), curves(true_peaks), yaw)["peak_fit"]
    assert weak["gain"] == pytest.approx(2.0, abs=0.05) and weak["offset_rad_s"] == pytest.approx(0.0, abs=0.01)
    pulled = cf.arc_summary(curves(true_peaks + 0.05), curves(true_peaks), yaw)["peak_fit"]
    assert pulled["gain"] == pytest.approx(1.0, abs=0.05) and pulled["offset_rad_s"] == pytest.approx(0.05, abs=0.01)


def test_score_summary_shows_a_risk_term_that_steers_the_planner_aside():
    pcfg = plan.PlannerConfig()
    actions = plan.to_actions(cf.first_iteration_rates(jax.random.key(1), pcfg, 4), pcfg)
    turn = np.stack([np.asarray(jnp.sum(a[..., 2], -1)) for a in actions])
    yaw = np.asarray(cf.arc_rates(pcfg)[:, 0, 2])
    arcs = np.repeat(yaw[None], 4, 0)
    straight, arc_true = -np.abs(turn), -np.abs(arcs)
    # The goal term is right (straight ahead); the risk term, tiny in absolute size, is lower on the left.
    risk, arc_risk = 1e-4 * (turn < 0.5), 1e-4 * (arcs < 0.5)
    got = cf._summaries(straight, risk, straight, turn, arc_true, arc_risk, arc_true, yaw, 0.1, 1.0)
    assert got["heading_bias_rad"] == pytest.approx(0.0) and got["arcs"]["bias_rad_s"] == 0.0
    assert got["score"]["heading_bias_rad"] > 0.1 and got["score"]["arcs"]["bias_rad_s"] > 0.4
    goal_only = cf._summaries(straight, risk, straight, turn, arc_true, arc_risk, arc_true, yaw, 0.1, 0.0)["score"]
    assert goal_only["heading_bias_rad"] == pytest.approx(0.0) and goal_only["arcs"]["bias_rad_s"] == 0.0
    assert "score" not in cf._summaries(straight, None, straight, turn, arc_true, None, arc_true, yaw, 0.1, 1.0)
    # The risk's side preference is reported as such: lower on the left (negative), its mean per arc.
    assert got["score"]["risk_turn_spearman"] < -0.5
    np.testing.assert_allclose(got["score"]["arcs_risk"], 1e-4 * (yaw < 0.5), atol=1e-9)
    graded = cf._summaries(straight, 0.01 + 1e-3 * turn, straight, turn, arc_true, arc_risk, arc_true, yaw, 0.1, 1.0)
    assert graded["score"]["risk_turn_spearman"] == pytest.approx(1.0)
