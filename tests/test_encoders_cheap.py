"""The cheap frozen patch encoders, the goal-ranking measurement, the synthetic frames and the registry.

The ranking test is the property the CPU default was chosen by: on RGB-D frames along a route, goal
similarity ranks frames taken near the goal pose above frames taken far from it. The frames here are
procedural (``synthetic_frames``); ``test_encoders_rendered`` checks it on simulator frames.
"""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import config, encoders
from feelwm_jax.bench import ranking, synthetic_frames
from feelwm_jax.bench.encoders import synthetic_routes
from feelwm_jax.cli import main
from feelwm_jax.encoders import patch, preprocess

EVAL_SEEDS, FIT_SEEDS = (0, 1), (100,)


@pytest.fixture(scope="module")
def routes():
    """(eval routes [(rgbd [T, 64, 64, 4], poses [T, 3])], fit frames [T', 64, 64, 4])."""
    return synthetic_routes(EVAL_SEEDS), np.concatenate([x for x, _ in synthetic_routes(FIT_SEEDS)])


@pytest.fixture(scope="module")
def fitted_encoder(routes, tmp_path_factory):
    """patch_pca_white fitted on the fit route and saved, as the dataset builder would keep it."""
    path = tmp_path_factory.mktemp("pca") / "encoder.safetensors"
    cfg = patch.PatchConfig(kind="pca_white", **encoders.options_for(config.cpu().model))
    patch.save(path, patch.fit_pca(routes[1], cfg), cfg)
    return encoders.load("patch_pca_white", path), path


def test_training_free_encoder_ranks_near_frames_above_far_ones(routes):
    eval_routes, _ = routes
    # patch_dct: the training-free encoder (the CPU default, patch_conv, is trained on the simulator's views).
    enc = encoders.load("patch_dct", **encoders.options_for(config.cpu().model))
    encoders.check_matches(enc.spec, config.cpu().model)  # 16 tokens x 64, the cpu preset
    result = ranking.evaluate(enc.encode, enc.params, eval_routes)
    assert result["goals"] >= 30
    # patch_dct measured 0.905 over 12 routes (benchmarks/README.md); input-blind tokens score 0.5, the
    # frame's mean colour and depth alone (no layout) 0.65.
    assert result["pair_accuracy"] > 0.85, result
    assert result["retrieval_accuracy"] > 0.85, result
    blind = ranking.evaluate(lambda p, x: jnp.ones((x.shape[0], 16, 64)), {}, eval_routes)
    assert blind["pair_accuracy"] == 0.5 and blind["retrieval_accuracy"] == 0.0
    mean_cfg = patch.PatchConfig(kind="pool", grid=1, dim=4)
    mean_only = ranking.evaluate(lambda p, x: patch.encode(p, x, mean_cfg), patch.init_params(mean_cfg), eval_routes)
    assert mean_only["pair_accuracy"] < result["pair_accuracy"] - 0.15


def test_ranking_accuracy_known_answers():
    poses = np.stack([np.arange(20) * 0.5, np.zeros(20), np.zeros(20)], axis=1)  # a straight line, 0.5 m apart
    # tokens whose direction rotates with the distance along the route: similarity falls with distance.
    angle = poses[:, 0][:, None, None] * 0.2
    good = np.concatenate([np.cos(angle), np.sin(angle)], axis=-1).repeat(3, axis=1)
    assert ranking.ranking_accuracy(good, poses, [10])["pair_accuracy"] == 1.0
    # Far frames made identical to the goal: every pair lost.
    bad = good.copy()
    bad[np.abs(poses[:, 0] - poses[10, 0]) > 4.0] = good[10]
    out = ranking.ranking_accuracy(bad, poses, [10])
    assert out["pair_accuracy"] == 0.0 and out["retrieval_accuracy"] == 0.0
    # near = closer than 1 m (the two neighbours), far = beyond 4 m (x = 0, 0.5 and 9.5).
    assert out["pairs"] == 2 * 3
    with pytest.raises(ValueError, match="no goal had both"):
        ranking.ranking_accuracy(good, poses, [10], far_m=100.0)


def test_patch_encoders_known_answers_layout_and_sizes():
    cfg = patch.PatchConfig(kind="dct", grid=4, dim=64)
    grey = jnp.concatenate([jnp.full((1, 64, 64, 3), 0.5), jnp.full((1, 64, 64, 1), 5.0)], axis=-1)
    for kind in ("dct", "pool", "randproj"):
        c = patch.PatchConfig(kind=kind, grid=4, dim=64)
        np.testing.assert_allclose(patch.encode(patch.init_params(c), grey, c), 0.0, atol=1e-6)  # mid-grey, 5 m
    # One bright patch at row 0, column 3: only token 3 changes; DCT's DC term = 16 px * (1 - 0.5).
    frame = grey.at[0, :16, 48:, 0].set(1.0)
    tokens = patch.encode(patch.init_params(cfg), frame, cfg)
    changed = np.flatnonzero(np.abs(np.asarray(tokens[0])).max(-1) > 1e-6)
    assert changed.tolist() == [3]
    assert float(tokens[0, 3, 0]) == pytest.approx(16 * 0.5, rel=1e-5)
    pool = patch.PatchConfig(kind="pool", grid=4, dim=64)
    pooled = patch.encode(patch.init_params(pool), frame, pool)
    assert float(pooled[0, 3, 0]) == pytest.approx(0.5, rel=1e-5)  # cell mean 1.0, centred
    # Depth clipped at depth_max: 30 m reads as 10 m.
    far = grey.at[..., 3].set(30.0)
    np.testing.assert_allclose(patch.encode(patch.init_params(cfg), far, cfg),
                               patch.encode(patch.init_params(cfg), grey.at[..., 3].set(10.0), cfg), atol=1e-6)
    # The tiny preset's 2 x 2 x 16 and the cpu preset's 4 x 4 x 64 through the registry.
    for preset in (config.tiny(), config.cpu()):
        enc = encoders.load("patch_dct", **encoders.options_for(preset.model))
        encoders.check_matches(enc.spec, preset.model)
        assert jax.jit(enc.encode)(enc.params, grey).shape == (1, preset.model.num_tokens, preset.model.token_dim)
    with pytest.raises(ValueError, match="dim = 4 s"):
        patch.PatchConfig(kind="pool", dim=32)
    with pytest.raises(ValueError, match="unknown encoder"):
        encoders.load("patch_sift")


def test_pca_fit_is_deterministic_and_round_trips(routes, fitted_encoder, tmp_path):
    _, fit_frames = routes
    enc, path = fitted_encoder
    cfg = patch.PatchConfig(kind="pca_white", grid=4, dim=64)
    again = patch.fit_pca(fit_frames, cfg)
    np.testing.assert_array_equal(np.asarray(again["proj"]), np.asarray(enc.params["proj"]))
    tokens = patch.encode(again, fit_frames[:50], cfg)
    # Whitened: unit variance per component on the frames it was fitted on (fit frames here).
    var = np.var(np.asarray(patch.encode(again, fit_frames, cfg)).reshape(-1, 64), axis=0)
    np.testing.assert_allclose(var, 1.0, rtol=5e-3)  # eigenvalue / (eigenvalue + 1e-6 top)
    np.testing.assert_allclose(enc.encode(enc.params, fit_frames[:50]), tokens, atol=1e-5)
    with pytest.raises(FileNotFoundError, match="--fit"):
        encoders.load("patch_pca_white")
    with pytest.raises(ValueError, match="not patch_pca"):
        encoders.load("patch_pca", path)
    with pytest.raises(ValueError, match="fitted for another size"):
        encoders.load("patch_pca_white", path, grid=2)
    with pytest.raises(ValueError, match="takes no weights"):
        encoders.load("patch_dct", path)


def test_synthetic_frames_are_deterministic_and_shaped():
    cfg = synthetic_frames.SceneConfig(size=32, route_length=3.0)
    a, b = synthetic_frames.synthetic_route(7, cfg), synthetic_frames.synthetic_route(7, cfg)
    rgb, depth, poses = a
    assert rgb.shape == (13, 32, 32, 3) and rgb.dtype == np.uint8
    assert depth.shape == (13, 32, 32) and depth.dtype == np.float32 and poses.shape == (13, 3)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.all(depth > 0) and np.all(depth <= cfg.far) and np.any(depth == cfg.far)  # ground and sky
    steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(steps, cfg.spacing, rtol=1e-6)
    assert not np.array_equal(synthetic_frames.synthetic_route(8, cfg)[0], rgb)


def test_cli_encode_patch_encoders(routes, tmp_path, capsys):
    eval_routes, _ = routes
    frames = eval_routes[0][0][:3]
    rgb = np.round(frames[..., :3] * 255).astype(np.uint8)
    depth = frames[..., 3]
    paths, depths = [], []
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), rgb[i][..., ::-1])
        np.save(tmp_path / f"f{i}_depth.npy", depth[i])
        paths.append(str(tmp_path / f"f{i}.png"))
        depths.append(str(tmp_path / f"f{i}_depth.npy"))
    np.save(tmp_path / "rgbd.npy", np.concatenate([rgb[0] / 255.0, depth[0][..., None]], -1).astype(np.float32))
    out = tmp_path / "tokens.npy"
    weights = tmp_path / "pca.safetensors"
    # Fit patch_pca_white on these frames, save it, encode them (reversed order kept).
    args = ["encode", "--encoder", "patch_pca_white", "--weights", str(weights), "--out", str(out)]
    assert main(args + ["--fit", "--images", *paths[::-1], "--depth", *depths[::-1]]) == 0
    spec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert spec["tokens_per_frame"] == 16 and spec["token_dim"] == 64 and spec["channels"] == "rgbd"
    enc = encoders.load("patch_pca_white", weights)
    expected = enc.encode(enc.params, preprocess.rgbd_frames(rgb[::-1], depth[::-1], 64))
    np.testing.assert_allclose(np.load(out), expected, rtol=1e-4, atol=1e-3)  # 3 frames: rank-deficient fit
    # Training-free, tiny size, an RGB-D .npy image: the same tokens as the PNG + depth pair.
    assert main(["encode", "--encoder", "patch_dct", "--grid", "2", "--dim", "16", "--out", str(out),
                 "--images", str(tmp_path / "rgbd.npy"), paths[0], "--depth", depths[0], depths[0]]) == 0
    tokens = np.load(out)
    assert tokens.shape == (2, 4, 16)
    np.testing.assert_allclose(tokens[0], tokens[1], atol=1e-5)
    capsys.readouterr()
    assert main(["encode", "--encoder", "patch_dct", "--images", paths[0], "--out", str(out)]) == 2
    assert "--depth" in capsys.readouterr().err
    assert main(["encode", "--encoder", "patch_pca", "--images", paths[0], "--out", str(out)]) == 2
    assert "needs its file" in capsys.readouterr().err
