"""The pre-norm transformer block used by DINOv2, the aggregator and the camera trunk.

x <- x + ls1 * proj(Attn(LN1(x)));  x <- x + ls2 * fc2(GELU(fc1(LN2(x)))).
Aggregator blocks add per-head q/k LayerNorm (eps 1e-5) and 2D RoPE after it.

The block is split in phases so that a caller can look at the projections (the
retrieval descriptors) and choose how the attention itself is computed (the global
blocks' history attention) before the block finishes.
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


def block(
    x: jax.Array,
    p: Params,
    *,
    num_heads: int,
    ln_eps: float,
    dtype: DTypeLike = jnp.float32,
    rope: tuple[jax.Array, jax.Array] | None = None,
    history: Sequence[tuple[jax.Array, jax.Array, jax.Array]] = (),
    attend: Callable[[AttentionInputs], jax.Array] | None = None,
) -> tuple[jax.Array, AttentionInputs]:
    """The whole block, attending to its own tokens plus optional cached parts.

    Args:
      x: [T, D] tokens.
      history: sequence of cached parts (keys [H, Dh, K] in final form, values
        [H, K, Dh], mask [K] bool), see `layers.attention`.
      attend: another computation of the attention over the own keys only (a backend of
        `history_attention.attend_frame`: AttentionInputs -> [T, H, Dh]); with no history.
    Returns:
      (x_out [T, D], the block's `AttentionInputs`).
    """
    qkv = attention_inputs(x, p, num_heads=num_heads, ln_eps=ln_eps, dtype=dtype, rope=rope)
    if attend is not None and history:
        raise ValueError("a block with history attends through layers.attention")
    attended = attend(qkv) if attend else layers.attention(qkv.q, qkv.k, qkv.v, None, dtype, extra=history)
    return attention_output(x, p, attended, ln_eps=ln_eps, dtype=dtype), qkv
