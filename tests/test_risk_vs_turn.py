"""experiments/risk_vs_turn.py: a risk head that learned a heading prior is told apart from one that sees the hazard."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import risk_vs_turn as rvt


def _arrays():
    """Four states of 16 candidates, heading changes -1..1 rad; the hazard is on the left in states 0-1 (the
    candidates turning left fail) and on the right in 2-3. Model 0 sees the hazard (its risk is the failure
    plus noise), model 1 is a heading prior (risk rises with left turns whatever the state)."""
    rng = np.random.default_rng(0)
    turn = np.tile(np.linspace(-1.0, 1.0, 16), (4, 1))
    failed = np.stack([turn[0] > 0.4, turn[1] > 0.4, turn[2] < -0.4, turn[3] < -0.4])
    sees = failed + 0.1 * rng.random((4, 16))
    prior = 0.5 + 0.3 * turn
    steps = lambda r: np.repeat(r[..., None], 8, -1)
    return {"names": np.array(["sees", "prior"]), "state_poses": np.zeros((4, 4), np.float32), "failed": failed,
            "turn": turn, "true_similarity": np.zeros((4, 16)), "similarity_0": np.zeros((4, 16)),
            "similarity_1": np.zeros((4, 16)), "risk_steps_0": steps(sees), "risk_steps_1": steps(prior)}


def test_a_heading_prior_inverts_where_the_hazard_is_on_the_other_side():
    got = rvt.risk_vs_turn(_arrays())
    assert got["mixed_states"] == [0, 1, 2, 3]
    np.testing.assert_allclose(got["turn_prior_auc"], [1.0, 1.0, 0.0, 0.0])
    sees, prior = got["models"]["sees"], got["models"]["prior"]
    assert sees["risk_auc_per_state"] == [1.0] * 4 and sees["corr_with_turn_prior"] is None  # constant AUC
    assert prior["risk_auc_per_state"] == [1.0, 1.0, 0.0, 0.0] and prior["risk_auc_within_state"] == 0.5
    assert prior["states_risk_rises_left"] == 4 and prior["spearman_risk_turn_mean"] > 0.99
    assert prior["corr_with_turn_prior"] > 0.99
    assert abs(sees["spearman_risk_turn_mean"]) < 0.5


def test_cli_writes_the_json_and_the_plot(tmp_path, capsys):
    path = tmp_path / "ranking_toy.npz"
    np.savez(path, **_arrays())
    out = tmp_path / "rvt.json"
    assert rvt.main(["--ranking", str(path), "--out", str(out), "--plot", "0", "2"]) == 0
    assert json.loads(out.read_text())["models"]["prior"]["risk_auc_within_state"] == 0.5
    assert out.with_suffix(".png").stat().st_size > 0
    assert rvt.main(["--ranking", str(path), "--plot", "9"]) == 2
    assert rvt.main(["--ranking", str(tmp_path / "none.npz")]) == 2
    assert "outside" in capsys.readouterr().err
