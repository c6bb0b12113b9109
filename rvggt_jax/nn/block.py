"""The pre-norm transformer block used by DINOv2, the aggregator and the camera trunk.

x <- x + ls1 * proj(Attn(LN1(x)));  x <- x + ls2 * fc2(GELU(fc1(LN2(x)))).
Aggregator blocks add per-head q/k LayerNorm (eps 1e-5) and 2D RoPE after it.

Three uses, three names: `self_block` (DINOv2: own tokens, a backend's attention),
`cached_block` (the camera trunk: own tokens plus cached parts), and the two phases
`attention_inputs` / `attention_output` that the aggregator calls around its own
attention (it reads the projections for retrieval and attends to the stream's history
in between).
"""

from collections.abc import Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from rvggt_jax.nn import layers
from rvggt_jax.nn.rope import apply_rope
from rvggt_jax.params import Params

QK_NORM_EPS = 1e-5


@flax.struct.dataclass
class AttentionInputs:
    """The projections of a block's tokens, every field [T, H, Dh] float32.

    Attributes:
      q, k: final queries and keys (q/k-normed and rotated).
      v: values.
      q_normed: queries after q-norm, before RoPE (the retrieval query descriptor's source).
      k_raw: keys straight from the qkv projection, before k-norm and RoPE (what the
        official code caches and describes frames by).
    """

    q: jax.Array
    k: jax.Array
    v: jax.Array
    q_normed: jax.Array
    k_raw: jax.Array


def attention_inputs(
    x: jax.Array,
    p: Params,
    *,
    num_heads: int,
    ln_eps: float,
    dtype: DTypeLike = jnp.float32,
    rope: tuple[jax.Array, jax.Array] | None = None,
) -> AttentionInputs:
    """Phase 1: LN1 and the q/k/v projections of the current tokens.

    Args:
      x: [T, D] current tokens (float32 residual stream).
      p: block params {norm1, attn: {qkv, proj, q_norm?, k_norm?}, ls1, norm2, mlp, ls2}.
      num_heads: attention heads.
      ln_eps: eps of norm1/norm2 (1e-6 in DINOv2, 1e-5 elsewhere).
      dtype: matmul dtype.
      rope: optional (cos, sin) tables [T, Dh] applied to q and k after q/k-norm.
    """
    h = layers.layer_norm(x, p["norm1"], ln_eps)
    q, k_raw, v = layers.qkv_heads(h, p["attn"], num_heads, dtype)
    if "q_norm" in p["attn"]:
        q = layers.layer_norm(q, p["attn"]["q_norm"], QK_NORM_EPS)
        k = layers.layer_norm(k_raw, p["attn"]["k_norm"], QK_NORM_EPS)
    else:
        k = k_raw
    q_normed = q
    if rope is not None:
        q = apply_rope(q, *rope)
        k = apply_rope(k, *rope)
    return AttentionInputs(q=q, k=k, v=v, q_normed=q_normed, k_raw=k_raw)


def attention_output(
    x: jax.Array, p: Params, attended: jax.Array, *, ln_eps: float, dtype: DTypeLike = jnp.float32
) -> jax.Array:
    """Phase 2: projection of the attended values, residuals and MLP.

    Args:
      x: [T, D] the block input.
      p: block params.
      attended: [T, H, Dh] the attention result for the block's queries.
      ln_eps: eps of norm2.
      dtype: matmul dtype.
    Returns:
      [T, D] block output.
    """
    a = layers.linear(attended.reshape(x.shape[0], -1), p["attn"]["proj"], dtype)
    x = x + p["ls1"].astype(jnp.float32) * a
    h = layers.layer_norm(x, p["norm2"], ln_eps)
    return x + p["ls2"].astype(jnp.float32) * layers.mlp(h, p["mlp"], dtype)


def self_block(
    x: jax.Array,
    p: Params,
    *,
    num_heads: int,
    ln_eps: float,
    attend: Callable[[AttentionInputs], jax.Array],
    dtype: DTypeLike = jnp.float32,
) -> jax.Array:
    """[T, D]: the whole block over its own tokens x [T, D] only (DINOv2's blocks), the
    attention computed by `attend` (a backend of `history_attention.attend_frame`:
    AttentionInputs -> [T, H, Dh])."""
    qkv = attention_inputs(x, p, num_heads=num_heads, ln_eps=ln_eps, dtype=dtype)
    return attention_output(x, p, attend(qkv), ln_eps=ln_eps, dtype=dtype)


def cached_block(
    x: jax.Array,
    p: Params,
    *,
    num_heads: int,
    ln_eps: float,
    cached: Sequence[tuple[jax.Array, jax.Array, jax.Array]],
    dtype: DTypeLike = jnp.float32,
) -> tuple[jax.Array, AttentionInputs]:
    """The whole block over its own tokens x [T, D] and cached parts (the camera trunk):
    each part is keys [H, Dh, K] in final form, values [H, K, Dh] and a mask [K] bool
    (`layers.attention`'s `extra`), normalised jointly with the own keys.
    Returns (x_out [T, D], the block's `AttentionInputs`, whose k/v the caller caches)."""
    qkv = attention_inputs(x, p, num_heads=num_heads, ln_eps=ln_eps, dtype=dtype)
    attended = layers.attention(qkv.q, qkv.k, qkv.v, None, dtype, extra=cached)
    return attention_output(x, p, attended, ln_eps=ln_eps, dtype=dtype), qkv
