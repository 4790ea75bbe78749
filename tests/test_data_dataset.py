"""Dataset build and the training sampler, on episodes written here through the real MCAP writer."""

import dataclasses
import json

import numpy as np
import pytest

from feelwm_jax.config import get_preset
from feelwm_jax.data.dataset import DatasetError, build_dataset, load_manifest, open_arrays
from feelwm_jax.data.mcap_io import write_episode
from feelwm_jax.data.sampler import DTS, DatasetSource
from feelwm_jax.geometry import integrate_pose_changes, pose_change
from recorded import CH, make_record, true_pose

TINY = dataclasses.replace(get_preset("tiny").model, proprio_channels=21)  # the robot's 21 channels


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("episodes")
    for i in range(5):
        write_episode(root / f"episode_{i:05d}.mcap", make_record(12.0, seed=i, failure_at=11.5 if i % 2 else None))
    write_episode(root / "episode_short.mcap", make_record(0.3, seed=9))  # shorter than the context
    (root / "episode_corrupt.mcap").write_bytes((root / "episode_00000.mcap").read_bytes()[:5000])
    out = tmp_path_factory.mktemp("ds") / "ds"
    grid, dim = 2, 16  # the tiny preset's 4 tokens x 16
    manifest = build_dataset(root, out, "patch_dct", encoder_options={"grid": grid, "dim": dim},
                             val_fraction=0.25, log=lambda m: None)
    return out, manifest


def test_build_writes_arrays_manifest_and_lists_skipped(dataset):
    out, manifest = dataset
    assert manifest == load_manifest(out)
    assert len(manifest["episodes"]) == 5
    skipped = {s["file"]: s["reason"] for s in manifest["skipped"]}
    assert set(skipped) == {"episode_short.mcap", "episode_corrupt.mcap"}
    assert "fewer than" in skipped["episode_short.mcap"] and "episode_corrupt.mcap" in skipped["episode_corrupt.mcap"]
    arrays = open_arrays(out)
    assert isinstance(arrays["tokens"], np.memmap)
    assert arrays["tokens"].shape == (5 * 120, 4, 16) and arrays["proprio"].shape == (600, 50, 21)
    assert {e["split"] for e in manifest["episodes"]} == {"train", "val"}
    assert manifest["encoder"]["tokens_per_frame"] == 4 and manifest["encoder"]["token_dim"] == 16
    # the first 4 frames (0.4 s) of each episode have no full 0.5 s causal window
    wv = np.asarray(arrays["window_valid"]).reshape(5, 120)
    assert not wv[:, :4].any() and wv[:, 5:].all()
    # the causal window ending at frame 10 (t = 1.1 s) is the samples at t = 0.61 .. 1.10 s
    acc_z = np.asarray(arrays["proprio"][10, :, CH["acc_z"]])
    t = np.arange(61, 111) * 0.01
    np.testing.assert_allclose(acc_z, 9.81 + 0.3 * np.sin(2 * np.pi * 5 * t), atol=1e-5)
    import hashlib

    h = hashlib.sha256((out / "labels.npy").read_bytes()).hexdigest()
    assert h == manifest["arrays"]["labels"]["sha256"]


def test_targets_are_zscored_with_training_statistics(tmp_path):
    """The stored targets are (raw - mean) / std, with mean and std from the training split only: episodes
    whose acc_z sinusoids differ in amplitude give each a known roughness (amplitude / sqrt 2)."""
    amplitudes = (0.1, 0.2, 0.4, 0.8, 1.6)
    root = tmp_path / "episodes"
    root.mkdir()
    for i, a in enumerate(amplitudes):
        rec = make_record(3.0, seed=i)
        t = rec.sample_times
        rec.samples[:, CH["acc_z"]] = 9.81 + a * np.sin(2 * np.pi * 5 * t)
        write_episode(root / f"episode_{i:05d}.mcap", rec)
    manifest = build_dataset(root, tmp_path / "ds", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                             val_fraction=0.4, log=lambda m: None)
    arrays = open_arrays(tmp_path / "ds")
    split = {e["name"]: e["split"] for e in manifest["episodes"]}
    assert set(split.values()) == {"train", "val"}
    raw = {name: amplitudes[int(name[-5:])] / np.sqrt(2) for name in split}
    valid = np.asarray(arrays["targets_valid"]).reshape(-1) > 0
    stored = np.asarray(arrays["targets"])[:, 0]
    per_frame_raw = np.concatenate([np.full(e["frames"], raw[e["name"]]) for e in manifest["episodes"]])
    train = np.concatenate([np.full(e["frames"], e["split"] == "train") for e in manifest["episodes"]])
    mean, std = manifest["target_stats"]["mean"][0], manifest["target_stats"]["std"][0]
    # The statistics are the training frames' own, not all frames'.
    assert mean == pytest.approx(per_frame_raw[valid & train].mean(), rel=2e-3)
    assert std == pytest.approx(per_frame_raw[valid & train].std(), rel=2e-2)
    assert abs(per_frame_raw[valid].mean() - mean) > 0.05  # the held-out episodes would have moved it
    # Every stored value, training and held out alike, is standardized with those statistics.
    np.testing.assert_allclose(stored[valid], (per_frame_raw[valid] - mean) / std, atol=2e-2)


def test_labels_mark_the_second_before_a_failure(dataset):
    out, manifest = dataset
    arrays = open_arrays(out)
    ep = manifest["episodes"][1]  # failure at 11.5 s
    labels = np.asarray(arrays["labels"][ep["start"]:ep["start"] + ep["frames"]])
    times = np.asarray(arrays["frame_times"][ep["start"]:ep["start"] + ep["frames"]])
    np.testing.assert_array_equal(labels > 0, (times <= 11.5 + 1e-9) & (times >= 10.5 - 1e-9))
    assert ep["positives"] == int(labels.sum()) and manifest["positive_fraction_train"] > 0


@pytest.fixture(scope="module")
def source(dataset):
    return DatasetSource(dataset[0], TINY, batch_size=32, seed=3)


def test_sampler_shapes_dt_and_spacing(source):
    b = source.batch(0)
    t, h = TINY.context_frames, TINY.horizon
    assert b.tokens.shape == (32, t + h, 4, 16) and b.actions.shape == (32, t + h - 1, 4)
    dts = b.actions[:, 0, 3]
    assert {round(float(d), 3) for d in dts} <= set(DTS)
    assert np.all(b.actions[..., 3] == dts[:, None])  # one dt per sample
    many = np.concatenate([source.batch(i).actions[:, 0, 3] for i in range(8)])
    assert {round(float(d), 3) for d in many} == set(DTS)  # every dt is drawn


def test_actions_integrate_back_to_the_recorded_poses(source):
    b = source.batch(1)
    rng = np.random.default_rng([source.seed, 0, 1])
    k, present, end = source.sample_indices(rng)
    times = np.asarray(source.arrays["frame_times"])
    t = TINY.context_frames
    for i in range(8):
        stride = source.strides[k[i], 0]
        idx = present[i] + source.offsets[k[i]]
        np.testing.assert_array_equal(idx, present[i] + (np.arange(t + TINY.horizon) - (t - 1)) * stride)
        n = int(np.sum(idx < end[i]))
        truth = true_pose(times[idx[:n]])
        poses = integrate_pose_changes(truth[0], b.actions[i, : n - 1].astype(np.float64))
        np.testing.assert_allclose(poses[:, :2], truth[:, :2], atol=1e-4)
        np.testing.assert_allclose(poses[:, 2], truth[:, 2], atol=1e-4)
        assert b.actions[i, 0, 3] == pytest.approx(stride * 0.1)
        # the increments scale with dt: 0.6 m/s for dt seconds (an arc's chord, slightly shorter)
        chord = np.hypot(b.actions[i, 0, 0], b.actions[i, 0, 1])
        assert chord == pytest.approx(0.6 * stride * 0.1, rel=0.01)


PLANNER_SCHEDULE = (0.1, 0.1, 0.1, 0.1, 0.5, 0.5, 1.0, 1.0)


def test_a_step_schedule_is_drawn_like_a_dt_with_its_own_durations(dataset):
    src = DatasetSource(dataset[0], TINY, batch_size=64, seed=4, dts=(0.2,), schedules=(PLANNER_SCHEDULE,))
    t = TINY.context_frames
    sched = (0.1,) * (t - 1) + PLANNER_SCHEDULE
    b = src.batch(0)
    k, present, end = src.sample_indices(np.random.default_rng([src.seed, 0, 0]))
    assert set(k) == {0, 1}
    times = np.asarray(src.arrays["frame_times"])
    for i in np.flatnonzero(k == 1)[:6]:
        np.testing.assert_allclose(b.actions[i, :, 3], sched, atol=1e-6)
        idx = present[i] + np.concatenate([[0], np.cumsum(np.round(np.asarray(sched) * 10).astype(int))]) - (t - 1)
        n = int(np.sum(idx < end[i]))
        assert n > t
        truth = true_pose(times[idx[:n]])
        poses = integrate_pose_changes(truth[0], b.actions[i, : n - 1].astype(np.float64))
        np.testing.assert_allclose(poses[:, :2], truth[:, :2], atol=1e-4)
    with pytest.raises(ValueError, match="H = 8"):
        DatasetSource(dataset[0], TINY, batch_size=4, schedules=((0.1, 0.5),))


def test_steps_past_the_episode_end_are_masked_not_padded(source):
    t = TINY.context_frames
    masked = 0
    for step in range(10):
        b = source.batch(step)
        k, present, end = source.sample_indices(np.random.default_rng([source.seed, 0, step]))
        for i in range(b.valid.shape[0]):
            idx = present[i] + source.offsets[k[i]]
            exists = idx < end[i]
            gone = ~exists[t:]
            assert np.all(b.valid[i][gone] == 0) and np.all(b.labels[i][gone] == 0)
            assert np.all(b.tokens[i, t:][gone] == 0) and np.all(b.proprio[i, t:][gone] == 0)
            assert np.all(np.abs(b.tokens[i][exists]).sum(axis=(-1, -2)) > 0)  # real frames are real
            assert np.all(b.actions[i, :, :3][~exists[1:]] == 0)
            masked += int(gone.any())
    assert masked > 0


def test_sampler_is_deterministic_and_streams_differ(source):
    a, b, c = source.batch(5), source.batch(5), source.batch(5, stream=1)
    np.testing.assert_array_equal(a.tokens, b.tokens)
    assert not np.array_equal(a.actions, c.actions)
    it = source.iterate(5)
    np.testing.assert_array_equal(next(it).actions, a.actions)


def test_model_that_expects_another_encoder_is_refused(dataset):
    cpu = get_preset("cpu").model
    with pytest.raises(DatasetError, match="patch_dct.*4 tokens x 16.*16 x 64"):
        DatasetSource(dataset[0], cpu, batch_size=4)


def test_pose_change_inverts_integration():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(size=(10, 3)) * [0.3, 0.3, 0.2], axis=0)
    ch = pose_change(poses[:-1], poses[1:])
    back = integrate_pose_changes(poses[0], ch)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)


def test_incomplete_dataset_is_refused(tmp_path):
    (tmp_path / "ds.partial").mkdir()
    with pytest.raises(DatasetError, match="did not finish"):
        load_manifest(tmp_path / "ds")


def test_train_cli_runs_on_the_dataset(dataset, tmp_path, capsys):
    from feelwm_jax.cli import main

    rc = main(["train", "--dataset", str(dataset[0]), "--preset", "tiny", "--steps", "3", "--batch-size", "8",
               "--out", str(tmp_path / "run"), "--eval-batches", "1", "--log-every", "1"])
    assert rc == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 3 and np.isfinite(summary["final_loss"])


def test_failed_build_leaves_nothing_behind(dataset, tmp_path):
    episodes = dataset[1]["source"]
    with pytest.raises(ValueError, match="unknown encoder"):
        build_dataset(episodes, tmp_path / "ds", "no_such_encoder", log=lambda m: None)
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ds.partial").exists()


def test_hazard_signal_labels_real_logs_without_failure_events(dataset, tmp_path):
    episodes = dataset[1]["source"]
    low = build_dataset(episodes, tmp_path / "low", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                        hazard=("roughness", 0.1), log=lambda m: None)  # the logs' roughness is 0.212
    build_dataset(episodes, tmp_path / "high", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                  hazard=("roughness", 0.5), log=lambda m: None)
    lab_low = np.asarray(open_arrays(tmp_path / "low")["labels"])
    lab_high = np.asarray(open_arrays(tmp_path / "high")["labels"])
    lab_none = np.asarray(open_arrays(dataset[0])["labels"])
    np.testing.assert_array_equal(lab_high, lab_none)  # nothing above 0.5: only the recorded failures
    assert lab_low.mean() > 0.9 and np.all(lab_low >= lab_none)
    assert low["label_sources"] == ["failure events", "roughness > 0.1"]
    with pytest.raises(DatasetError, match="not one of"):
        build_dataset(episodes, tmp_path / "bad", "patch_dct", hazard=("speed", 1.0), log=lambda m: None)
