"""`feelwm eval closed-loop` end to end on a tiny checkpoint: the checkpoint's dataset gives the encoder
and proprio stats, every method runs paired episodes from the same starts, and the report folder holds
the tables, figures, video and every metric. Goal frames come from a prepared cache (no traversal)."""

import json

import jax
import numpy as np
import optax
import pytest

from feelwm_jax import checkpoint, cli, train
from feelwm_jax.config import get_preset
from feelwm_jax.data.dataset import SCHEMA_VERSION
from feelwm_jax.eval.episodes import start_poses
from feelwm_jax.eval.goals import GOAL_SPACING_M, GoalSet, world_fingerprint
from feelwm_jax.eval.metrics import CONTINUOUS_METRICS, RATE_METRICS
from feelwm_jax.eval.models import load_model, resolve_checkpoint
from feelwm_jax.sim.env import EnvConfig
from feelwm_jax.sim.routes import load_route

STEPS = 20  # one compiled chunk; the time limit ends the episodes before it


def _tiny_run(tmp, stats_mean):
    cfg = get_preset("tiny")
    cfg = cfg.__class__(**{**cfg.__dict__, "model": cfg.model.__class__(
        **{**cfg.model.__dict__, "proprio_channels": 21})})
    ds = tmp / "ds"
    ds.mkdir()
    manifest = {"schema_version": SCHEMA_VERSION,
                "encoder": {"name": "patch_dct", "grid": [2, 2], "tokens_per_frame": 4, "token_dim": 16,
                            "channels": "rgbd", "weights": None, "fitted_on_this_dataset": False},
                "proprio_stats": {"mean": [stats_mean] * 21, "std": [2.0] * 21}}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    state = train.init_train_state(jax.random.key(0), cfg, optax.adam(1e-3))
    run = tmp / "run"
    checkpoint.save_checkpoint(run / "checkpoints", state, cfg,
                               extra={"source": {"kind": "dataset", "path": str(ds)}})
    return run, ds


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    run, ds = _tiny_run(tmp, 0.5)
    route = load_route("park")
    rng = np.random.default_rng(0)
    goals = GoalSet("park", np.asarray(route.goals, np.float32), np.zeros(len(route.goals), np.float32),
                    rng.integers(0, 255, (len(route.goals), 64, 64, 3), dtype=np.uint8),
                    np.full((len(route.goals), 64, 64), 5.0, np.float32), np.arange(len(route.goals), dtype=np.float32),
                    GOAL_SPACING_M, np.asarray(route.reference, np.float32), 40.0,
                    world_fingerprint(route, EnvConfig(), GOAL_SPACING_M, 0.6))
    goals.save(tmp / "goals" / f"goals_park_{GOAL_SPACING_M:g}m.npz")  # the cache the CLI reads: no recording
    out = tmp / "report"
    rc = cli.main(["eval", "closed-loop", "--ckpt", str(run), "--route", "park", "--episodes", "2",
                   "--candidates", "8", "--iterations", "1", "--lambda-fail", "1", "0", "--time-limit", "0.6",
                   "--goal-objective", "neg_l2", "--start-lateral", "1.0", "--start-yaw", "0.2", "--out", str(out),
                   "--goals-dir", str(tmp / "goals")])
    return rc, out, run, ds


def test_model_loads_with_its_datasets_encoder_and_stats(evaluated):
    _, _, run, ds = evaluated
    m = load_model(run)
    assert m.checkpoint == resolve_checkpoint(run) and m.dataset == ds
    assert (m.encoder.spec.name, m.encoder.spec.tokens_per_frame, m.encoder.spec.token_dim) == ("patch_dct", 4, 16)
    np.testing.assert_allclose(m.proprio_stats[0], 0.5)
    np.testing.assert_allclose(m.proprio_stats[1], 2.0)


def test_synthetic_checkpoints_are_refused(tmp_path):
    cfg = get_preset("tiny")
    state = train.init_train_state(jax.random.key(0), cfg, optax.adam(1e-3))
    checkpoint.save_checkpoint(tmp_path / "checkpoints", state, cfg, extra={"source": {"kind": "synthetic"}})
    with pytest.raises(ValueError, match="synthetic"):
        load_model(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "nothing")


def test_models_with_other_encoders_or_stats_are_not_evaluated_together(tmp_path):
    """The loop shares one encoder and one proprio standardization: checkpoints whose datasets differ in
    either are refused, even when the encoder descriptions agree (only the parameters differ)."""
    import dataclasses

    from feelwm_jax.eval.pipeline import shared_encoder

    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
    a, b = load_model(_tiny_run(tmp_path / "a", 0.5)[0]), load_model(_tiny_run(tmp_path / "b", 0.5)[0])
    encoder, stats = shared_encoder({"visual": a, "full": b})
    assert encoder is a.encoder and stats is a.proprio_stats
    other_stats = load_model(_tiny_run(tmp_path / "c", 0.7)[0])
    with pytest.raises(ValueError, match="proprio statistics"):
        shared_encoder([a, other_stats])
    perturbed = jax.tree_util.tree_map(lambda x: x * 1.01, a.encoder.params)
    assert jax.tree_util.tree_leaves(perturbed), "the encoder has parameters to perturb"
    other_encoder = dataclasses.replace(b, encoder=b.encoder._replace(params=perturbed))
    assert other_encoder.encoder_desc == a.encoder_desc
    with pytest.raises(ValueError, match="another encoder"):
        shared_encoder([a, other_encoder])
    # The loop feeds the simulated robot's channels: a Husky model (21) cannot drive the legged robot (65).
    with pytest.raises(ValueError, match="simulated anymal gives 65"):
        shared_encoder([a], robot="anymal")
    legged = dataclasses.replace(a, model_cfg=dataclasses.replace(a.model_cfg, proprio_channels=65))
    assert shared_encoder([legged], robot="anymal")[0] is a.encoder


def test_fidelity_cli_drives_the_robot_its_checkpoints_were_trained_on(tmp_path, capsys):
    """`eval fidelity --robot` picks the simulated robot of the ranking half: a Husky checkpoint is refused for
    the legged robot before anything is compiled or recorded."""
    run, _ = _tiny_run(tmp_path, 0.5)
    out = tmp_path / "fid"
    assert cli.main(["eval", "fidelity", "--ckpt", str(run), "--robot", "anymal", "--out", str(out)]) == 2
    assert "simulated anymal gives 65" in capsys.readouterr().err
    assert not (out / "goals").exists()


def test_fidelity_cli_scores_a_route_part(tmp_path, capsys, monkeypatch):
    """`eval fidelity --from-goal K` scores the rest of each route from route goal K (its states and goal
    images), and refuses a goal no part starts at."""
    import feelwm_jax.cli.eval as cli_eval

    run, _ = _tiny_run(tmp_path, 0.5)
    seen = {}
    monkeypatch.setattr(cli_eval, "evaluate_fidelity",
                        lambda models, routes, out, *a, **k: seen.update(routes=routes) or {"targets_met": {}})
    assert cli.main(["eval", "fidelity", "--ckpt", str(run), "--route", "park", "--from-goal", "2",
                     "--out", str(tmp_path / "fid")]) == 0
    (part,) = seen["routes"]
    assert part.name == "park-from-goal2" and part.goals == load_route("park").goals[2:]
    assert cli.main(["eval", "fidelity", "--ckpt", str(run), "--route", "park", "--from-goal", "0",
                     "--out", str(tmp_path / "fid0")]) == 2
    assert "a route part starts at goal 1" in capsys.readouterr().err


def test_every_method_and_metric_is_reported(evaluated):
    rc, out, _, _ = evaluated
    assert rc == 0
    for f in ("report.md", "metrics.json", "trajectories_park.png", "roughness_park.png", "paired_park.mp4",
              "goals_park.png"):
        assert (out / f).stat().st_size > 0, f
    data = json.loads((out / "metrics.json").read_text())
    (r,) = data["routes"]
    names = [m["name"] for m in r["methods"]]
    assert names[2:] == ["Reference follower", "Straight to goal", "True-view oracle"]  # the default controllers
    assert [m["lambda_fail"] for m in r["methods"][:2]] == [1.0, 0.0]
    eps = r["per_episode"]
    assert len(eps) == 10  # 5 methods x 2 episodes
    for e in eps:
        for k in (*RATE_METRICS, *CONTINUOUS_METRICS, "time_to_goal"):
            assert k in e
        assert e["end"] == "timeout" and abs(e["duration"] - 0.6) < 1e-6 and e["success"] is False
    for name in names:
        agg = r["aggregate"][name]
        assert agg["n"] == 2 and agg["progress"]["n"] == 2
    report = (out / "report.md").read_text()
    assert all(n in report for n in names)
    assert "planner goal objective: neg_l2" in data["notes"]  # --goal-objective reached the planner


def test_episodes_are_paired_across_methods(evaluated):
    _, out, _, _ = evaluated
    eps = json.loads((out / "metrics.json").read_text())["routes"][0]["per_episode"]
    starts = start_poses(load_route("park"), 2, 0, 1.0, 0.2)  # --start-lateral 1 --start-yaw 0.2
    for e in eps:
        np.testing.assert_allclose(e["start_pose"], starts[e["episode"]], atol=1e-6)
    assert not np.allclose(starts[0], starts[1])


def test_bad_start_noise_is_refused(tmp_path, capsys):
    assert cli.main(["eval", "closed-loop", "--controllers", "reference", "--route", "park", "--start-lateral", "-1",
                     "--out", str(tmp_path / "r")]) == 2
    assert "--start-lateral must be >= 0" in capsys.readouterr().err


def test_checkpoints_of_one_run_get_distinct_labels(tmp_path):
    """A training-length curve (several checkpoints of one run in one evaluation) needs one method name per
    checkpoint: the step folder is added where runs share a name, a position where nothing else tells them
    apart; a lone run keeps its name."""
    from feelwm_jax.cli.eval import _checkpoint_labels

    ckpts = [tmp_path / "full" / "checkpoints" / f"step_{s:08d}" for s in (500, 1000)]
    for c in ckpts:
        c.mkdir(parents=True)
        (c / "meta.json").write_text("{}")
    (tmp_path / "other").mkdir()
    assert _checkpoint_labels([*ckpts, tmp_path / "other"]) == ["full/step_00000500", "full/step_00001000", "other"]
    assert _checkpoint_labels([tmp_path / "full", ckpts[0]]) == ["full #0", "full/step_00000500"]
    assert _checkpoint_labels([ckpts[0], ckpts[0]]) == ["full/step_00000500", "full/step_00000500 #1"]
