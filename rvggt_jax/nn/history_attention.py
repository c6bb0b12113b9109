"""Attention of a global block over the selected history frames plus the frame itself.

This is the one place where the history of a stream meets the network: a global block
hands its projections and a `History` (the cached K/V buffers and which slots to read)
to `attend_history`, which returns the attended values. Backends that compute the same
thing differently (blocked, fused kernels) plug in here and nowhere else.
"""

from typing import Literal, get_args

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from rvggt_jax.nn import layers
from rvggt_jax.nn.block import AttentionInputs

Backend = Literal["xla", "blocked"]
BACKENDS: tuple[str, ...] = get_args(Backend)


def resolve_backend(name: str, platform: str | None = None) -> Backend:
    """The backend `name` stands for; an explicit name is checked, never replaced.

    "auto" is the measured best for the platform: "xla" everywhere so far. On the 2-core
    CPU "blocked" was slower (BENCHMARKS.md: tiny config 7.5-12.2 vs 6.7-6.8 ms/frame,
    mid at 196x266 362 vs 331 ms/frame): one history frame per loop step is too little
    work per iteration there. No fused accelerator kernel exists yet.
    """
    if name == "auto":
        del platform  # every platform resolves to the same backend until one measures better
        return "xla"
    if name not in BACKENDS:
        raise ValueError(f"attention must be auto or one of {BACKENDS}, got {name!r}")
    return name


@flax.struct.dataclass
class History:
    """The cached frames one streamed frame attends to.

    Attributes:
      k: [L, H, Dh, C, P] cached keys of every slot and global layer (final form:
        k-norm and RoPE applied), head-major with the slot axis after the head dim.
      v: [L, H, C, P, Dh] cached values.
      slots: int32 [N] the slots to attend, chosen once per frame (ascending frame order).
      valid: bool [N] False for padding entries of `slots`, which contribute nothing.
    """

    k: jax.Array
    v: jax.Array
    slots: jax.Array
    valid: jax.Array


def gather_layer(history: History, layer: int | jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The selected slots' K/V of one global layer: keys [H, Dh, N * P], values
    [H, N * P, Dh] and the key mask [N * P].

    One gather per buffer straight from the flattened rows, so only the N selected
    frames of this layer are read (slicing the layer first would copy all C slots).
    """
    L, H, Dh, C, P = history.k.shape
    n = history.slots.shape[0]
    k_rows = (layer * H * Dh + jnp.arange(H * Dh))[:, None] * C + history.slots[None, :]  # [H*Dh, N]
    k_hist = jnp.take(history.k.reshape(-1, P), k_rows, axis=0, mode="clip").reshape(H, Dh, n * P)
    v_rows = (layer * H + jnp.arange(H))[:, None] * C + history.slots[None, :]  # [H, N]
    v_hist = jnp.take(history.v.reshape(-1, P * Dh), v_rows, axis=0, mode="clip").reshape(H, n * P, Dh)
    return k_hist, v_hist, jnp.repeat(history.valid, P)


def attend_history(
    qkv: AttentionInputs,
    history: History,
    layer: int | jax.Array,
    dtype: DTypeLike = jnp.float32,
    backend: Backend = "xla",
) -> jax.Array:
    """[P, H, Dh] float32: softmax attention of the frame's queries over its own keys and
    the selected history of global layer `layer` (int32 []), normalised jointly.

    Backends (same result up to float summation order):
      "xla": the reference form; the history's logits [H, P, N * P] are materialised.
      "blocked": online softmax over one history frame at a time (running max and sum),
        a loop whose trip count is the number of valid selected frames: padded entries
        and empty slots cost nothing, and no buffer grows with N.
    """
    if backend == "xla":
        return layers.attention(qkv.q, qkv.k, qkv.v, None, dtype, extra=[gather_layer(history, layer)])
    if backend == "blocked":
        return _blocked(qkv, history, layer, dtype)
    raise ValueError(f"unknown attention backend {backend!r}")


def _blocked(qkv: AttentionInputs, history: History, layer, dtype) -> jax.Array:
    L, H, Dh, C, P = history.k.shape
    prec = layers.matmul_precision(dtype)
    f32 = jnp.float32
    qh = jnp.swapaxes(qkv.q, 0, 1).astype(dtype)  # [H, P, Dh]
    scale = np.float32(1.0 / np.sqrt(Dh))
    # The frame's own keys open the running softmax (they are always valid).
    logits = jnp.einsum("hqd,khd->hqk", qh, qkv.k.astype(dtype), precision=prec, preferred_element_type=f32) * scale
    top = jnp.max(logits, axis=-1, keepdims=True)  # [H, P, 1]
    w = jnp.exp(logits - top)
    total = jnp.sum(w, axis=-1, keepdims=True)
    acc = jnp.einsum("hqk,khd->hqd", w.astype(dtype), qkv.v.astype(dtype), precision=prec, preferred_element_type=f32)
    # `select_history` puts the valid entries first (ascending frame order), so the
    # valid ones are exactly slots[:count].
    count = jnp.sum(history.valid.astype(jnp.int32))

    def frame(i, carry):
        top, total, acc = carry
        slot = history.slots[i]
        k = jax.lax.dynamic_slice(history.k, (layer, 0, 0, slot, 0), (1, H, Dh, 1, P)).reshape(H, Dh, P)
        v = jax.lax.dynamic_slice(history.v, (layer, 0, slot, 0, 0), (1, H, 1, P, Dh)).reshape(H, P, Dh)
        lg = jnp.einsum("hqd,hdk->hqk", qh, k.astype(dtype), precision=prec, preferred_element_type=f32) * scale
        new_top = jnp.maximum(top, jnp.max(lg, axis=-1, keepdims=True))
        fix = jnp.exp(top - new_top)
        w = jnp.exp(lg - new_top)
        total = total * fix + jnp.sum(w, axis=-1, keepdims=True)
        acc = acc * fix + jnp.einsum(
            "hqk,hkd->hqd", w.astype(dtype), v.astype(dtype), precision=prec, preferred_element_type=f32
        )
        return new_top, total, acc

    top, total, acc = jax.lax.fori_loop(0, count, frame, (top, total, acc))
    return jnp.swapaxes(acc / total, 0, 1)  # [P, H, Dh]
