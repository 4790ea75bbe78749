"""`feelwm train --synthetic` end to end: progress, final JSON, checkpoints, resume."""

import json
import shutil

import numpy as np
from safetensors.numpy import load_file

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

    # Crash after step 40: the resumed run reproduces the uninterrupted step-60 checkpoint exactly.
    shutil.rmtree(run / "checkpoints" / "step_00000060")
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
