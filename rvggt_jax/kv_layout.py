"""The layout of the stream's K/V cache, in one place: shapes, axis names, and the
flat-row arithmetic that reads selected slots with one gather.

    keys   k: [L, H, Dh, C, P]   (layer, head, head_dim, slot, token)
    values v: [L, H, C, P, Dh]   (layer, head, slot, token, head_dim)

An int8 cache ("int8" `cache_dtype`) also keeps a float32 scale per cached token and head,
for keys and values alike:

    k_scale, v_scale: [L, H, C, P]   (layer, head, slot, token)

the token's key (or value) vector over Dh is int8 times its scale (symmetric, max |x| ->
127). A scale row of (layer, head, slot) is indexed like a value row, so `v_rows` finds
both. Float caches have no scales (None).

Head-major with the slot axis after the head dim: the slots of one (layer, head, d)
are C contiguous rows of P keys, so gathering N slots gives q @ k's [H, Dh, N * P]
operand with no transpose, and the values' [H, N * P, Dh] likewise. The state
(`rvggt_jax.state`), the aggregator's per-frame rows, the history attention's gathers
and the cpu-flash kernel's wrapper all read this module; the C++ kernel
(`cpu_flash_kernel.h`) indexes the same layout.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

K_AXES = ("layer", "head", "head_dim", "slot", "token")
V_AXES = ("layer", "head", "slot", "token", "head_dim")
SCALE_AXES = ("layer", "head", "slot", "token")
K_SLOT_AXIS = K_AXES.index("slot")
V_SLOT_AXIS = V_AXES.index("slot")
SCALE_SLOT_AXIS = SCALE_AXES.index("slot")
INT8_MAX = 127.0


def is_quantised(dtype: DTypeLike) -> bool:
    """True for a cache dtype stored as integers with scales (int8)."""
    return jnp.issubdtype(jnp.dtype(dtype), jnp.integer)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def quantise(x: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """Symmetric int8 of x along `axis` (the head dim): (int8 x's shape, float32 scale
    of x's shape without `axis`); x = q * scale up to half a step. An all-zero vector
    gets scale 0 (and q 0). Differentiating through it is refused (see `_refuse_gradient`)."""
    x = x.astype(jnp.float32)
    top = jnp.max(jnp.abs(x), axis=axis)
    scale = top / INT8_MAX
    inverse = jnp.where(top > 0, INT8_MAX / jnp.where(top > 0, top, 1.0), 0.0)
    q = jnp.clip(jnp.round(x * jnp.expand_dims(inverse, axis)), -INT8_MAX, INT8_MAX).astype(jnp.int8)
    return q, scale


@quantise.defjvp
def _refuse_gradient(axis, primals, tangents):
    # Rounding has a zero derivative almost everywhere: jax would return a silently wrong
    # (zero) gradient through the cache, so any derivative through an int8 cache is an error.
    raise ValueError("an int8 K/V cache has no gradient (rounding); differentiate with cache_dtype float32 or bfloat16")


def dequantise(q: jax.Array, scale: jax.Array, axis: int) -> jax.Array:
    """float32 q * scale, the scale broadcast along `axis` (the one `quantise` reduced)."""
    return q.astype(jnp.float32) * jnp.expand_dims(scale, axis)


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

    @property
    def scale_shape(self) -> tuple[int, int, int, int]:
        return (self.layers, self.heads, self.slots, self.tokens)

    def empty(self, dtype: DTypeLike) -> tuple[jax.Array, jax.Array]:
        """Zero caches (k, v) of this layout."""
        return jnp.zeros(self.k_shape, dtype), jnp.zeros(self.v_shape, dtype)

    def empty_scales(self, dtype: DTypeLike) -> tuple[jax.Array | None, jax.Array | None]:
        """Zero scales (k_scale, v_scale) of a quantised cache; (None, None) for a float one."""
        if not is_quantised(dtype):
            return None, None
        return jnp.zeros(self.scale_shape, jnp.float32), jnp.zeros(self.scale_shape, jnp.float32)

    def flat_scale(self, scale: jax.Array) -> jax.Array:
        """A scale table as rows [L * H * C, P] (a free reshape); its rows are `v_rows`'."""
        return scale.reshape(-1, self.tokens)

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
