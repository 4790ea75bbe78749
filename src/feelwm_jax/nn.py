"""Pure init/apply layer pairs over plain parameter dicts.

Each layer is ``init_x(...) -> spec`` and ``x(params, inputs, ...) -> outputs``. An init returns a
*spec*: the same nested dict with an ``Init`` (shape, std or constant) at every leaf, and
``materialize(key, spec)`` draws every random leaf from ONE normal sample. One draw instead of one
per tensor matters here: XLA:CPU spends ~0.3 s compiling each separate threefry call, which made
initialising even the tiny model take seconds.

Leaf names are fixed so that flat key paths select them: ``w`` (dense and conv kernels: the only
leaves that get weight decay), ``b`` (biases), ``scale``/``bias`` (layer norm), ``emb_*``
(embeddings). Apply functions work on any leading batch shape unless noted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

Params = dict

# Additive logit for masked attention entries: exp() of it underflows to exactly 0.
_MASKED = -1e30

# Std for kernels and embeddings, as ViT / DINO-WM initialise linear layers (normal clipped at 2 std).
INIT_STD = 0.02


@dataclass(frozen=True)
class Init:
    """A parameter leaf to create: normal(0, std) clipped at +-2 std, or a constant when std == 0."""

    shape: tuple[int, ...]
    std: float = 0.0
    value: float = 0.0


def _is_init(x) -> bool:
    return isinstance(x, Init)


def normal(shape, std: float = INIT_STD) -> Init:
    return Init(tuple(shape), std=std)


def stack(spec, n: int):
    """The spec of ``n`` independent copies stacked on a leading axis (scanned layers)."""
    return jax.tree_util.tree_map(lambda i: Init((n,) + i.shape, i.std, i.value), spec, is_leaf=_is_init)


def materialize(key, spec) -> Params:
    """Arrays for a spec; all random leaves come from a single normal draw, carved in leaf order."""
    leaves, treedef = jax.tree_util.tree_flatten(spec, is_leaf=_is_init)
    sizes = [int(np.prod(leaf.shape)) if leaf.std > 0 else 0 for leaf in leaves]
    flat = jnp.clip(jax.random.normal(key, (max(sum(sizes), 1),), jnp.float32), -2.0, 2.0)
    out, offset = [], 0
    for leaf, size in zip(leaves, sizes, strict=True):
        if leaf.std > 0:
            out.append(leaf.std * flat[offset : offset + size].reshape(leaf.shape))
            offset += size
        else:
            out.append(jnp.full(leaf.shape, leaf.value, jnp.float32))
    return jax.tree_util.tree_unflatten(treedef, out)


def init_dense(d_in: int, d_out: int, *, zero: bool = False, std: float = INIT_STD) -> Params:
    return {"w": Init((d_in, d_out)) if zero else normal((d_in, d_out), std), "b": Init((d_out,))}


def dense(p: Params, x: jax.Array) -> jax.Array:
    """x [..., d_in] -> [..., d_out]."""
    return jnp.einsum("...i,io->...o", x, p["w"]) + p["b"]


def init_layernorm(dim: int) -> Params:
    return {"scale": Init((dim,), value=1.0), "bias": Init((dim,))}


def layernorm(p: Params, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """Normalise the last axis (torch.nn.LayerNorm semantics, biased variance)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def _mix32(x: jax.Array) -> jax.Array:
    """A bijective 32-bit integer hash with low bias (Wellons' "lowbias32" constants)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def hashed_bits(key, shape: tuple[int, ...]) -> jax.Array:
    """uint32 bits of ``shape``: two threefry words from ``key``, then a counter hash per element.

    Dropout's masks need independence, not a cryptographic generator: threefry per element was a fifth of
    the `cpu` training step on the 2-core CPU (20 rounds per word), one element-wise hash chain fuses into
    the mask's comparison. Two keyed rounds, so that two keys' streams are not shifts of one another.
    """
    seed = jax.random.bits(key, (2,), jnp.uint32)
    counter = jax.lax.iota(jnp.uint32, math.prod(shape)).reshape(shape)
    return _mix32(_mix32(counter + seed[0]) ^ seed[1])


def dropout(key, x: jax.Array, rate: float) -> jax.Array:
    """Inverted dropout; identity when ``key`` is None (evaluation) or the rate is zero.

    The mask compares ``hashed_bits`` with the rate in units of 2^-32, and kept values are scaled by
    that keep probability, so the layer stays unbiased.
    """
    if key is None or rate == 0.0:
        return x
    threshold = min(max(round(rate * 2.0**32), 1), 2**32 - 1)
    keep = hashed_bits(key, x.shape) >= jnp.uint32(threshold)
    return jnp.where(keep, x * (2.0**32 / (2.0**32 - threshold)), 0.0)


def init_attention(dim: int, kv_dim: int | None = None) -> Params:
    kv_dim = dim if kv_dim is None else kv_dim
    return {
        "q": init_dense(dim, dim),
        "k": init_dense(kv_dim, dim),
        "v": init_dense(kv_dim, dim),
        "o": init_dense(dim, dim),
    }


def attention(
    p: Params,
    x_q: jax.Array,
    x_kv: jax.Array,
    mask: jax.Array | None,
    num_heads: int,
    *,
    key=None,
    rate: float = 0.0,
) -> jax.Array:
    """Multi-head attention with an explicit boolean mask.

    x_q [Q, D], x_kv [K, Dkv], mask [Q, K] (True = may attend) or None -> [Q, D].
    Unbatched: vmap it for batches. Dropout (``key``) applies to the attention probabilities.
    """
    q = split_heads(p["q"], x_q, num_heads)
    k = key_value_heads(p["k"], x_kv, num_heads)
    v = key_value_heads(p["v"], x_kv, num_heads)
    return merge_heads(p["o"], attend(q, k, v, mask, key=key, rate=rate))


def key_value_heads(p: Params, x: jax.Array, num_heads: int) -> jax.Array:
    """Keys/values stay token-major: x [L, Din] -> [L, h, e] (a free reshape of the dense output)."""
    y = dense(p, x)
    return y.reshape(y.shape[0], num_heads, y.shape[1] // num_heads)


def split_heads(p: Params, x: jax.Array, num_heads: int) -> jax.Array:
    """Dense projection of the queries straight into head-major layout: x [L, Din] -> [h, L, e].

    Head-major queries, token-major keys/values and normalising after the value contraction let
    XLA:CPU skip transpose copies: an attention layer over 64 candidates x 64 tokens x 128 took
    11.6 ms this way against 19.5 ms with every operand [L, h, e] (measured on the 2-core CPU).
    """
    d_out = p["w"].shape[1]
    if d_out % num_heads:
        raise ValueError(f"attention width {d_out} is not divisible by {num_heads} heads")
    w = p["w"].reshape(p["w"].shape[0], num_heads, d_out // num_heads)
    return jnp.einsum("ld,dhe->hle", x, w) + p["b"].reshape(num_heads, 1, d_out // num_heads)


def merge_heads(p: Params, o: jax.Array) -> jax.Array:
    """Output projection of head-major o [h, L, e] -> [L, D]."""
    h, _, e = o.shape
    return jnp.einsum("hle,hed->ld", o, p["w"].reshape(h, e, -1)) + p["b"]


def attend(q, k, v, mask: jax.Array | None, *, key=None, rate: float = 0.0) -> jax.Array:
    """Scaled dot-product attention: q [h, Q, e] head-major, k/v [K, h, e] token-major -> [h, Q, e].

    Softmax normalisation is applied after the value contraction (same result, fewer divides);
    masked entries get exactly zero weight and exactly zero gradient.
    """
    logits = jnp.einsum("hqe,khe->hqk", q * (1.0 / math.sqrt(q.shape[-1])), k)
    if mask is not None:
        if mask.shape != (q.shape[1], k.shape[0]):
            raise ValueError(f"mask shape {mask.shape} != expected {(q.shape[1], k.shape[0])}")
        logits = logits + jnp.where(mask, 0.0, _MASKED)
    logits = logits - jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
    weights = jnp.exp(logits)
    total = jnp.sum(weights, axis=-1, keepdims=True)
    weights = dropout(key, weights, rate)  # dropout(p) = dropout(weights) / total
    return jnp.einsum("hqk,khe->hqe", weights, v) / total


def init_mlp(dim: int, hidden: int, d_out: int | None = None) -> Params:
    return {"fc1": init_dense(dim, hidden), "fc2": init_dense(hidden, d_out or dim)}


def mlp(p: Params, x: jax.Array, *, key=None, rate: float = 0.0) -> jax.Array:
    """Two dense layers with a tanh-approximate GELU between (torch GELU(approximate="tanh")).

    The exact erf GELU costs as much as the matmul beside it on XLA:CPU; the tanh form is ~40 % cheaper.
    """
    h = jax.nn.gelu(dense(p["fc1"], x), approximate=True)
    h = dropout(key, h, rate)
    return dense(p["fc2"], h)


def init_conv1d(c_in: int, c_out: int, kernel: int) -> Params:
    # Fan-in scaling keeps the proprio CNN's activations O(1) on standardized signals.
    return {"w": normal((kernel, c_in, c_out), 1.0 / math.sqrt(c_in * kernel)), "b": Init((c_out,))}


def conv1d(p: Params, x: jax.Array, stride: int = 1) -> jax.Array:
    """'SAME'-padded 1-D convolution over time. x [L, C_in] -> [ceil(L / stride), C_out]."""
    y = jax.lax.conv_general_dilated(
        x[None],
        p["w"],
        window_strides=(stride,),
        padding="SAME",
        dimension_numbers=("NWC", "WIO", "NWC"),
    )
    return y[0] + p["b"]


def init_film(cond_dim: int, feat_dim: int, hidden: int) -> Params:
    """FiLM generator; the output layer starts at zero so the modulation starts as the identity."""
    return {"fc1": init_dense(cond_dim, hidden), "fc2": init_dense(hidden, 2 * feat_dim, zero=True)}


def film(p: Params, x: jax.Array, cond: jax.Array) -> jax.Array:
    """x [..., S, F] modulated by cond [..., Cd]: x * (1 + gamma) + beta, gamma/beta [..., 1, F]."""
    gb = dense(p["fc2"], jax.nn.gelu(dense(p["fc1"], cond), approximate=True))
    gamma, beta = jnp.split(gb[..., None, :], 2, axis=-1)
    return x * (1.0 + gamma) + beta
