"""Building blocks shared by every part of the network.

All functions are pure and unbatched over frames: a token array is [T, D]. Parameters
are plain dicts (see `rvggt_jax.params` for the naming scheme). `dtype` is the compute
dtype of matmuls (float32 or bfloat16); LayerNorm statistics and softmax are always
float32, and every function returns float32 so the residual stream stays float32, as
under the official bf16 autocast.
"""

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from rvggt_jax.params import Params

F32 = jnp.float32
_HIGHEST = jax.lax.Precision.HIGHEST


def matmul_precision(dtype):
    # float32 must really be float32 on accelerators (no TF32) for parity.
    return _HIGHEST if jnp.dtype(dtype) == jnp.float32 else None


def layer_norm(x: jax.Array, p: Params | None, eps: float) -> jax.Array:
    """LayerNorm over the last axis. x: [..., D]; p: {"scale": [D], "bias": [D]} or None."""
    x = x.astype(F32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    y = (x - mean) * jax.lax.rsqrt(var + eps)
    if p is not None:
        y = y * p["scale"].astype(F32) + p["bias"].astype(F32)
    return y


def linear(x: jax.Array, p: Params, dtype: DTypeLike = F32) -> jax.Array:
    """x: [..., in]; p: {"kernel": [in, out], "bias": [out] (optional)} -> [..., out] f32."""
    y = jnp.matmul(
        x.astype(dtype),
        p["kernel"].astype(dtype),
        precision=matmul_precision(dtype),
        preferred_element_type=F32,
    )
    if "bias" in p:
        y = y + p["bias"].astype(F32)
    return y


def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as torch nn.GELU(); the tanh approximation breaks parity."""
    return jax.nn.gelu(x, approximate=False)


def mlp(x: jax.Array, p: Params, dtype: DTypeLike = F32) -> jax.Array:
    """fc1 -> GELU -> fc2. x: [..., D] -> [..., out]."""
    return linear(gelu(linear(x, p["fc1"], dtype)), p["fc2"], dtype)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    key_mask: jax.Array | None = None,
    dtype: DTypeLike = F32,
    extra: Sequence[tuple[jax.Array, jax.Array, jax.Array]] = (),
) -> jax.Array:
    """Softmax attention with a named layout, over the tokens' own keys plus optional
    cached parts, normalised jointly.

    Cached parts come in head-major layouts that match the cache's memory order, so no
    transposed copy of a large history is made: keys [H, Dh, K] (contraction dim
    first, ready for q @ k) and values [H, K, Dh]. The parts are combined with one
    shared softmax (running max and sum), never concatenated.

    Args:
      q: [Tq, H, Dh] queries.
      k: [Tk, H, Dh] own keys.
      v: [Tk, H, Dh] own values.
      key_mask: [Tk] bool for the own keys (None = all valid).
      dtype: matmul dtype.
      extra: sequence of (keys [H, Dh, K], values [H, K, Dh], mask [K] bool) parts; a
        masked key contributes nothing.
    Returns:
      [Tq, H, Dh] float32. At least one key must be valid (the own keys always are).
    """
    scale = 1.0 / np.sqrt(q.shape[-1])
    prec = matmul_precision(dtype)
    qh = jnp.swapaxes(q, 0, 1).astype(dtype)  # [H, Tq, Dh] (small)
    parts = [
        (
            jnp.einsum("hqd,khd->hqk", qh, k.astype(dtype), precision=prec, preferred_element_type=F32),
            jnp.swapaxes(v, 0, 1),
            key_mask,
        )
    ]
    for k_t, v_h, mask in extra:
        logits = jnp.einsum("hqd,hdk->hqk", qh, k_t.astype(dtype), precision=prec, preferred_element_type=F32)
        parts.append((logits, v_h, mask))
    # [H, Tq, K_i] logits; a joint max keeps the exponentials bounded.
    parts = [
        (lg * scale if m is None else jnp.where(m[None, None, :], lg * scale, -jnp.inf), vv, m) for lg, vv, m in parts
    ]
    top = functools.reduce(jnp.maximum, [jnp.max(lg, axis=-1, keepdims=True) for lg, _, _ in parts])
    total, acc = 0.0, 0.0
    for lg, vv, _ in parts:
        w = jnp.exp(lg - top)
        total = total + jnp.sum(w, axis=-1, keepdims=True)
        acc = acc + jnp.einsum(
            "hqk,hkd->hqd", w.astype(dtype), vv.astype(dtype), precision=prec, preferred_element_type=F32
        )
    return jnp.swapaxes(acc / total, 0, 1)  # [Tq, H, Dh]


def split_heads(x: jax.Array, num_heads: int) -> jax.Array:
    """[T, H*Dh] -> [T, H, Dh]."""
    return x.reshape(x.shape[:-1] + (num_heads, x.shape[-1] // num_heads))


def qkv_heads(
    x: jax.Array, p: Params, num_heads: int, dtype: DTypeLike = F32
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The qkv projection of a block, split into heads. x: [T, D] -> 3 x [T, H, Dh]."""
    qkv = linear(x, p["qkv"], dtype)  # [T, 3D], torch order (3, H, Dh)
    q, k, v = jnp.split(qkv, 3, axis=-1)
    return split_heads(q, num_heads), split_heads(k, num_heads), split_heads(v, num_heads)


def conv2d(x: jax.Array, p: Params, stride: int = 1, padding: int = 0, dtype: DTypeLike = F32) -> jax.Array:
    """x: [H, W, Cin]; p: {"kernel": [kh, kw, Cin, Cout], "bias"?: [Cout]} -> [H', W', Cout]."""
    y = jax.lax.conv_general_dilated(
        x[None].astype(dtype),
        p["kernel"].astype(dtype),
        window_strides=(stride, stride),
        padding=((padding, padding), (padding, padding)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=matmul_precision(dtype),
        preferred_element_type=F32,
    )[0]
    if "bias" in p:
        y = y + p["bias"].astype(F32)
    return y


def conv_transpose_nonoverlap(x: jax.Array, p: Params, dtype: DTypeLike = F32) -> jax.Array:
    """ConvTranspose2d with kernel == stride and no padding (the DPT upsamplers).

    Each input pixel writes its own s x s output block, so the op is one einsum:
    out[s*i+a, s*j+b, o] = sum_c x[i, j, c] * W[c, a, b, o] + bias[o].

    x: [h, w, Cin]; p: {"kernel": [Cin, s, s, Cout], "bias": [Cout]} -> [s*h, s*w, Cout].
    """
    kernel = p["kernel"]
    s = kernel.shape[1]
    h, w, _ = x.shape
    y = jnp.einsum(
        "ijc,cabo->iajbo",
        x.astype(dtype),
        kernel.astype(dtype),
        precision=matmul_precision(dtype),
        preferred_element_type=F32,
    )
    return y.reshape(h * s, w * s, kernel.shape[-1]) + p["bias"].astype(F32)


def _align_corners_matrix(n_in, n_out):
    """[n_out, n_in] float32 weights of torch's bilinear resize with align_corners=True."""
    m = np.zeros((n_out, n_in), np.float32)
    scale = np.float32((n_in - 1) / (n_out - 1)) if n_out > 1 else np.float32(0)
    for i in range(n_out):
        src = np.float32(scale * np.float32(i))
        i0 = int(src)
        lam = np.float32(src - np.float32(i0))
        i1 = i0 + (1 if i0 < n_in - 1 else 0)
        m[i, i0] += np.float32(1) - lam
        m[i, i1] += lam
    return m


def resize_bilinear_align_corners(x: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """x: [h, w, C] -> [H, W, C], torch F.interpolate(bilinear, align_corners=True)."""
    h, w, _ = x.shape
    my = jnp.asarray(_align_corners_matrix(h, out_hw[0]))
    mx = jnp.asarray(_align_corners_matrix(w, out_hw[1]))
    y = jnp.einsum("Yy,yxc->Yxc", my, x.astype(F32), precision=_HIGHEST)
    return jnp.einsum("Xx,Yxc->YXc", mx, y, precision=_HIGHEST)


def as_bits(x: jax.Array) -> jax.Array:
    """On the CPU, a 16-bit float array's raw bits (uint16, same shape); anything else
    unchanged.

    Pure data movement (gathers, slot writes) on the K/V caches goes through these:
    XLA's CPU backend has no bfloat16 gather or dynamic-update-slice, so it converts the
    whole operand to float32 first, which for the full-size bfloat16 cache is 13 GB of
    temporaries (experiments/step_memory.py --largest); on integers it moves the bits as
    they are (the same values). Accelerators gather bfloat16 natively: left alone there.
    """
    if x.dtype.itemsize != 2 or x.dtype == jnp.uint16 or jax.default_backend() != "cpu":
        return x
    return jax.lax.bitcast_convert_type(x, jnp.uint16)


def from_bits(bits: jax.Array, dtype: DTypeLike) -> jax.Array:
    """Inverse of `as_bits` for an array of `dtype`."""
    dtype = jnp.dtype(dtype)
    return jax.lax.bitcast_convert_type(bits, dtype) if bits.dtype != dtype else bits
