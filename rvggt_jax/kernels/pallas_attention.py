"""Pallas kernels for the history attention: one query frame over a key sequence of
which only the first `length` keys are real (the frame's own keys, then its valid
history frames, compacted to the front; the rest is padding).

  flash_gpu: a flash-attention kernel of our own for NVIDIA GPUs (Pallas' Triton
    backend): per (head, query block), an online softmax over key blocks whose trip
    count is cdiv(length, block_k), so padding costs nothing.
  splash_tpu: JAX's Pallas splash-attention kernel for TPUs, with segment ids marking
    the padded keys (a padded block is still computed; it adds exact zeros).

Both run on the CPU in Pallas interpret mode (`interpret=True`): that is how the tests
check them against the official fixtures where neither chip is present.
"""

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

TPU_BLOCK = 128  # splash's block sizes must be multiples of 128 on the TPU's lanes


def _pad_to(x: jax.Array, axis: int, multiple: int) -> jax.Array:
    extra = -x.shape[axis] % multiple
    if not extra:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    return jnp.pad(x, widths)


def _flash_kernel(length_ref, q_ref, k_ref, v_ref, o_ref, *, block_k: int):
    """One (head, query block): q_ref [bq, Dh] (pre-scaled), k_ref/v_ref [Lk, Dh] (the
    head's whole padded key sequence), length_ref [1] int32 real keys; o_ref [bq, Dh]."""
    f32 = jnp.float32
    q = q_ref[...]
    bq, dh = q.shape
    length = length_ref[0]

    def block(j, carry):
        top, total, acc = carry
        start = j * block_k
        k = k_ref[pl.ds(start, block_k), :]
        v = v_ref[pl.ds(start, block_k), :]
        s = jnp.dot(q, k.T, preferred_element_type=f32)  # [bq, bk]
        real = start + jax.lax.broadcasted_iota(jnp.int32, (bq, block_k), 1) < length
        s = jnp.where(real, s, -jnp.inf)
        new_top = jnp.maximum(top, jnp.max(s, axis=1))
        fix = jnp.exp(top - new_top)
        w = jnp.exp(s - new_top[:, None])
        total = total * fix + jnp.sum(w, axis=1)
        acc = acc * fix[:, None] + jnp.dot(w.astype(v.dtype), v, preferred_element_type=f32)
        return new_top, total, acc

    # The first block holds the frame's own keys, all real: the running max is finite
    # from the first step on, so exp(-inf - max) = 0 for every masked key.
    init = (jnp.full((bq,), -jnp.inf, f32), jnp.zeros((bq,), f32), jnp.zeros((bq, dh), f32))
    # (A ceiling division in lax: Triton's lowering takes `lax.div` of traced integers.)
    _, total, acc = jax.lax.fori_loop(0, jax.lax.div(length + block_k - 1, block_k), block, init)
    o_ref[...] = (acc / total[:, None]).astype(o_ref.dtype)


def flash_gpu(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    length: jax.Array,
    *,
    block_q: int = 64,
    block_k: int = 64,
    interpret: bool = False,
) -> jax.Array:
    """Softmax attention over the first `length` keys.

    Args:
      q: [H, Lq, Dh] queries, already scaled by 1/sqrt(Dh).
      k, v: [H, Lk, Dh] keys and values; entries from `length` on are ignored.
      length: int32 [] real keys (at least 1, at most Lk).
      block_q, block_k: tile sizes (powers of two for Triton).
    Returns:
      [H, Lq, Dh] float32.
    """
    h, lq, dh = q.shape
    q, k, v = _pad_to(q, 1, block_q), _pad_to(k, 1, block_k), _pad_to(v, 1, block_k)
    lk = k.shape[1]
    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt

        params = {"compiler_params": plt.CompilerParams(num_warps=4, num_stages=2)}
    out = pl.pallas_call(
        functools.partial(_flash_kernel, block_k=block_k),
        grid=(h, q.shape[1] // block_q),
        in_specs=[
            pl.BlockSpec((1,), lambda i, j: (0,)),
            pl.BlockSpec((None, block_q, dh), lambda i, j: (i, j, 0)),
            pl.BlockSpec((None, lk, dh), lambda i, j: (i, 0, 0)),
            pl.BlockSpec((None, lk, dh), lambda i, j: (i, 0, 0)),
        ],
        out_specs=pl.BlockSpec((None, block_q, dh), lambda i, j: (i, j, 0)),
        out_shape=jax.ShapeDtypeStruct((h, q.shape[1], dh), jnp.float32),
        interpret=interpret,
        name="rvggt_history_flash",
        **params,
    )(jnp.reshape(length, (1,)).astype(jnp.int32), q, k, v)
    return out[:, :lq]


def splash_tpu(q: jax.Array, k: jax.Array, v: jax.Array, length: jax.Array, *, interpret: bool = False) -> jax.Array:
    """`flash_gpu`'s contract on JAX's splash-attention kernel (TPU): the keys from
    `length` on get segment id 1, every query and real key segment id 0."""
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as splash
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as masks

    h, lq, dh = q.shape
    q, k, v = _pad_to(q, 1, TPU_BLOCK), _pad_to(k, 1, TPU_BLOCK), _pad_to(v, 1, TPU_BLOCK)
    lq_pad, lk = q.shape[1], k.shape[1]
    mask = masks.MultiHeadMask([masks.FullMask((lq_pad, lk)) for _ in range(h)])
    sizes = splash.BlockSizes(block_q=TPU_BLOCK, block_kv=TPU_BLOCK, block_kv_compute=TPU_BLOCK)
    kernel = splash.make_splash_mha(mask, head_shards=1, q_seq_shards=1, block_sizes=sizes, interpret=interpret)
    segments = splash.SegmentIds(q=jnp.zeros((lq_pad,), jnp.int32), kv=(jnp.arange(lk) >= length).astype(jnp.int32))
    return kernel(q, k, v, segment_ids=segments)[:, :lq].astype(jnp.float32)
