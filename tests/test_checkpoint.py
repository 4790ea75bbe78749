"""Checkpoints: round trip, bit-identical resume, config mismatch, atomicity, bad files."""

import dataclasses
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from feelwm_jax import checkpoint, train


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _run(setup, state, start, stop):
    for i in range(start, stop):
        state, _ = setup.train_step(state, setup.source.batch(i), jnp.float32(2.0))
    return state


def test_round_trip(tiny_train, tmp_path):
    state = _run(tiny_train, tiny_train.fresh_state(), 0, 2)
    saved = jax.tree_util.tree_map(np.asarray, state)
    path = checkpoint.save_checkpoint(tmp_path, state, tiny_train.cfg, extra={"total_steps": 200})
    assert path.name == "step_00000002" and (path / "state.safetensors").exists()
    meta = json.loads((path / "meta.json").read_text())
    assert meta["step"] == 2 and meta["config"]["model"]["width"] == tiny_train.cfg.model.width
    assert meta["extra"] == {"total_steps": 200}
    template = jax.eval_shape(tiny_train.fresh_state)
    loaded, _ = checkpoint.load_checkpoint(path, tiny_train.cfg, template)
    _leaves_equal(saved, loaded)
    params, model_cfg = checkpoint.load_params(path, tiny_train.cfg.model)
    _leaves_equal(saved.params, params)
    assert model_cfg == tiny_train.cfg.model


def test_resume_is_bit_identical(tiny_train, tmp_path):
    straight = _run(tiny_train, tiny_train.fresh_state(), 0, 6)
    straight = jax.tree_util.tree_map(np.asarray, straight)
    half = _run(tiny_train, tiny_train.fresh_state(), 0, 3)
    path = checkpoint.save_checkpoint(tmp_path, half, tiny_train.cfg)
    del half
    resumed, _ = checkpoint.load_checkpoint(path, tiny_train.cfg, jax.eval_shape(tiny_train.fresh_state))
    resumed = _run(tiny_train, resumed, 3, 6)
    _leaves_equal(straight, resumed)


def test_mismatched_config_names_the_fields(tiny_train, tmp_path):
    path = checkpoint.save_checkpoint(tmp_path, tiny_train.fresh_state(), tiny_train.cfg)
    cfg = tiny_train.cfg
    other = dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, width=64, num_heads=4),
        train=dataclasses.replace(cfg.train, learning_rate=1e-3),
    )
    with pytest.raises(ValueError) as err:
        checkpoint.load_checkpoint(path, other, jax.eval_shape(tiny_train.fresh_state))
    msg = str(err.value)
    assert "model.width: 32 != 64" in msg and "model.num_heads: 2 != 4" in msg
    assert "train.learning_rate" in msg and "model.depth" not in msg
    with pytest.raises(ValueError, match="model.width"):
        checkpoint.load_params(path, other.model)


def test_missing_unexpected_and_misshaped_keys_are_listed(tiny_train, tmp_path):
    path = checkpoint.save_checkpoint(tmp_path, tiny_train.fresh_state(), tiny_train.cfg)
    arrays = load_file(str(path / "state.safetensors"))
    arrays.pop("params/in_proj/w")
    arrays["params/extra/w"] = np.zeros(3, np.float32)
    arrays["params/final_norm/scale"] = np.zeros(5, np.float32)
    save_file(arrays, str(path / "state.safetensors"))
    meta = json.loads((path / "meta.json").read_text())  # re-stamp the hash: the file is edited, not damaged
    meta["state_sha256"] = hashlib.sha256((path / "state.safetensors").read_bytes()).hexdigest()
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError) as err:
        checkpoint.load_checkpoint(path, tiny_train.cfg, jax.eval_shape(tiny_train.fresh_state))
    msg = str(err.value)
    assert "missing (1):\n    params/in_proj/w" in msg
    assert "unexpected (1):\n    params/extra/w" in msg
    assert "params/final_norm/scale: expected (32,) float32, got (5,) float32" in msg


def test_writes_are_atomic_and_old_checkpoints_pruned(tiny_train, tmp_path):
    state = tiny_train.fresh_state()
    (tmp_path / ".tmp-step_00000009-abc").mkdir()  # what a crash mid-write leaves behind
    (tmp_path / "step_00000007").mkdir()  # a folder without meta.json is not a checkpoint
    for step in range(5):
        state = train.TrainState(state.params, state.opt_state, jnp.int32(step))
        checkpoint.save_checkpoint(tmp_path, state, tiny_train.cfg, keep=3)
    names = [p.name for p in checkpoint.list_checkpoints(tmp_path)]
    assert names == ["step_00000002", "step_00000003", "step_00000004"]
    assert checkpoint.latest_checkpoint(tmp_path).name == "step_00000004"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-step_00000004")]


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        checkpoint.read_meta(tmp_path / "nope")


def test_no_pickle_in_checkpoint_files(tiny_train, tmp_path):
    path = checkpoint.save_checkpoint(tmp_path, tiny_train.fresh_state(), tiny_train.cfg)
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "state.safetensors"]


def test_a_run_folder_trained_with_another_configuration_is_refused(tiny_train, tmp_path):
    from feelwm_jax.eval import pipeline

    run = tmp_path / "full"
    want = pipeline.run_config(None, "tiny", "full", 8, None)
    pipeline.check_run_config(run, want)  # nothing there yet
    checkpoint.save_checkpoint(run / "checkpoints", tiny_train.fresh_state(), tiny_train.cfg)
    pipeline.check_run_config(run, want)  # what feelwm train would build: reusable
    with pytest.raises(RuntimeError, match="batch_size: 8 != 16"):
        pipeline.check_run_config(run, pipeline.run_config(None, "tiny", "full", 16, None))


def test_a_damaged_checkpoint_is_found_and_skipped(tiny_train, tmp_path):
    state = tiny_train.fresh_state()
    for step in (1, 2, 3):
        checkpoint.save_checkpoint(tmp_path, train.TrainState(state.params, state.opt_state, jnp.int32(step)),
                                   tiny_train.cfg)
    template = jax.eval_shape(tiny_train.fresh_state)
    newest = tmp_path / "step_00000003" / "state.safetensors"
    intact = newest.read_bytes()
    # One flipped byte deep inside the arrays: safetensors would load it silently; the hash does not.
    flipped = bytearray(intact)
    flipped[-5] ^= 0xFF
    newest.write_bytes(bytes(flipped))
    with pytest.raises(checkpoint.DamagedCheckpointError, match="does not match the SHA-256"):
        checkpoint.load_checkpoint(newest.parent, tiny_train.cfg, template)
    with pytest.raises(checkpoint.DamagedCheckpointError):
        checkpoint.load_params(newest.parent)
    newest.write_bytes(intact[: len(intact) // 2])
    with pytest.warns(UserWarning, match="step_00000003 is damaged.*falling back to step_00000002"):
        assert checkpoint.latest_intact_checkpoint(tmp_path).name == "step_00000002"
    assert checkpoint.latest_checkpoint(tmp_path).name == "step_00000003"  # still there, still counted
    (tmp_path / "step_00000002" / "state.safetensors").unlink()
    with pytest.warns(UserWarning) as warned:  # one warning per skipped checkpoint, newest first
        assert checkpoint.latest_intact_checkpoint(tmp_path).name == "step_00000001"
    messages = [str(w.message) for w in warned]
    assert len(messages) == 2 and "step_00000003 is damaged" in messages[0]
    assert "step_00000002 is damaged: state.safetensors is missing" in messages[1]

    # Checkpoints from before the hash was recorded are checked by reading them.
    meta = json.loads((newest.parent / "meta.json").read_text())
    del meta["state_sha256"]
    (newest.parent / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(checkpoint.DamagedCheckpointError, match="cannot be read"):
        checkpoint.verify_checkpoint(newest.parent)
    (tmp_path / "step_00000001" / "state.safetensors").write_bytes(b"")
    with pytest.raises(checkpoint.DamagedCheckpointError, match="none of the 3 checkpoints"):
        checkpoint.latest_intact_checkpoint(tmp_path)
    assert checkpoint.latest_intact_checkpoint(tmp_path / "empty") is None
