"""experiments/risk_rules.py: the elites' true failure rate under each goal/risk combination rule."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import risk_rules as rr


def _arrays():
    """Four states of 20 candidates. At states 0-1 the 4 candidates the goal term likes best all fail; the
    model's risk ranks them perfectly but spreads only ~0.004 (below the planner's 0.02 floor). States 2-3
    are safe, their risk noise of the same size. Model 1 predicts no risk (visual-only: skipped)."""
    s, k = 4, 20
    sim = np.tile(np.linspace(1.0, 0.0, k), (s, 1))  # candidate 0 nearest the goal
    failed = np.zeros((s, k), bool)
    failed[:2, :4] = True
    rng = np.random.default_rng(0)
    risk = 0.01 + 0.008 * failed + 0.0005 * rng.normal(size=(s, k))
    return {"names": np.array(["feel", "visual"]), "failed": failed, "true_similarity": sim,
            "similarity_0": sim, "similarity_1": sim, "risk_steps_0": np.repeat(risk[..., None], 3, -1),
            "turn": np.zeros((s, k))}


def test_ranks_share_ties_and_order_within_each_state():
    r = rr.within_state_ranks(np.array([[0.3, 0.1, 0.2], [1.0, 1.0, 0.0]]))
    np.testing.assert_allclose(r, [[2, 0, 1], [1.5, 1.5, 0]])


def test_the_floor_damps_a_narrow_risk_the_plain_and_rank_rules_heed():
    got = rr.risk_rules(_arrays(), lambda_fail=1.0, risk_std_floor=0.02, elite_fraction=0.1)
    assert got["risky_states"] == 2 and set(got["models"]) == {"feel"}
    feel = got["models"]["feel"]
    # goal only picks candidates 0-1 everywhere: all fail at the two risky states
    assert feel["goal_only"]["elite_failure_rate_at_risky_states"] == pytest.approx(1.0)
    assert feel["goal_only"]["elite_failure_rate"] == pytest.approx(0.5)
    assert feel["goal_only"]["elite_true_similarity"] == pytest.approx(1.0 - 0.5 / 19)
    # floored at 0.02 the risk term weighs ~0.2 of the goal's: still picks failing candidates
    assert feel["floored"]["elite_failure_rate_at_risky_states"] == pytest.approx(1.0)
    # unfloored (or by rank) the risk's ordering steers the elites off the failing four
    assert feel["plain"]["elite_failure_rate_at_risky_states"] == 0.0
    assert feel["rank"]["elite_failure_rate_at_risky_states"] == 0.0
    assert feel["plain"]["elite_true_similarity"] < feel["goal_only"]["elite_true_similarity"]
    assert feel["risk_spread_at_risky_states"] > feel["risk_spread_elsewhere"]
    with pytest.raises(ValueError, match="rule must be one of"):
        rr.rule_scores("max", np.zeros((1, 2)), np.zeros((1, 2)), 1.0, 0.0)


def test_cli_refuses_arrays_without_a_risk_model(tmp_path, capsys):
    a = _arrays()
    np.savez(tmp_path / "ok.npz", **a)
    assert rr.main(["--ranking", str(tmp_path / "ok.npz"), "--out", str(tmp_path / "o.json")]) == 0
    assert json.loads((tmp_path / "o.json").read_text())["risk_std_floor"] == pytest.approx(0.02)
    del a["risk_steps_0"]
    np.savez(tmp_path / "norisk.npz", **a)
    assert rr.main(["--ranking", str(tmp_path / "norisk.npz")]) == 2
    assert "predicts risk" in capsys.readouterr().err
