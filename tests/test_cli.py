"""`feelwm train --synthetic` end to end: progress, final JSON, checkpoints, resume."""

import dataclasses
import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from feelwm_jax import config
from feelwm_jax.cli import main


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_train_synthetic_resume_and_refusals(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--synthetic", "--preset", "tiny", "--steps", "60", "--out", str(run),
            "--batch-size", "8", "--log-every", "20", "--checkpoint-every", "20", "--eval-batches", "2"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "step     20/60" in out and "steps/s" in out and "vis" in out and "fail" in out
    summary = _last_json(out)
    assert summary["steps"] == 60 and summary["variant"] == "full"
    assert summary["final_loss"] < summary["initial_loss"]
    assert {"loss_vis", "loss_prop", "loss_fail", "failure_auc"} <= set(summary)
    assert json.loads((run / "summary.json").read_text()) == summary
    final = load_file(str(run / "checkpoints" / "step_00000060" / "state.safetensors"))

    # A second run into the same folder must not overwrite it silently.
    assert main(args) == 2
    assert "pass --resume" in capsys.readouterr().err

    # The step-60 arrays cut in half (a crash or a full disk after the write): the resume warns, falls back
    # to step 40 and reproduces the uninterrupted step-60 checkpoint exactly.
    _cut_in_half(run / "checkpoints" / "step_00000060")
    with pytest.warns(UserWarning, match="step_00000060 is damaged.*falling back to step_00000040"):
        assert main(args + ["--resume"]) == 0
    out = capsys.readouterr().out
    assert "resuming from" in out and "step_00000040" in out
    again = load_file(str(run / "checkpoints" / "step_00000060" / "state.safetensors"))
    assert set(again) == set(final)
    for k in final:
        np.testing.assert_array_equal(again[k], final[k], err_msg=k)

    # Resuming with another total step count would change the schedules: refused.
    assert main(args[:4] + ["--steps", "61"] + args[6:] + ["--resume"]) == 2
    assert "60-step run" in capsys.readouterr().err

    # Resuming on another data source would mix two runs: refused, naming what differs.
    assert main(args + ["--seed", "1", "--resume"]) == 2
    assert "another data source (seed: 0 != 1)" in capsys.readouterr().err

    # A warm start: a fresh run from step 60's parameters, a new optimizer and schedule. It starts where the
    # first run ended (the same held-out loss), records where it came from, and resumes only with it.
    warm = tmp_path / "warm"
    warm_args = args[:4] + ["--steps", "20", "--out", str(warm)] + args[8:] + ["--init-from", str(run)]
    assert main(warm_args) == 0
    out = capsys.readouterr().out
    assert "warm start from" in out and "step_00000060" in out
    warm_summary = _last_json(out)
    assert warm_summary["init_from"] == {"checkpoint": str(run / "checkpoints" / "step_00000060"), "step": 60}
    assert warm_summary["initial_loss"] == pytest.approx(summary["final_loss"], rel=1e-5)
    assert main(warm_args[:-2] + ["--resume"]) == 2
    assert "resume it with the same --init-from" in capsys.readouterr().err
    assert main(warm_args + ["--resume"]) == 0
    capsys.readouterr()
    # Another model cannot take these parameters: refused, naming the field.
    assert main(warm_args[:7] + [str(tmp_path / "other")] + warm_args[8:] + ["--model", "depth=1"]) == 2
    assert "--init-from" in (err := capsys.readouterr().err) and "depth" in err

    # No intact checkpoint left: a clear error, not a safetensors traceback.
    for step in (20, 40, 60):
        _cut_in_half(run / "checkpoints" / f"step_{step:08d}")
    assert main(args + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume: none of the 3 checkpoints" in err and "SHA-256" in err


def _cut_in_half(ckpt):
    arrays = ckpt / "state.safetensors"
    arrays.write_bytes(arrays.read_bytes()[: arrays.stat().st_size // 2])


def test_a_changed_data_source_is_named():
    from feelwm_jax.train import source_change as _source_change

    ds = {"kind": "dataset", "path": "/a/ds", "frames": 100, "episodes": 4, "encoder": "patch_conv"}
    assert _source_change(ds, {**ds, "path": "/b/ds"}) == ""  # the same data, moved
    assert _source_change(ds, {**ds, "frames": 120, "encoder": "dinov2"}) == \
        "encoder: 'patch_conv' != 'dinov2'; frames: 100 != 120"
    assert _source_change(None, ds) == ""  # checkpoints from before the source was recorded


def test_config_command_counts_paper_parameters(capsys):
    assert main(["config", "--preset", "paper"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["model"]["depth"] == 6 and cfg["num_params"] > 40_000_000


def test_bench_planner_prints_the_json_fields(capsys):
    args = ["bench", "planner", "--preset", "tiny", "--candidates", "16", "--iterations", "1", "--reps", "1",
            "--scaling-candidates", "16", "--scaling-envs", "2", "--json", "--no-torch"]
    assert main(args) == 0
    result = _last_json(capsys.readouterr().out)
    for key in ("preset", "candidates", "iterations", "horizon", "envs", "compile_s", "replan_ms_median",
                "candidate_steps_per_s", "flops_per_candidate_step", "achieved_gflops", "peak_gflops", "mfu",
                "torch_eager_replan_ms", "speedup_vs_torch_eager", "torch_compile_replan_ms",
                "speedup_vs_torch_compile"):
        assert key in result, key
    assert result["fast_vs_plain_plan_max_abs_diff"] < 1e-4
    assert result["torch_eager_replan_ms"] is None and "not run" in result["torch_note"]  # --no-torch
    assert result["scaling"][0]["envs"] == 2 and result["scaling"][0]["candidate_steps_per_s"] > 0



def test_bench_train_step_times_a_recipe_with_model_overrides(capsys):
    args = ["bench", "train-step", "--presets", "tiny", "--iters", "1", "--batch-size", "4", "--variant", "noprop",
            "--model", "depth=1", "--json"]
    assert main(args) == 0
    row = _last_json(capsys.readouterr().out)["results"][0]
    assert row["variant"] == "noprop" and row["model_overrides"] == ["depth=1"] and row["batch_size"] == 4
    assert row["samples_per_s"] > 0 and 0 < row["mfu"] < 1
    from feelwm_jax.bench.model import candidate_step_flops

    one_layer = dataclasses.replace(config.tiny().model, depth=1)
    assert row["model_gflop_per_step"] == round(3 * 8 * 4 * candidate_step_flops(one_layer) / 1e9, 3)
    assert main(["bench", "train-step", "--presets", "tiny", "--model", "depht=1"]) == 2  # a typo is refused

def test_held_out_failure_auc_draws_batches_until_both_classes_are_there():
    """Failures are rare: when the first held-out batches hold no unsafe step, the AUC keeps drawing
    held-out batches (the losses still average the first ones) instead of reporting NaN."""
    from types import SimpleNamespace

    import numpy as np

    from feelwm_jax.train import evaluate_held_out

    class RareFailures:  # batch i: 8 x 4 steps, unsafe steps only from batch 6 on (scored higher)
        def batch(self, i, stream):
            assert stream == 1
            labels = np.zeros((8, 4), np.float32)
            if i >= 6:
                labels[:4] = 1.0
            return SimpleNamespace(valid=np.ones((8, 4), np.float32), labels=labels, index=i)

    def eval_step(params, batch, pos_weight):
        return {"loss": float(batch.index)}, SimpleNamespace(risk_logit=2.0 * batch.labels - 1.0)

    out = evaluate_held_out(eval_step, None, RareFailures(), 1.0, 2, physical=True)
    assert out["loss"] == 0.5  # the mean over the first two batches only
    assert out["failure_auc"] == 1.0
    assert out["failure_auc_counts"] == {"unsafe": 32, "safe": 224, "batches": 8}  # 16 unsafe per batch from 6 on
    none = evaluate_held_out(eval_step, None, RareFailures(), 1.0, 2, physical=True, max_batches=4)
    assert none["failure_auc"] is None and none["failure_auc_counts"] == {"unsafe": 0, "safe": 128, "batches": 4}


def test_train_model_overrides_reach_the_config():
    import argparse

    from feelwm_jax.cli import UserError
    from feelwm_jax.cli.train import build_config

    ns = argparse.Namespace(preset="tiny", variant="full", batch_size=None, seed=None,
                            model=["residual_tokens=false", "head_coupling=joint", "depth=3"],
                            train_config=["grad_clip_scope=module", "learning_rate=1e-3",
                                          "step_schedules_s=[[0.1, 0.1, 0.1, 0.1, 0.5, 0.5, 1.0, 1.0]]"])
    cfg = build_config(ns)
    m = cfg.model
    assert (m.residual_tokens, m.head_coupling, m.depth) == (False, "joint", 3)
    assert (cfg.train.grad_clip_scope, cfg.train.learning_rate) == ("module", 1e-3)
    assert cfg.train.step_schedules_s == (config.PLANNER_STEP_DURATIONS_S,)
    for bad in (["residual_tokens=maybe"], ["nope=1"], ["depth"], ["proprio_conv=1"], ["head_coupling=mixed"]):
        with pytest.raises(UserError, match="^--model"):
            build_config(argparse.Namespace(**{**vars(ns), "model": bad}))
    with pytest.raises(UserError, match="^--train-config"):
        build_config(argparse.Namespace(**{**vars(ns), "train_config": ["grad_clip_scope=sometimes"]}))
    with pytest.raises(UserError, match="JSON list"):
        build_config(argparse.Namespace(**{**vars(ns), "train_config": ["step_schedules_s=0.1,0.5"]}))
