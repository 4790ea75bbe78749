"""experiments/goal_terms.py: goal terms scored on predicted endpoint tokens, judged by the true views."""

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import goal_terms as gt

from feelwm_jax import similarity


def _arrays(seed=0):
    """Six states of 32 candidates, heading change -2..2 rad. The true endpoint view is the goal plus noise
    that grows with |turn| (small turns land nearest the goal). Model 0 predicts the true views; model 1
    predicts them blurred toward the pool's average view the more a candidate turns (the failure the script
    exists for): under a distance term its big turns look nearest the goal."""
    rng = np.random.default_rng(seed)
    s, k, n, e = 6, 32, 4, 8
    turn = np.tile(np.linspace(-2.0, 2.0, k), (s, 1))
    goal = rng.normal(size=(s, n, e))
    true_tok = goal[:, None] + (0.3 + np.abs(turn))[..., None, None] * rng.normal(size=(s, k, n, e))
    w = (np.abs(turn) / 2.0)[..., None, None]  # 0 (no turn) .. 1 (the largest turns): how blurred
    blurred = (1 - w) * true_tok + w * true_tok.mean(1, keepdims=True)
    true_sim = gt.score("neg_l1", true_tok, goal)
    return {"names": np.array(["faithful", "blurred"]), "true_similarity": true_sim, "turn": turn,
            "goal_tokens": goal, "true_tokens": true_tok, "tokens_0": true_tok, "tokens_1": blurred}


def test_distance_terms_match_the_planners_goal_score():
    a = _arrays()
    for term in ("neg_l1", "neg_l2", "cosine"):
        want = np.stack([np.asarray(similarity.goal_score(jnp.asarray(p, jnp.float32), jnp.asarray(g, jnp.float32),
                                                           term)) for p, g in zip(a["tokens_1"], a["goal_tokens"],
                                                                                  strict=True)])
        np.testing.assert_allclose(gt.score(term, a["tokens_1"], a["goal_tokens"]), want, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="goal term must be one of"):
        gt.score("lpips", a["tokens_1"], a["goal_tokens"])


def test_a_blurring_model_over_scores_big_turns_and_the_judge_sees_it():
    got = gt.goal_terms(_arrays())
    faithful, blurred = got["models"]["faithful"]["neg_l1"], got["models"]["blurred"]["neg_l1"]
    assert faithful["spearman"] == pytest.approx(1.0) and faithful["elite_regret"] == pytest.approx(0.0, abs=1e-9)
    assert got["true_views"]["neg_l1"]["spearman"] == pytest.approx(1.0)
    # the blurred model's neg_l1 picks turning candidates the truth ranks low, and says so in every measure
    assert blurred["elite_regret"] > 0.05 and blurred["spearman"] < 0.5
    assert blurred["abs_turn_of_elites_rad"] > blurred["abs_turn_of_true_elites_rad"] + 0.5
    bias = blurred["z_bias_by_abs_turn"]
    assert bias["1.5-inf"] > 0.5 > bias["0-0.5"]
    # contrast to the pool's mean prediction discounts a view for being near the average one
    assert got["models"]["blurred"]["contrast_pool"]["elite_regret"] < blurred["elite_regret"]
    # and the pool spread says the blurred model's views sit closer together than the true ones
    assert got["pool_spread_ratio"]["faithful"] == pytest.approx(1.0)
    assert got["pool_spread_ratio"]["blurred"] < 0.8


def test_cli_refuses_arrays_without_tokens(tmp_path, capsys):
    a = _arrays()
    del a["true_tokens"]
    np.savez(tmp_path / "r.npz", **a)
    assert gt.main(["--ranking", str(tmp_path / "r.npz")]) == 2
    assert "--save-tokens" in capsys.readouterr().err
    assert gt.main(["--ranking", str(tmp_path / "none.npz")]) == 2
    np.savez(tmp_path / "ok.npz", **_arrays())
    assert gt.main(["--ranking", str(tmp_path / "ok.npz"), "--out", str(tmp_path / "o.json")]) == 0
    assert set(json.loads((tmp_path / "o.json").read_text())["models"]) == {"faithful", "blurred"}
