"""The layout of the stream's K/V cache, in one place: shapes, axis names, and the
flat-row arithmetic that reads selected slots with one gather.

    keys   k: [L, H, Dh, C, P]   (layer, head, head_dim, slot, token)
    values v: [L, H, C, P, Dh]   (layer, head, slot, token, head_dim)

Head-major with the slot axis after the head dim: the slots of one (layer, head, d)
are C contiguous rows of P keys, so gathering N slots gives q @ k's [H, Dh, N * P]
operand with no transpose, and the values' [H, N * P, Dh] likewise. The state
(`rvggt_jax.state`), the aggregator's per-frame rows, the history attention's gathers
and the cpu-flash kernel's wrapper all read this module; the C++ kernel
(`cpu_flash_kernel.h`) indexes the same layout.
"""

import dataclasses

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

K_AXES = ("layer", "head", "head_dim", "slot", "token")
V_AXES = ("layer", "head", "slot", "token", "head_dim")
K_SLOT_AXIS = K_AXES.index("slot")
V_SLOT_AXIS = V_AXES.index("slot")


@dataclasses.dataclass(frozen=True)
class KVLayout:
    """The cache's sizes: L global layers, H heads, Dh head dim, C slots, P tokens a frame."""

    layers: int
    heads: int
    head_dim: int
    slots: int
    tokens: int

    @classmethod
    def of(cls, k: jax.Array) -> "KVLayout":
        """The layout of a key cache k [L, H, Dh, C, P]."""
        L, H, Dh, C, P = k.shape
        return cls(L, H, Dh, C, P)

    @property
    def k_shape(self) -> tuple[int, int, int, int, int]:
        return (self.layers, self.heads, self.head_dim, self.slots, self.tokens)

    @property
    def v_shape(self) -> tuple[int, int, int, int, int]:
        return (self.layers, self.heads, self.slots, self.tokens, self.head_dim)

    def empty(self, dtype: DTypeLike) -> tuple[jax.Array, jax.Array]:
        """Zero caches (k, v) of this layout."""
        return jnp.zeros(self.k_shape, dtype), jnp.zeros(self.v_shape, dtype)

    # ---- one gather per buffer: the caches viewed as 2-D row tables ----------------
    def flat_k(self, k: jax.Array) -> jax.Array:
        """k as rows [L * H * Dh * C, P] (a free reshape)."""
        return k.reshape(-1, self.tokens)

    def flat_v(self, v: jax.Array) -> jax.Array:
        """v as rows [L * H * C, P * Dh] (a free reshape)."""
        return v.reshape(-1, self.tokens * self.head_dim)

    def k_rows(self, layer: int | jax.Array, slots: jax.Array) -> jax.Array:
        """int32 [H * Dh, N]: the rows of `flat_k` holding `slots` [N] of `layer`; a gather
        of them reshaped to [H, Dh, N * P] is those frames' keys."""
        base = (layer * self.heads * self.head_dim + jnp.arange(self.heads * self.head_dim))[:, None]
        return base * self.slots + slots[None, :]

    def v_rows(self, layer: int | jax.Array, slots: jax.Array) -> jax.Array:
        """int32 [H, N]: the rows of `flat_v` holding `slots` [N] of `layer`; a gather of
        them reshaped to [H, N * P, Dh] is those frames' values."""
        base = (layer * self.heads + jnp.arange(self.heads))[:, None]
        return base * self.slots + slots[None, :]


def frame_rows(k: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One frame's keys and values [P, H, Dh] in the cache's per-slot form: keys
    [H, Dh, P] and values [H, P, Dh] (a slot of one layer)."""
    return jnp.transpose(k, (1, 2, 0)), jnp.swapaxes(v, 0, 1)
