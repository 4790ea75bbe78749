"""``feelwm eval physical`` (the paper's Fig. 3): the scores on rows with known answers, the refusals, and the
experiment script end to end on a small dataset written here through the real MCAP writer."""

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from feelwm_jax import config, model
from feelwm_jax.eval.models import LoadedModel
from feelwm_jax.eval.physical import (
    MIN_SAMPLES,
    compare_seeds,
    evaluate_physical,
    physical_scores,
    summarize_groups,
    table_markdown,
)
from recorded import write_small_dataset

NAMES = ["roughness", "slip"]


def _rows(pred_of, n=200, h=4, dt=0.5, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n, h, 2))
    label = (target[..., 0] > 1.0).astype(np.float32)
    steps = np.full((n, h), dt)
    return {"pred": pred_of(target), "target": target, "logit": target[..., 0], "label": label,
            "valid": np.ones((n, h), bool), "lead_s": np.round(np.cumsum(steps, -1), 3), "dt": steps[:, 0]}


def test_scores_have_known_answers():
    perfect = physical_scores(_rows(lambda t: t), NAMES, 1.0)
    assert list(perfect["by_lead"]) == ["0.5", "1", "1.5", "2"]
    for s in perfect["by_lead"].values():
        assert s["r2_mean"] == pytest.approx(1.0) and s["auc"] == pytest.approx(1.0) and s["samples"] == 200
    assert perfect["within"]["samples"] == 400 and perfect["beyond"]["samples"] == 400
    mean = physical_scores(_rows(lambda t: np.broadcast_to(t.mean(0, keepdims=True), t.shape)), NAMES, 1.0)
    assert all(abs(s["r2_mean"]) < 1e-9 for s in mean["by_lead"].values())  # predicting the mean scores 0
    noisy = physical_scores(_rows(lambda t: t + np.random.default_rng(1).normal(size=t.shape)), NAMES, 1.0)
    assert all(-0.3 < s["r2"]["slip"] < 0.3 for s in noisy["by_lead"].values())  # 1 - var(noise)/var(t) = 0
    assert len(noisy["per_dt"]["0.5"]) == 4 and noisy["per_dt"]["0.5"][0]["samples"] == 200
    few = _rows(lambda t: t, n=MIN_SAMPLES - 1)
    assert physical_scores(few, NAMES, 1.0)["by_lead"]["0.5"]["r2_mean"] is None
    rows = _rows(lambda t: t)
    rows["valid"][:, 2:] = False  # steps past the episode's end are not scored
    assert physical_scores(rows, NAMES, 1.0)["beyond"]["samples"] == 0
    with pytest.raises(ValueError, match="channel names"):
        physical_scores(rows, ["one"], 1.0)


def test_groups_average_over_seeds():
    a = physical_scores(_rows(lambda t: t), NAMES, 1.0)
    b = physical_scores(_rows(lambda t: np.broadcast_to(t.mean(0, keepdims=True), t.shape)), NAMES, 1.0)
    g = summarize_groups({"a": a, "b": b}, {"full": ["a", "b"]})["full"]
    assert g["within"]["r2_mean"]["mean"] == pytest.approx(0.5, abs=0.01) and g["within"]["r2_mean"]["n"] == 2
    assert g["by_lead"]["1"]["r2"]["slip"]["std"] == pytest.approx(0.5)


def _tagged(scores, variant, seed):
    return {**scores, "variant": variant, "train_seed": seed}


def _scored(pred_of):
    rows = _rows(pred_of)
    rows["logit"] = rows["pred"][..., 0]  # the risk follows the predicted roughness: noise lowers the AUC too
    return physical_scores(rows, NAMES, 1.0)


def test_seed_comparison_pairs_by_seed_and_names_the_leads_where_the_claim_fails():
    perfect = _scored(lambda t: t)
    noisy = _scored(lambda t: t + np.random.default_rng(1).normal(size=t.shape))
    # seed 0: full perfect, noprop noisy (full above everywhere); seed 1: full worse than noprop at the last lead
    worse_late = _scored(lambda t: np.concatenate(
        [t[:, :3], t[:, 3:] + 3 * np.random.default_rng(2).normal(size=t[:, 3:].shape)], 1))
    results = {"f0": _tagged(perfect, "full", 0), "n0": _tagged(noisy, "noprop", 0),
               "f1": _tagged(worse_late, "full", 1), "n1": _tagged(noisy, "noprop", 1),
               "f2": _tagged(perfect, "full", 2)}  # seed 2 has no w/o-proprio partner: not paired
    cmp = compare_seeds(results)
    assert cmp["seeds"] == [0, 1] and not cmp["holds"]
    p0, p1 = cmp["pairs"]
    assert p0["better"] == "f0" and p0["than"] == "n0" and p0["above"] == {"r2_mean": 4, "auc": 4}
    assert p0["within"]["r2_mean"] == pytest.approx(1.0 - noisy["within"]["r2_mean"])
    assert p1["not_above"] == {"r2_mean": ["2"], "auc": ["2"]} and p1["above"]["r2_mean"] == 3
    assert compare_seeds({"f0": results["f0"], "n0": results["n0"]})["holds"]
    assert compare_seeds({"f0": results["f0"], "f2": results["f2"]}) is None
    twice = compare_seeds({**results, "f0b": _tagged(noisy, "full", 0)})  # seed 0 twice: which full is its pair?
    assert twice["seeds"] == [1] and twice["ambiguous_seeds"] == [0]
    md = table_markdown({"checkpoints": results, "groups": summarize_groups(results, {"full": ["f0", "f1"]}),
                         "seed_comparison": cmp})
    assert "| 1 |" in md and "does not hold" in md and "3/4" in md


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "ds"
    write_small_dataset(tmp_path_factory.mktemp("episodes"), out)
    return out


def _loaded(variant, dataset, context_frames=None):
    cfg = config.get_preset("tiny").model.with_variant(variant)
    if context_frames:
        cfg = dataclasses.replace(cfg, context_frames=context_frames)
    return LoadedModel(model.init_params(jax.random.key(0), cfg), cfg, None, None, Path("ckpt"), Path(dataset), {})


def test_visual_only_other_dataset_or_context_are_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match="visual-only"):
        evaluate_physical({"v": _loaded("visual", dataset)}, tmp_path)
    with pytest.raises(ValueError, match="trained on"):
        evaluate_physical({"a": _loaded("full", dataset), "b": _loaded("full", tmp_path)}, tmp_path)
    with pytest.raises(ValueError, match="context frames"):
        evaluate_physical({"a": _loaded("full", dataset), "b": _loaded("noprop", dataset, 2)}, tmp_path)
    with pytest.raises(ValueError, match="no checkpoint"):
        evaluate_physical({}, tmp_path)


def test_experiment_trains_two_variants_on_two_seeds_and_writes_the_figure(dataset, tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    try:
        import physical_future
    finally:
        sys.path.pop(0)
    out = tmp_path / "report"
    rc = physical_future.main(["--dataset", str(dataset), "--runs", str(tmp_path / "runs"), "--out", str(out),
                               "--preset", "tiny", "--steps", "2", "--batch-size", "8", "--seeds", "0", "1",
                               "--batches", "2", "--horizon-steps", "12", "--model", "depth=1",
                               "--train-processes", "1"])
    assert rc == 0
    result = json.loads((out / "physical.json").read_text())
    assert set(result["groups"]) == {"noprop", "full"}
    assert result["groups"]["full"]["within"]["r2_mean"]["n"] == 2
    assert len(result["checkpoints"]) == 4
    first = next(iter(result["checkpoints"].values()))
    assert first["horizon_steps"] == 12 and first["trained_horizon_steps"] == 8 and first["train_seed"] in (0, 1)
    assert (out / "physical_future.png").stat().st_size > 10_000
    assert "| full | 2 |" in (out / "physical.md").read_text()
    assert result["seed_comparison"]["seeds"] == [0, 1] and len(result["seed_comparison"]["pairs"]) == 2
    assert (tmp_path / "runs" / "seed1" / "noprop" / "summary.json").exists()
