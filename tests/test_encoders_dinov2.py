"""DINOv2 in JAX against the PyTorch references: Hugging Face Dinov2Model / Dinov2WithRegistersModel at
random init (every parameter randomised, so each one matters), their safetensors loaded here, patch
tokens matched to 1e-4 at the trained grid and at sizes that need position interpolation; the
original DINOv2 key naming through the documented .pth -> .npz one-liner; loading errors; the CLI."""

import dataclasses
import json
import subprocess
import sys
import types

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.numpy import load_file, save_file
from safetensors.torch import save_file as save_torch
from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

from feelwm_jax import encoders
from feelwm_jax.cli import main
from feelwm_jax.encoders import dinov2, dinov2_weights, preprocess

torch.set_grad_enabled(False)
TOL = 1e-4
# patch 7, trained on 28 px = a 4 x 4 grid; 42 px (6 x 6) and 21 x 35 (3 x 5) need interpolation.
SIZES = [(28, 28), (42, 42), (21, 35)]
MODELS = {
    "gelu": (Dinov2Config, Dinov2Model, {}),
    "swiglu": (Dinov2Config, Dinov2Model, {"use_swiglu_ffn": True}),
    "registers": (Dinov2WithRegistersConfig, Dinov2WithRegistersModel, {"num_register_tokens": 3}),
}


def _randomize(model, seed):
    """Every parameter random: O(1) embeddings, biases, norms and layer-scales; kernels of gain ~1.5."""
    gen = torch.Generator().manual_seed(seed)
    for name, p in model.named_parameters():
        noise = torch.randn(p.shape, generator=gen)
        if name.endswith(("norm1.weight", "norm2.weight", "layernorm.weight", "lambda1")):
            p.copy_(1.0 + 0.5 * noise)
        elif p.ndim == 1 or name.startswith("embeddings.") and "patch_embeddings" not in name:
            p.copy_(0.5 * noise)
        else:
            p.copy_(1.5 / p[0].numel() ** 0.5 * noise)


@pytest.fixture(scope="module")
def hf_models(tmp_path_factory):
    """name -> (torch model, saved folder, loaded jax params, config, jitted forward)."""
    out = {}
    for i, (name, (cfg_cls, model_cls, extra)) in enumerate(MODELS.items()):
        cfg = cfg_cls(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, patch_size=7, image_size=28,
                      mlp_ratio=2, **extra)
        model = model_cls(cfg).eval()
        _randomize(model, i)
        folder = tmp_path_factory.mktemp(name)
        model.save_pretrained(folder)
        params, jcfg, layout = dinov2_weights.load(folder)
        assert layout == "hf"
        fwd = jax.jit(lambda p, x, c=jcfg: dinov2.forward(p, x, c))
        out[name] = (model, folder, params, jcfg, fwd)
    return out


def _images(hw, n=2, seed=0):
    return np.random.default_rng(seed).normal(size=(n, *hw, 3)).astype(np.float32)


def _torch_tokens(model, images, registers):
    hidden = model(pixel_values=torch.from_numpy(images.transpose(0, 3, 1, 2).copy())).last_hidden_state.numpy()
    return hidden[:, 1 + registers:], hidden[:, 0]


@pytest.mark.parametrize("n_in,n_out", [(4, 6), (6, 4), (37, 16), (16, 37), (5, 5), (4, 2), (3, 8)])
def test_resize_matrix_matches_torch_bicubic(n_in, n_out):
    x = np.random.default_rng(n_in * 10 + n_out).normal(size=(1, 3, n_in, n_in)).astype(np.float32)
    for antialias in (False, True):
        for scale in (None, (n_out + 0.1) / n_in):
            kw = {"size": (n_out, n_out)} if scale is None else {"scale_factor": (scale, scale)}
            ref = F.interpolate(torch.from_numpy(x), mode="bicubic", align_corners=False, antialias=antialias, **kw)
            w = dinov2.resize_matrix(n_in, n_out, antialias=antialias, scale_factor=scale)
            out = np.einsum("ij,bcjk,lk->bcil", w, x, w)
            np.testing.assert_allclose(out, ref.numpy(), atol=1e-5, err_msg=f"antialias={antialias} scale={scale}")


@pytest.mark.parametrize("name", list(MODELS))
def test_patch_tokens_match_hugging_face(hf_models, name):
    model, _, params, cfg, fwd = hf_models[name]
    assert cfg.swiglu == (name == "swiglu") and cfg.num_registers == (3 if name == "registers" else 0)
    assert cfg.interpolate_antialias == (name == "registers") and cfg.interpolate_offset == 0.0
    for hw in SIZES:
        images = _images(hw)
        ref_tokens, ref_cls = _torch_tokens(model, images, cfg.num_registers)
        tokens, cls = fwd(params, jnp.asarray(images))
        assert tokens.shape == (2, (hw[0] // 7) * (hw[1] // 7), 32)
        np.testing.assert_allclose(np.asarray(tokens), ref_tokens, atol=TOL, err_msg=f"{name} at {hw}")
        np.testing.assert_allclose(np.asarray(cls), ref_cls, atol=TOL, err_msg=f"{name} CLS at {hw}")
    # The interpolation is what the 42-px case tests: the other convention must miss by far more than TOL.
    flipped = dataclasses.replace(cfg, interpolate_antialias=not cfg.interpolate_antialias)
    other = jax.jit(lambda p, x: dinov2.forward(p, x, flipped)[0])
    images = _images((42, 42))
    assert np.abs(np.asarray(other(params, jnp.asarray(images))) - _torch_tokens(model, images, cfg.num_registers)[0]
                  ).max() > 100 * TOL


def _original_state_dict(model, registers):
    """The HF weights under the original DINOv2 names (fused qkv, ls*.gamma, w12/w3), as torch tensors."""
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    out = {"cls_token": sd.pop("embeddings.cls_token"), "pos_embed": sd.pop("embeddings.position_embeddings"),
           "mask_token": sd.pop("embeddings.mask_token"),
           "patch_embed.proj.weight": sd.pop("embeddings.patch_embeddings.projection.weight"),
           "patch_embed.proj.bias": sd.pop("embeddings.patch_embeddings.projection.bias"),
           "norm.weight": sd.pop("layernorm.weight"), "norm.bias": sd.pop("layernorm.bias")}
    if registers:
        out["register_tokens"] = sd.pop("embeddings.register_tokens")
    layers = sorted({int(k.split(".")[2]) for k in sd})
    for i in layers:
        p, q = f"encoder.layer.{i}.", f"blocks.{i}."
        for t in ("weight", "bias"):
            out[q + f"attn.qkv.{t}"] = torch.cat([sd.pop(p + f"attention.{n}_proj.{t}") for n in "qkv"])
            out[q + f"attn.proj.{t}"] = sd.pop(p + f"attention.o_proj.{t}")
            for n in ("norm1", "norm2"):
                out[q + f"{n}.{t}"] = sd.pop(p + f"{n}.{t}")
            for n in ("fc1", "fc2"):
                if p + f"mlp.{n}.{t}" in sd:
                    out[q + f"mlp.{n}.{t}"] = sd.pop(p + f"mlp.{n}.{t}")
            if p + f"mlp.gate_proj.{t}" in sd:
                out[q + f"mlp.w12.{t}"] = torch.cat([sd.pop(p + f"mlp.gate_proj.{t}"), sd.pop(p + f"mlp.up_proj.{t}")])
                out[q + f"mlp.w3.{t}"] = sd.pop(p + f"mlp.down_proj.{t}")
        out[q + "ls1.gamma"] = sd.pop(p + "layer_scale1.lambda1")
        out[q + "ls2.gamma"] = sd.pop(p + "layer_scale2.lambda1")
    assert not sd, sorted(sd)
    return out


def _original_interpolate(self, embeddings, height, width):
    """facebookresearch/dinov2 DinoVisionTransformer.interpolate_pos_encoding (no registers: offset 0.1,
    plain bicubic, scale_factor), on the HF module's parameters."""
    pos = self.position_embeddings.float()
    n = pos.shape[1] - 1
    if embeddings.shape[1] - 1 == n and height == width:
        return self.position_embeddings
    m = int(n**0.5)
    h0, w0 = height // self.patch_size, width // self.patch_size
    patch = F.interpolate(pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2), mode="bicubic", antialias=False,
                          scale_factor=((h0 + 0.1) / m, (w0 + 0.1) / m))
    assert patch.shape[-2:] == (h0, w0)
    return torch.cat([pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, -1, pos.shape[-1])], dim=1)


@pytest.mark.parametrize("name", ["swiglu", "registers"])
def test_original_layout_through_the_documented_pth_conversion(hf_models, tmp_path, name):
    model, *_ = hf_models[name]
    registers = name == "registers"
    torch.save(_original_state_dict(model, registers), tmp_path / "dinov2_vitb14_pretrain.pth")
    cmd = dinov2_weights.PTH_TO_NPZ.replace("python ", f"{sys.executable} ", 1)
    subprocess.run(cmd, shell=True, check=True, cwd=tmp_path)
    params, cfg, layout = dinov2_weights.load(tmp_path / "dinov2_vitb14.npz", num_heads=2)
    assert layout == "original" and cfg.swiglu == (name == "swiglu")
    # Register models: the original code interpolates by size, antialiased: the same as HF's.
    assert cfg.interpolate_offset == (0.0 if registers else 0.1)
    reference = model
    if not registers:
        reference = type(model)(model.config).eval()
        reference.load_state_dict(model.state_dict())
        reference.embeddings.interpolate_pos_encoding = types.MethodType(_original_interpolate, reference.embeddings)
    fwd = jax.jit(lambda p, x: dinov2.forward(p, x, cfg)[0])
    for hw in SIZES:
        images = _images(hw, seed=1)
        ref = _torch_tokens(reference, images, cfg.num_registers)[0]
        np.testing.assert_allclose(np.asarray(fwd(params, jnp.asarray(images))), ref, atol=TOL, err_msg=str(hw))
    if not registers:  # the offset convention is a real difference at 42 px
        images = _images((42, 42), seed=1)
        assert np.abs(_torch_tokens(model, images, 0)[0] - _torch_tokens(reference, images, 0)[0]).max() > 100 * TOL


def test_transformers_module_names_layout(hf_models, tmp_path):
    """save_file(model.state_dict()) writes the transformers >= 5 module names (q_proj, gate_proj, ...)."""
    model, _, _, cfg, _ = hf_models["swiglu"]
    save_torch({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp_path / "sd.safetensors"))
    params, got, layout = dinov2_weights.load(tmp_path / "sd.safetensors", num_heads=2)
    assert layout == "hf_modules" and got.mlp_hidden == cfg.mlp_hidden
    images = _images((42, 42), seed=2)
    tokens = jax.jit(lambda p, x: dinov2.forward(p, x, got)[0])(params, jnp.asarray(images))
    np.testing.assert_allclose(np.asarray(tokens), _torch_tokens(model, images, 0)[0], atol=TOL)


def test_loading_errors_list_the_keys(hf_models, tmp_path):
    _, folder, *_ = hf_models["gelu"]
    tensors = load_file(str(folder / "model.safetensors"))
    config = (folder / "config.json").read_text()

    def write(name, t):
        d = tmp_path / name
        d.mkdir()
        save_file(t, str(d / "model.safetensors"))
        (d / "config.json").write_text(config)
        return d

    missing = {k: v for k, v in tensors.items() if k != "encoder.layer.1.attention.attention.value.weight"}
    with pytest.raises(encoders.WeightsError, match=r"missing \(1\):\n\s+encoder.layer.1.attention.attention.value"):
        dinov2_weights.load(write("missing", missing))
    bad = dict(tensors)
    bad["encoder.layer.0.mlp.fc1.weight"] = bad["encoder.layer.0.mlp.fc1.weight"][:, :16].copy()
    bad["junk.weight"] = np.zeros(3, np.float32)
    with pytest.raises(encoders.WeightsError) as err:
        dinov2_weights.load(write("bad", bad))
    msg = str(err.value)
    assert "mis-shaped (1)" in msg and "encoder.layer.0.mlp.fc1.weight: expected (64, 32), got (64, 16)" in msg
    assert "unexpected (1)" in msg and "junk.weight" in msg
    with pytest.raises(encoders.WeightsError, match="dim: expected 768"):
        encoders.load("dinov2_vitb14", folder)
    with pytest.raises(FileNotFoundError, match="hf download facebook/dinov2"):
        encoders.load("dinov2_vitb14", tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        encoders.load("dinov2_vits14_reg")
    (tmp_path / "w.pth").write_bytes(b"\x80")
    with pytest.raises(encoders.WeightsError, match="numpy as n"):
        dinov2_weights.load(tmp_path / "w.pth")


def test_published_architectures_shapes():
    cfg = dinov2.config("vitb14")
    shapes = dinov2.shapes(cfg)
    n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    assert 86.0e6 < n < 87.0e6, n  # ViT-B/14: 86.6 M parameters (mask token not kept)
    out = jax.eval_shape(lambda p, x: dinov2.encode(p, x, cfg), shapes, jax.ShapeDtypeStruct((2, 224, 224, 3), "f4"))
    assert out.shape == (2, 256, 768)
    g = dinov2.config("vitg14", registers=True)
    assert g.mlp_hidden == 4096 and g.swiglu and g.num_registers == 4 and g.interpolate_antialias
    # 257 tokens (16 x 16 patches + CLS) x 12 blocks: 46.3 GFLOP = 23.2 GMAC (ViT-B/16 at 224 px is 17.6 GMAC).
    assert dinov2.flops_per_image(cfg, 224, 224) / 1e9 == pytest.approx(46.3, rel=0.01)


def test_imagenet_preprocessing():
    rgb = np.random.default_rng(0).integers(0, 256, (3, 20, 30, 3), dtype=np.uint8)
    out = preprocess.imagenet(rgb, 14)
    assert out.shape == (3, 14, 14, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, preprocess.imagenet(rgb.astype(np.float32) / 255.0, 14), atol=1e-5)
    flat = preprocess.imagenet(np.full((1, 8, 8, 3), 255, np.uint8), 8)
    np.testing.assert_allclose(flat[0, 0, 0], (1 - np.array(preprocess.IMAGENET_MEAN)) / preprocess.IMAGENET_STD,
                               rtol=1e-5)


def test_cli_encode_matches_torch(hf_models, tmp_path, capsys):
    model, folder, _, cfg, _ = hf_models["registers"]
    rng = np.random.default_rng(3)
    paths, rgbs = [], []
    for i, hw in enumerate([(50, 60), (42, 42), (30, 20)]):
        rgb = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / f"im{i}.png"), rgb[..., ::-1])
        paths.append(str(tmp_path / f"im{i}.png"))
        rgbs.append(rgb)
    out = tmp_path / "tokens.npy"
    args = ["encode", "--encoder", "dinov2", "--weights", str(folder), "--image-size", "42", "--out", str(out)]
    assert main(args + ["--images", *paths[::-1]]) == 0
    spec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert spec["tokens_per_frame"] == 36 and spec["token_dim"] == 32 and spec["shape"] == [3, 36, 32]
    tokens = np.load(out)
    assert tokens.dtype == np.float32 and tokens.shape == (3, 36, 32)
    images = np.stack([preprocess.imagenet(r[None], 42)[0] for r in rgbs[::-1]])
    np.testing.assert_allclose(tokens, _torch_tokens(model, images, cfg.num_registers)[0], atol=TOL)

    assert main(["encode", "--encoder", "dinov3", "--images", paths[0], "--out", str(out)]) == 2
    assert "choose one of" in capsys.readouterr().err
    assert main(["encode", "--encoder", "dinov2_vitb14", "--images", paths[0], "--out", str(out)]) == 2
    assert "hf download" in capsys.readouterr().err
    assert main(args + ["--images", paths[0], str(tmp_path / "absent.png")]) == 2
    assert "absent.png" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["dinov2_vits14", "dinov2_vits14_reg"])
def test_published_size_through_the_registry(tmp_path, name):
    """A ViT-S/14 shaped as published (518-px position grid, 37 x 37), random weights, at the 224-px
    default: the 37 -> 16 interpolation of both conventions, and the registry's architecture check."""
    reg = name.endswith("_reg")
    cls_, model_cls = (Dinov2WithRegistersConfig, Dinov2WithRegistersModel) if reg else (Dinov2Config, Dinov2Model)
    model = model_cls(cls_(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, patch_size=14,
                           image_size=518, **({"num_register_tokens": 4} if reg else {}))).eval()
    _randomize(model, 7)
    model.save_pretrained(tmp_path)
    enc = encoders.load(name, tmp_path)
    assert (enc.spec.tokens_per_frame, enc.spec.token_dim, enc.spec.input_size) == (256, 384, (224, 224))
    x = encoders.prepare(enc.spec, np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8))
    tokens = jax.jit(enc.encode)(enc.params, x)
    np.testing.assert_allclose(np.asarray(tokens), _torch_tokens(model, x, 4 if reg else 0)[0], atol=TOL)
