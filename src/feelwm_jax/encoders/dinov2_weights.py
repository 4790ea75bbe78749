"""DINOv2 weights from local files: Hugging Face safetensors and the original DINOv2 key naming.

Accepted inputs (nothing is ever downloaded):

- a Hugging Face model folder (``config.json`` + ``model.safetensors``, or a sharded
  ``model.safetensors.index.json``), the format ``facebook/dinov2-*`` and
  ``facebook/dinov2-with-registers-*`` are published in, or one such ``.safetensors`` file;
- the original DINOv2 state dict (``cls_token``, ``pos_embed``, ``blocks.N.attn.qkv``, ...) saved as
  ``.safetensors`` or ``.npz`` (``HOW_TO_GET`` has the one-line ``.pth`` conversion).

Three key layouts are recognised: ``hf`` (what ``save_pretrained`` writes: ``attention.attention.query``,
``attention.output.dense``, SwiGLU ``mlp.weights_in`` / ``weights_out``), ``hf_modules`` (the module names
of transformers >= 5 in memory: ``attention.q_proj`` ... ``o_proj``, ``mlp.gate_proj`` / ``up_proj`` /
``down_proj``, what ``save_file(model.state_dict())`` writes) and ``original``. A common prefix
(``dinov2.``, ``backbone.``, ...) is stripped. The architecture comes from a named variant, else from
``config.json``, else from the tensor shapes; then every expected key is checked and all missing,
unexpected and mis-shaped keys are listed in one error.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import jax
import numpy as np

from feelwm_jax.encoders.dinov2 import DinoV2Config

# The .pth -> .npz conversion, one line (torch is needed for it only, once).
PTH_TO_NPZ = (
    "python -c \"import sys,torch,numpy as n; s=torch.load(sys.argv[1],map_location='cpu'); "
    "n.savez(sys.argv[2],**{k:v.float().numpy() for k,v in s.items()})\" "
    "dinov2_vitb14_pretrain.pth dinov2_vitb14.npz"
)

HOW_TO_GET = f"""DINOv2 weights are never downloaded at run time: pass a local copy (weights= / --weights PATH).
  Hugging Face layout (a folder with config.json + model.safetensors), fetched once where there is network:
      hf download facebook/dinov2-base --local-dir ~/weights/dinov2-base
      (dinov2-small / -base / -large / -giant; facebook/dinov2-with-registers-* for the register models;
      older huggingface_hub releases call the command `huggingface-cli download`)
  Original DINOv2 checkpoint (e.g. dinov2_vitb14_pretrain.pth): convert it once with torch, which the
  library itself does not need:
      {PTH_TO_NPZ}"""

LAYOUTS = ("hf", "hf_modules", "original")
# Keys that the checkpoints carry but inference does not use (the masked-image-modelling token).
_IGNORED = ("mask_token",)
_MAX_LISTED = 25


class WeightsError(ValueError):
    """A checkpoint that cannot be read as the DINOv2 it claims to be; the message lists why."""


# ----------------------------------------------------------------------------------------------
# Reading files.


def read_tensors(path: str | Path) -> tuple[dict[str, np.ndarray], dict | None]:
    """{key: array} from a .safetensors / .npz file or a Hugging Face folder, and its config.json (or None)."""
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"no DINOv2 weights at {path}\n{HOW_TO_GET}")
    hf_config = None
    if path.is_dir():
        if (path / "config.json").is_file():
            hf_config = json.loads((path / "config.json").read_text())
        index = path / "model.safetensors.index.json"
        if (path / "model.safetensors").is_file():
            files = [path / "model.safetensors"]
        elif index.is_file():
            files = sorted({path / f for f in json.loads(index.read_text())["weight_map"].values()})
        else:
            files = sorted(path.glob("*.safetensors")) or sorted(path.glob("*.npz"))
            if len(files) != 1:
                found = sorted(p.name for p in path.iterdir())[:20]
                raise FileNotFoundError(
                    f"{path} holds no single .safetensors / .npz weights file (found: {found})\n{HOW_TO_GET}"
                )
    else:
        files = [path]
        if (path.parent / "config.json").is_file() and path.suffix == ".safetensors":
            hf_config = json.loads((path.parent / "config.json").read_text())
    tensors: dict[str, np.ndarray] = {}
    for f in files:
        tensors.update(_read_file(f))
    return tensors, hf_config


def _read_file(f: Path) -> dict[str, np.ndarray]:
    if f.suffix == ".safetensors":
        from safetensors import safe_open

        out = {}
        try:  # framework="flax" reads bf16 / fp16 too; everything is cast to float32 here.
            with safe_open(str(f), framework="flax") as sf:
                for k in sf.keys():
                    out[k] = np.asarray(sf.get_tensor(k), dtype=np.float32)
        except Exception as err:  # safetensors raises its own error types on a damaged file
            raise WeightsError(f"{f}: not a readable safetensors file ({type(err).__name__}: {err})") from err
        return out
    if f.suffix == ".npz":
        try:
            with np.load(f, allow_pickle=False) as z:
                return {k: np.asarray(z[k], dtype=np.float32) for k in z.files}
        except (OSError, ValueError) as err:
            raise WeightsError(f"{f}: not a readable .npz file ({err})") from err
    if f.suffix in (".pth", ".pt", ".bin"):
        raise WeightsError(f"{f} is a PyTorch pickle, which this library does not read (no torch here).\n{HOW_TO_GET}")
    raise WeightsError(f"{f}: unknown weights format {f.suffix!r} (want .safetensors, .npz or a folder)\n{HOW_TO_GET}")


# ----------------------------------------------------------------------------------------------
# Layout detection and the architecture.


def _strip_prefix(tensors: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], str, str]:
    """Find the layout by its position-embedding key and drop the prefix before it."""
    for key in sorted(tensors, key=len):
        for layout, anchor in (("hf", "embeddings.position_embeddings"), ("original", "pos_embed")):
            if key == anchor or key.endswith("." + anchor):
                prefix = key[: len(key) - len(anchor)]
                inner = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
                outer = {k: v for k, v in tensors.items() if not k.startswith(prefix)}
                if layout == "hf" and any(".attention.q_proj." in k or ".mlp.gate_proj." in k for k in inner):
                    layout = "hf_modules"
                return {**inner, **{"<outside prefix>/" + k: v for k, v in outer.items()}}, layout, prefix
    some = sorted(tensors)[:10]
    raise WeightsError(
        "not a DINOv2 checkpoint: found neither 'embeddings.position_embeddings' (Hugging Face) nor 'pos_embed' "
        f"(original DINOv2) among its {len(tensors)} keys (first: {some})"
    )


def _layer_key(layout: str) -> str:
    return "encoder.layer" if layout.startswith("hf") else "blocks"


def _unchunk(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Original checkpoints trained with block_chunks > 0 name blocks 'blocks.<chunk>.<index>.'."""
    if not any(re.match(r"blocks\.\d+\.\d+\.", k) for k in tensors):
        return tensors
    return {re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k): v for k, v in tensors.items()}


def config_from_hf(hf: dict) -> DinoV2Config:
    """DinoV2Config from a Hugging Face Dinov2Config / Dinov2WithRegistersConfig dict (config.json)."""
    if not hf.get("qkv_bias", True):
        raise WeightsError("config.json qkv_bias false: every DINOv2 model has query/key/value biases")
    if hf.get("hidden_act", "gelu") != "gelu":
        raise WeightsError(f"config.json hidden_act {hf.get('hidden_act')!r}: only the exact 'gelu' is implemented")
    dim = int(hf["hidden_size"])
    hidden = int(dim * hf.get("mlp_ratio", 4))
    swiglu = bool(hf.get("use_swiglu_ffn", False))
    if swiglu:  # both references: 2/3 of the MLP width, rounded up to a multiple of 8
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
    patch = int(hf.get("patch_size", 14))
    registers = int(hf.get("num_register_tokens", 0)) if hf.get("model_type") == "dinov2_with_registers" else 0
    return DinoV2Config(
        dim=dim, depth=int(hf["num_hidden_layers"]), num_heads=int(hf["num_attention_heads"]), mlp_hidden=hidden,
        swiglu=swiglu, patch_size=patch, in_chans=int(hf.get("num_channels", 3)),
        pos_grid=int(hf.get("image_size", 518)) // patch, num_registers=registers,
        layer_norm_eps=float(hf.get("layer_norm_eps", 1e-6)),
    )


def infer_config(tensors: dict[str, np.ndarray], layout: str, num_heads: int | None = None) -> DinoV2Config:
    """The architecture from the tensor shapes alone (heads: ``num_heads``, else 64-wide heads)."""
    hf = layout.startswith("hf")
    g = tensors.get
    proj = g("embeddings.patch_embeddings.projection.weight" if hf else "patch_embed.proj.weight")
    pos = g("embeddings.position_embeddings" if hf else "pos_embed")
    norm = g("layernorm.weight" if hf else "norm.weight")
    if proj is None or pos is None or norm is None or proj.ndim != 4 or pos.ndim != 3:
        raise WeightsError("cannot infer the architecture: patch projection, position embeddings or final norm "
                           "missing or of the wrong rank")
    dim = int(norm.shape[0])
    grid = int(round(np.sqrt(pos.shape[1] - 1)))
    if grid * grid != pos.shape[1] - 1:
        raise WeightsError(f"position embeddings {pos.shape}: {pos.shape[1] - 1} patch positions is not a square")
    layers = {int(m.group(1)) for k in tensors if (m := re.match(re.escape(_layer_key(layout)) + r"\.(\d+)\.", k))}
    depth = max(layers) + 1 if layers else 0
    if depth == 0:
        raise WeightsError("no transformer blocks found")
    pre = f"{_layer_key(layout)}.0.mlp."
    swiglu = any(k.startswith(pre + s) for k in tensors for s in ("weights_in", "gate_proj", "w12"))
    mlp_key = {("hf", False): "fc1", ("hf_modules", False): "fc1", ("original", False): "fc1",
               ("hf", True): "weights_in", ("hf_modules", True): "gate_proj", ("original", True): "w12"}
    fc1 = g(pre + mlp_key[(layout, swiglu)] + ".weight")
    if fc1 is None:
        raise WeightsError(f"cannot infer the MLP width: {pre + mlp_key[(layout, swiglu)]}.weight missing")
    hidden = int(fc1.shape[0]) // (2 if swiglu and layout != "hf_modules" else 1)
    reg = g("embeddings.register_tokens" if hf else "register_tokens")
    if num_heads is None:
        if dim % 64:
            raise WeightsError(f"width {dim} is not a multiple of 64: give num_heads (or keep config.json beside)")
        num_heads = dim // 64  # every published DINOv2 model uses 64-wide heads
    return DinoV2Config(dim=dim, depth=depth, num_heads=num_heads, mlp_hidden=hidden, swiglu=swiglu,
                        patch_size=int(proj.shape[-1]), in_chans=int(proj.shape[1]), pos_grid=grid,
                        num_registers=0 if reg is None else int(reg.shape[1]))


def with_convention(cfg: DinoV2Config, convention: str) -> DinoV2Config:
    """Set the position-interpolation convention: ``hf`` (by size; antialiased for register models) or
    ``original`` (offset 0.1 plain bicubic without registers; by size, antialiased, with)."""
    if convention not in ("hf", "original"):
        raise ValueError(f"unknown position-interpolation convention {convention!r}; choose 'hf' or 'original'")
    reg = cfg.num_registers > 0
    offset = 0.1 if convention == "original" and not reg else 0.0
    return dataclasses.replace(cfg, interpolate_offset=offset, interpolate_antialias=reg)


_ARCH_FIELDS = ("dim", "depth", "num_heads", "mlp_hidden", "swiglu", "patch_size", "in_chans", "num_registers")


def _check_arch(expected: DinoV2Config, found: DinoV2Config, what: str) -> None:
    diff = [f"{f}: expected {getattr(expected, f)!r}, checkpoint has {getattr(found, f)!r}"
            for f in _ARCH_FIELDS if getattr(expected, f) != getattr(found, f)]
    if diff:
        raise WeightsError(f"{what} is not the requested architecture:\n  " + "\n  ".join(diff))


# ----------------------------------------------------------------------------------------------
# Expected keys and the conversion to the parameter pytree.


def _names(layout: str, cfg: DinoV2Config) -> dict[str, dict[str, tuple[int, ...]]]:
    """Per-part {source key: shape}: 'global' and one dict per layer ('layer.<i>')."""
    d, h, p, c = cfg.dim, cfg.mlp_hidden, cfg.patch_size, cfg.in_chans
    npos = 1 + cfg.pos_grid**2
    if layout.startswith("hf"):
        glob = {"embeddings.cls_token": (1, 1, d), "embeddings.position_embeddings": (1, npos, d),
                "embeddings.patch_embeddings.projection.weight": (d, c, p, p),
                "embeddings.patch_embeddings.projection.bias": (d,), "layernorm.weight": (d,), "layernorm.bias": (d,)}
        if cfg.num_registers:
            glob["embeddings.register_tokens"] = (1, cfg.num_registers, d)
        if layout == "hf":
            attn = {f"attention.attention.{n}.{t}": (d, d) if t == "weight" else (d,)
                    for n in ("query", "key", "value") for t in ("weight", "bias")}
            attn |= {"attention.output.dense.weight": (d, d), "attention.output.dense.bias": (d,)}
            mlp = ({"mlp.weights_in.weight": (2 * h, d), "mlp.weights_in.bias": (2 * h,)} if cfg.swiglu else {})
            mlp_out = "weights_out"
        else:
            attn = {f"attention.{n}_proj.{t}": (d, d) if t == "weight" else (d,)
                    for n in ("q", "k", "v", "o") for t in ("weight", "bias")}
            mlp = ({f"mlp.{n}_proj.{t}": (h, d) if t == "weight" else (h,)
                    for n in ("gate", "up") for t in ("weight", "bias")} if cfg.swiglu else {})
            mlp_out = "down_proj"
        if cfg.swiglu:
            mlp |= {f"mlp.{mlp_out}.weight": (d, h), f"mlp.{mlp_out}.bias": (d,)}
        else:
            mlp = {"mlp.fc1.weight": (h, d), "mlp.fc1.bias": (h,), "mlp.fc2.weight": (d, h), "mlp.fc2.bias": (d,)}
        block = {"norm1.weight": (d,), "norm1.bias": (d,), **attn, "layer_scale1.lambda1": (d,),
                 "norm2.weight": (d,), "norm2.bias": (d,), **mlp, "layer_scale2.lambda1": (d,)}
        prefix = "encoder.layer"
    else:
        glob = {"cls_token": (1, 1, d), "pos_embed": (1, npos, d), "patch_embed.proj.weight": (d, c, p, p),
                "patch_embed.proj.bias": (d,), "norm.weight": (d,), "norm.bias": (d,)}
        if cfg.num_registers:
            glob["register_tokens"] = (1, cfg.num_registers, d)
        if cfg.swiglu:
            mlp = {"mlp.w12.weight": (2 * h, d), "mlp.w12.bias": (2 * h,), "mlp.w3.weight": (d, h), "mlp.w3.bias": (d,)}
        else:
            mlp = {"mlp.fc1.weight": (h, d), "mlp.fc1.bias": (h,), "mlp.fc2.weight": (d, h), "mlp.fc2.bias": (d,)}
        block = {"norm1.weight": (d,), "norm1.bias": (d,), "attn.qkv.weight": (3 * d, d), "attn.qkv.bias": (3 * d,),
                 "attn.proj.weight": (d, d), "attn.proj.bias": (d,), "ls1.gamma": (d,), "norm2.weight": (d,),
                 "norm2.bias": (d,), **mlp, "ls2.gamma": (d,)}
        prefix = "blocks"
    out = {"global": glob}
    for i in range(cfg.depth):
        out[f"layer.{i}"] = {f"{prefix}.{i}.{k}": v for k, v in block.items()}
    return out


def check_keys(tensors: dict[str, np.ndarray], layout: str, cfg: DinoV2Config, source: str) -> None:
    """Raise one WeightsError listing every missing, unexpected and mis-shaped key."""
    expected = {k: v for part in _names(layout, cfg).values() for k, v in part.items()}
    present = {k for k in tensors if not k.endswith(_IGNORED)}
    missing = sorted(set(expected) - present)
    unexpected = sorted(present - set(expected))
    misshaped = [f"{k}: expected {expected[k]}, got {tuple(tensors[k].shape)}"
                 for k in sorted(set(expected) & present) if tuple(tensors[k].shape) != expected[k]]
    if missing or unexpected or misshaped:
        parts = []
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                more = f"\n    ... and {len(items) - _MAX_LISTED} more" if len(items) > _MAX_LISTED else ""
                parts.append(f"{title} ({len(items)}):\n    " + "\n    ".join(items[:_MAX_LISTED]) + more)
        arch = ", ".join(f"{f}={getattr(cfg, f)}" for f in _ARCH_FIELDS + ("pos_grid",))
        raise WeightsError(f"{source} ({layout} layout) does not match DINOv2 {arch}:\n  " + "\n  ".join(parts))


def _lin(w: np.ndarray, b: np.ndarray) -> dict:
    """torch Linear (weight [out, in]) -> nn.dense {w [in, out], b [out]}."""
    return {"w": np.ascontiguousarray(w.T), "b": b}


def _ln(t: dict, name: str) -> dict:
    return {"scale": t[name + ".weight"], "bias": t[name + ".bias"]}


def _block_params(t: dict[str, np.ndarray], layout: str, pre: str, cfg: DinoV2Config) -> dict:
    d, h = cfg.dim, cfg.mlp_hidden
    if layout == "original":
        qkv_w, qkv_b = t[pre + "attn.qkv.weight"], t[pre + "attn.qkv.bias"]  # rows [q; k; v]
        attn = {n: _lin(qkv_w[i * d:(i + 1) * d], qkv_b[i * d:(i + 1) * d]) for i, n in enumerate("qkv")}
        attn["o"] = _lin(t[pre + "attn.proj.weight"], t[pre + "attn.proj.bias"])
        ls1, ls2 = t[pre + "ls1.gamma"], t[pre + "ls2.gamma"]
        fused, out = "mlp.w12", "mlp.w3"
    else:
        names = ({"q": "attention.attention.query", "k": "attention.attention.key",
                  "v": "attention.attention.value", "o": "attention.output.dense"} if layout == "hf"
                 else {n: f"attention.{n}_proj" for n in "qkvo"})
        attn = {n: _lin(t[pre + s + ".weight"], t[pre + s + ".bias"]) for n, s in names.items()}
        ls1, ls2 = t[pre + "layer_scale1.lambda1"], t[pre + "layer_scale2.lambda1"]
        fused, out = ("mlp.weights_in", "mlp.weights_out") if layout == "hf" else (None, "mlp.down_proj")
    if cfg.swiglu:
        if fused is None:
            gate = (t[pre + "mlp.gate_proj.weight"], t[pre + "mlp.gate_proj.bias"])
            up = (t[pre + "mlp.up_proj.weight"], t[pre + "mlp.up_proj.bias"])
        else:  # rows [w1 (through silu); w2] in both references (torch chunk(2) of the fused output)
            w, b = t[pre + fused + ".weight"], t[pre + fused + ".bias"]
            gate, up = (w[:h], b[:h]), (w[h:], b[h:])
        mlp = {"w1": _lin(*gate), "w2": _lin(*up), "w3": _lin(t[pre + out + ".weight"], t[pre + out + ".bias"])}
    else:
        mlp = {"fc1": _lin(t[pre + "mlp.fc1.weight"], t[pre + "mlp.fc1.bias"]),
               "fc2": _lin(t[pre + "mlp.fc2.weight"], t[pre + "mlp.fc2.bias"])}
    return {"norm1": _ln(t, pre + "norm1"), "attn": attn, "ls1": ls1, "norm2": _ln(t, pre + "norm2"),
            "mlp": mlp, "ls2": ls2}


def to_params(tensors: dict[str, np.ndarray], layout: str, cfg: DinoV2Config) -> dict:
    """The checked source tensors -> the ``dinov2`` parameter pytree (numpy, float32)."""
    hf = layout.startswith("hf")
    t = tensors
    pre = (lambda i: f"encoder.layer.{i}.") if hf else (lambda i: f"blocks.{i}.")
    blocks = [_block_params(t, layout, pre(i), cfg) for i in range(cfg.depth)]
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *blocks)
    proj = t["embeddings.patch_embeddings.projection.weight" if hf else "patch_embed.proj.weight"]
    reg = t.get("embeddings.register_tokens" if hf else "register_tokens")
    return {
        "patch_embed": {"w": np.ascontiguousarray(proj.transpose(2, 3, 1, 0)),  # [D, C, p, p] -> [p, p, C, D]
                        "b": t["embeddings.patch_embeddings.projection.bias" if hf else "patch_embed.proj.bias"]},
        "cls_token": t["embeddings.cls_token" if hf else "cls_token"].reshape(cfg.dim),
        "pos_embed": t["embeddings.position_embeddings" if hf else "pos_embed"][0],
        "register_tokens": np.zeros((0, cfg.dim), np.float32) if reg is None else reg[0],
        "blocks": stacked,
        "norm": _ln(t, "layernorm" if hf else "norm"),
    }


def load(path: str | Path, cfg: DinoV2Config | None = None, *, convention: str | None = None,
         num_heads: int | None = None) -> tuple[dict, DinoV2Config, str]:
    """Read DINOv2 weights -> (params pytree of numpy arrays, config, layout).

    ``cfg``: the architecture the caller asked for (a named variant); checked against the file.
    ``convention``: position interpolation, 'hf' or 'original'; default: the convention of the
    reference whose key layout the file has.
    """
    raw, hf_config = read_tensors(path)
    tensors, layout, prefix = _strip_prefix(raw)
    tensors = _unchunk(tensors)
    source = f"{path}" + (f" (prefix {prefix!r} stripped)" if prefix else "")
    if hf_config is not None and layout.startswith("hf"):
        found = config_from_hf(hf_config)
    else:
        found = infer_config(tensors, layout, num_heads if num_heads else (cfg.num_heads if cfg else None))
    if cfg is not None:
        _check_arch(cfg, found, source)
    check_keys(tensors, layout, found, source)
    found = with_convention(found, convention or ("original" if layout == "original" else "hf"))
    return to_params(tensors, layout, found), found, layout
