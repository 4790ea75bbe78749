"""Open-loop planning (``feelwm eval open-loop``, the paper's Table 1): the trajectory metrics against ``evo`` (what
NWM's protocol computes them with), the queries, the frame conventions on a recorded arc, and the CLI end to end."""

import json

import numpy as np
import pytest

from feelwm_jax import plan
from feelwm_jax.cli import main as feelwm
from feelwm_jax.eval.open_loop import (
    baseline_actions,
    load_queries,
    make_queries,
    query_inputs,
    trajectory_errors,
    waypoints,
)
from recorded import true_pose, write_small_dataset


def _paths(q=6, h=8, seed=0):
    """Random smooth SE(2) paths from the origin: [q, h+1, 3]."""
    rng = np.random.default_rng(seed)
    acts = np.concatenate([rng.uniform(0, 0.5, (q, h, 1)), rng.normal(0, 0.05, (q, h, 1)),
                           rng.normal(0, 0.3, (q, h, 1)), np.full((q, h, 1), 0.4)], -1)
    return waypoints(acts)


def _evo(path):
    from evo.core.trajectory import PosePath3D

    poses = []
    for x, y, yaw in path:
        m = np.eye(4)
        m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        m[:2, 3] = x, y
        poses.append(m)
    return PosePath3D(poses_se3=poses)


def test_ate_and_rte_match_evo_and_have_known_answers():
    from evo.core import metrics

    plan_paths, truth = _paths(seed=0), _paths(seed=1)
    errs = trajectory_errors(plan_paths, truth)
    for i in range(len(truth)):
        # evo over the waypoints 1..H (APE) and over the H steps from the present (RPE, delta 1), no alignment.
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((_evo(truth[i, 1:]), _evo(plan_paths[i, 1:])))
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
        rpe.process_data((_evo(truth[i]), _evo(plan_paths[i])))
        assert errs["ate"][i] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
        assert errs["ade"][i] == pytest.approx(ape.get_statistic(metrics.StatisticsType.mean), rel=1e-9)
        assert errs["rte"][i] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    same = trajectory_errors(truth, truth)
    assert all(np.allclose(v, 0.0) for v in same.values())
    shifted = truth.copy()
    shifted[:, 1:, 1] += 1.0  # every waypoint 1 m to the side, the motion between them unchanged
    off = trajectory_errors(shifted, truth)
    for k in ("ade", "ate", "fde"):
        np.testing.assert_allclose(off[k], 1.0)
    np.testing.assert_allclose(off["rte"], np.sqrt(1.0 / 8))  # only the first step (from the present) moved


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "ds"
    write_small_dataset(tmp_path_factory.mktemp("episodes"), out)
    return out


def test_queries_are_seeded_held_out_and_tied_to_their_dataset(dataset, tmp_path):
    from feelwm_jax.data.dataset import load_manifest

    q = make_queries(dataset, count=20, seed=3)
    assert q == make_queries(dataset, count=20, seed=3) and q != make_queries(dataset, count=20, seed=4)
    val = [(e["start"], e["start"] + e["frames"]) for e in load_manifest(dataset)["episodes"] if e["split"] == "val"]
    frames = q["present_frames"]
    assert len(set(frames)) == 20
    assert all(any(a + 3 <= p and p + 32 < b for a, b in val) for p in frames)  # context and goal inside
    assert q["step_durations_s"] == pytest.approx([0.4] * 8)
    path = tmp_path / "queries.json"
    path.write_text(json.dumps(q))
    assert load_queries(path, dataset)["present_frames"] == frames
    other = tmp_path / "other"
    write_small_dataset(tmp_path / "episodes", other, episodes=4)
    with pytest.raises(ValueError, match="make new queries"):
        load_queries(path, other)
    with pytest.raises(ValueError, match="offers"):
        make_queries(dataset, count=10_000)
    with pytest.raises(ValueError, match="summing"):
        make_queries(dataset, count=5, step_durations_s=(0.4,) * 7)
    with pytest.raises(ValueError, match="whole number"):
        make_queries(dataset, count=5, horizon_s=3.25)


def test_recorded_arc_is_the_truth_and_constant_velocity_follows_it(dataset):
    """The episodes drive one arc (0.6 m/s, 0.2 rad/s): the truth of every query is that arc seen from the
    present pose, and holding the last context step's rates follows it."""
    q = make_queries(dataset, count=10)
    inputs = query_inputs(dataset, q)
    t = np.arange(9) * 0.4
    arc = true_pose(t)  # the arc from the origin, facing +x: the same in every present frame
    np.testing.assert_allclose(inputs.truth, np.broadcast_to(arc, inputs.truth.shape), atol=1e-4)
    np.testing.assert_allclose(inputs.past_actions[..., 3], 0.1)
    pcfg = plan.PlannerConfig(step_durations_s=tuple(q["step_durations_s"]))
    cv = trajectory_errors(waypoints(baseline_actions("constant_velocity", inputs, pcfg)), inputs.truth)
    # 3 cm: a plan step applies its rates x dt as one body-frame pose change (the chord of the 0.4 s arc is
    # taken at the 0.1 s chord's angle), the planner's own action model.
    assert cv["ade"].max() < 0.05, cv["ade"]
    prior = trajectory_errors(waypoints(baseline_actions("prior", inputs, pcfg)), inputs.truth)
    assert prior["ade"].min() > 0.1  # 0.5 m/s straight ahead is not the arc
    assert inputs.tokens.shape[:2] == (10, 4) and inputs.goal_tokens.shape == (10, 4, 16)


def test_cli_plans_every_model_on_the_same_queries(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert feelwm(["train", "--dataset", str(dataset), "--preset", "tiny", "--steps", "2", "--batch-size", "4",
                   "--out", str(run), "--eval-batches", "1", "--log-every", "1"]) == 0
    out = tmp_path / "ol"
    args = ["eval", "open-loop", "--ckpt", str(run), "--out", str(out), "--queries", "7", "--candidates", "8",
            "--iterations", "1"]
    assert feelwm(args) == 0
    result = json.loads((out / "open_loop.json").read_text())
    assert list(result["methods"]) == ["Straight-line prior", "Constant velocity", "run (full)"]
    assert all(len(m["per_query"]["ade"]) == 7 for m in result["methods"].values())
    assert (out / "open_loop_examples.png").exists() and "| run (full) |" in (out / "open_loop.md").read_text()
    first = json.loads((out / "queries.json").read_text())
    assert feelwm(args) == 0  # a second run reuses the query file
    assert json.loads((out / "queries.json").read_text()) == first
    assert "reusing the 7 queries" in capsys.readouterr().out
    # the file fixes the protocol: asking it for another horizon, schedule or count is refused, not ignored
    for extra in (["--horizon-s", "3.4"], ["--step-durations", "0.1", "0.1", "0.1", "0.1", "0.5", "0.5", "0.9", "0.9"]):
        assert feelwm(args + extra) == 2
        assert "holds queries with" in capsys.readouterr().err
    assert feelwm([a if a != "7" else "8" for a in args]) == 2
    assert feelwm(["eval", "open-loop", "--ckpt", str(run), "--dataset", str(tmp_path / "nowhere"),
                   "--out", str(tmp_path / "x")]) == 2
