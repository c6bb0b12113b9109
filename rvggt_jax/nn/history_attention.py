"""Attention of a global block over the selected history frames plus the frame itself.

This is the one place where the history of a stream meets the network: a global block
hands its projections and a `History` (the cached K/V buffers and which slots to read)
to `attend_history`, which returns the attended values. Backends that compute the same
thing differently (blocked, fused kernels) plug in here and nowhere else.
"""

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from rvggt_jax.nn import layers
from rvggt_jax.nn.block import AttentionInputs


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
    qkv: AttentionInputs, history: History, layer: int | jax.Array, dtype: DTypeLike = jnp.float32
) -> jax.Array:
    """[P, H, Dh] float32: softmax attention of the frame's queries over its own keys and
    the selected history of global layer `layer` (int32 []), normalised jointly.

    The reference ("xla") form: the history's logits are materialised.
    """
    return layers.attention(qkv.q, qkv.k, qkv.v, None, dtype, extra=[gather_layer(history, layer)])
