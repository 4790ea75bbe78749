"""experiments/fidelity_sites.py: the goal ranking of fidelity.json split by where its states lie."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import fidelity_sites as fsites


def _route():
    """Four states: two on the approach (x < 10), one in the site box, one past it."""
    poses = [[2.0, 0.0, 0.0, 0], [8.0, 0.5, 0.1, 1], [12.0, 1.0, 0.0, 2], [20.0, 0.0, 0.0, 3]]
    model = {"spearman_per_state": [0.8, 0.6, -0.2, None], "heading_bias_per_state": [0.1, 0.3, -0.9, 0.0],
             "score": {"spearman_per_state": [0.7, 0.5, 0.1, 0.4], "heading_bias_per_state": [0.0, 0.0, 0.0, 0.0]}}
    return {"state_poses": poses, "state_poses_fields": ["x", "y", "yaw", "goal_index"], "models": {"M": model}}


def test_states_are_grouped_by_box_and_line_and_averaged_per_group():
    res = fsites.split_states(_route(), site=(11.0, 13.0, 0.0, 2.0), before_x=10.0)
    assert res["groups"] == {"all": [0, 1, 2, 3], "site": [2], "before": [0, 1], "rest": [3]}
    m = res["models"]["M"]
    assert m["before"]["spearman"] == pytest.approx(0.7) and m["before"]["heading_bias_rad"] == pytest.approx(0.2)
    assert m["site"]["spearman"] == pytest.approx(-0.2) and m["site"]["score"]["spearman"] == pytest.approx(0.1)
    assert m["rest"]["spearman"] is None  # a state whose ranking had no spread is left out, not counted as 0
    assert m["all"]["spearman"] == pytest.approx(0.4)
    assert res["goal_index"]["site"] == [2]
    assert "| M | site | 1 | -0.20 | -0.90 | 0.10 |" in fsites.markdown(res)


def test_cli_reads_the_ranking_section_and_refuses_a_missing_route(tmp_path, capsys):
    f = tmp_path / "fidelity.json"
    f.write_text(json.dumps({"offline": {}, "ranking": {"forest": _route()}}))
    out = tmp_path / "sites.json"
    assert fsites.main(["--fidelity", str(f), "--route", "forest", "--site", "11", "13", "0", "2",
                        "--out", str(out)]) == 0
    assert json.loads(out.read_text())["groups"]["site"] == [2]
    assert fsites.main(["--fidelity", str(f), "--route", "hill", "--site", "0", "1", "0", "1"]) == 2
    assert "no route 'hill'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="state_poses"):
        fsites.split_states({"models": {}}, site=(0, 1, 0, 1))
