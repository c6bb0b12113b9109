"""2D rotary position embedding of the aggregator blocks (official `layers/rope.py`).

Positions are static per image size, so the cos/sin tables are NumPy constants built
at trace time, in float32 as the official code builds them under autocast.
"""

import jax
import jax.numpy as jnp
import numpy as np

ROPE_BASE = 100.0


def token_positions(h: int, w: int, num_special: int) -> np.ndarray:
    """[P, 2] int (y, x) per token: specials at (0, 0), patches at (y+1, x+1), row-major."""
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    patches = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 1
    return np.concatenate([np.zeros((num_special, 2), np.int64), patches], axis=0)


def rope_tables(positions: np.ndarray, head_dim: int) -> tuple[jax.Array, jax.Array]:
    """cos, sin tables [P, head_dim] for the given [P, 2] positions.

    The first half of head_dim is rotated by y, the second by x; each half uses
    inv_freq_j = base^(-2j/half) duplicated as [theta, theta] (rotate-half convention).
    """
    half = head_dim // 2
    inv_freq = (1.0 / (ROPE_BASE ** (np.arange(0, half, 2, dtype=np.float32) / np.float32(half)))).astype(np.float32)
    tables = []
    for axis in (0, 1):
        angles = positions[:, axis].astype(np.float32)[:, None] * inv_freq[None, :]
        angles = np.concatenate([angles, angles], axis=-1).astype(np.float32)
        tables.append((np.cos(angles), np.sin(angles)))
    cos = np.concatenate([tables[0][0], tables[1][0]], axis=-1)
    sin = np.concatenate([tables[0][1], tables[1][1]], axis=-1)
    return cos.astype(np.float32), sin.astype(np.float32)


def _rotate_half(x):
    half = x.shape[-1] // 2
    return jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x: [P, H, Dh]; cos, sin: [P, Dh] -> [P, H, Dh]. Applied per half (y then x)."""
    half = x.shape[-1] // 2
    c = jnp.asarray(cos)[:, None, :]
    s = jnp.asarray(sin)[:, None, :]
    parts = []
    for lo in (0, half):
        xs = x[..., lo : lo + half]
        parts.append(xs * c[..., lo : lo + half] + _rotate_half(xs) * s[..., lo : lo + half])
    return jnp.concatenate(parts, axis=-1)
