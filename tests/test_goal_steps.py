"""experiments/goal_steps.py: each horizon step's predicted goal term judged by the true endpoint views."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import goal_steps as gs


def _arrays(seed=0):
    """Eight states (goal image 0 for the first five, 1 for the rest) of 32 candidates, 4 horizon steps.
    Model 0's endpoint term is collapsed (a tenth of the truth plus noise) while its step 3 follows the
    truth closely; model 1 is faithful at the endpoint."""
    rng = np.random.default_rng(seed)
    s, k, h = 8, 32, 4
    true_sim = rng.normal(size=(s, k))
    turn = np.tile(np.linspace(-1.5, 1.5, k), (s, 1))
    collapsed = np.stack([rng.normal(size=(s, k)), rng.normal(size=(s, k)),
                          true_sim + 0.1 * rng.normal(size=(s, k)), 0.1 * true_sim + rng.normal(size=(s, k))], -1)
    faithful = np.repeat(true_sim[..., None], h, -1)
    poses = np.zeros((s, 4), np.float32)
    poses[5:, 3] = 1
    return {"names": np.array(["collapsed", "faithful"]), "true_similarity": true_sim, "turn": turn,
            "state_poses": poses, "similarity_steps_0": collapsed, "similarity_steps_1": faithful}


def test_an_earlier_step_that_follows_the_truth_ranks_better_than_a_collapsed_endpoint():
    got = gs.goal_steps(_arrays())
    c, f = got["models"]["collapsed"]["all"], got["models"]["faithful"]["all"]
    assert c["step"][2]["spearman"] > 0.9 > 0.5 > c["step"][3]["spearman"]
    assert c["step"][2]["elite_regret"] < c["step"][3]["elite_regret"]
    assert c["mean_from"][3] == c["step"][3]  # the mean from the endpoint is the endpoint
    assert f["step"][3]["spearman"] == pytest.approx(1.0) and f["step"][3]["elite_regret"] == pytest.approx(0.0)
    per_goal = got["models"]["collapsed"]["per_goal"]
    assert {g: v["states"] for g, v in per_goal.items()} == {"0": 5, "1": 3}


def test_refuses_arrays_without_steps_or_of_the_wrong_shape(tmp_path, capsys):
    a = _arrays()
    with pytest.raises(ValueError, match="does not match"):
        gs.step_scores(a["similarity_steps_0"][:, :5], a["true_similarity"], a["turn"])
    del a["similarity_steps_0"]
    np.savez(tmp_path / "old.npz", **a)
    assert gs.main(["--ranking", str(tmp_path / "old.npz")]) == 2
    assert "similarity_steps_0" in capsys.readouterr().err
    np.savez(tmp_path / "ok.npz", **_arrays())
    assert gs.main(["--ranking", str(tmp_path / "ok.npz"), "--out", str(tmp_path / "o.json")]) == 0
    assert set(json.loads((tmp_path / "o.json").read_text())["models"]) == {"collapsed", "faithful"}
