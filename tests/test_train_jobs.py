"""Variants trained side by side as single-threaded ``feelwm train`` processes (``eval.train_jobs``) give the runs
the in-process path gives, relay their output with the variant's name, and a failed child is reported by name
with the end of its output, after the others finish."""

import json

import pytest

from feelwm_jax.eval import train_jobs
from feelwm_jax.eval.pipeline import train_variants
from recorded import write_small_dataset

STEPS = 3


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("jobs")
    write_small_dataset(tmp / "episodes", tmp / "ds", episodes=4, seconds=6.0)
    return tmp / "ds"


def _summary(run):
    return json.loads((run / "summary.json").read_text())


def test_side_by_side_runs_match_the_in_process_run_and_a_failed_child_is_named(dataset, tmp_path):
    inproc = train_variants(dataset, tmp_path / "a", "tiny", STEPS, 8, 0, variants=("visual",), log=lambda m: None)
    runs = tmp_path / "b"
    runs.mkdir()
    (runs / "full").write_text("a file where the run folder goes")  # the third child fails
    lines = []
    with pytest.raises(RuntimeError, match=r"training failed for full \(exit \d+\)") as err:
        train_variants(dataset, runs, "tiny", STEPS, 8, 0, log=lines.append, processes=2)
    assert "Error" in str(err.value)  # the child's own message comes with it
    a, b = _summary(inproc["visual"]), _summary(runs / "visual")
    assert b["steps"] == STEPS and b["batch_size"] == 8
    # one thread instead of two changes only the reduction order
    assert b["final_loss"] == pytest.approx(a["final_loss"], rel=1e-4)
    assert _summary(runs / "noprop")["variant"] == "noprop"  # the others finished
    assert any(m.startswith("[visual] step") for m in lines) and any(m.startswith("[noprop] {") for m in lines)
    assert any("side by side" in m for m in lines) and any(m.startswith("[train] noprop done") for m in lines)
    # a rerun reuses the finished runs, starting nothing
    again = []
    train_variants(dataset, runs, "tiny", STEPS, 8, 0, variants=("visual", "noprop"), log=again.append, processes=2)
    assert sum("reusing" in m for m in again) == 2 and not any("started" in m for m in again)
    with pytest.raises(ValueError, match="processes"):
        train_jobs.run_side_by_side([], 0)
