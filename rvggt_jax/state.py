"""The stream state: a pytree of fixed-shape arrays carried from frame to frame.

Its shapes depend only on the model config, the image size and the slot capacity C
chosen when it is made, never on how many frames have been streamed.
"""

import flax.struct
import jax.numpy as jnp

from rvggt_jax.config import CAMERA_ITERATIONS, ModelConfig
from rvggt_jax.spatial import SpatialMemory, init_memory

FREE = -1  # frame number of an empty slot


@flax.struct.dataclass
class StreamState:
    """Per-slot memory of the streamed history.

    Attributes:
      k: [L, H, Dh, C, P] per global layer, the cached keys of each slot in final form
        (k-norm and RoPE applied), kv dtype. Head-major, slot axis after the head dim:
        gathering slots yields the [H, Dh, N * P] operand of q @ k without a transpose.
      v: [L, H, C, P, Dh] cached values, kv dtype (a gather is [H, N * P, Dh]).
      frame_ids: int32 [C] frame number held by each slot, FREE (-1) if empty.
      tombstoned: bool [C] slot's frame was dropped by the memory bound or compression:
        never attended again, its metadata kept until the slot is reused.
      key_desc: float32 [C, H, Dh] layer-0 key descriptor of each slot (patch mean of the
        raw key, before k-norm and RoPE).
      cam_k: float32 [Lc, Hc, Dc, C, 4] camera-trunk keys: per block, slot and refinement
        iteration (the official streaming camera cache, bounded by the slots).
      cam_v: float32 [Lc, Hc, C, 4, Dc] camera-trunk values.
      num_frames: int32 [] frames streamed so far (the next frame's number).
      overflowed: bool [] True once a frame found no free slot (its K/V were not cached).
      memory: the pose-aware spatial memory of the slots (see `rvggt_jax.spatial`).
    """

    k: jnp.ndarray
    v: jnp.ndarray
    frame_ids: jnp.ndarray
    key_desc: jnp.ndarray
    cam_k: jnp.ndarray
    cam_v: jnp.ndarray
    num_frames: jnp.ndarray
    overflowed: jnp.ndarray
    tombstoned: jnp.ndarray
    memory: SpatialMemory

    @property
    def capacity(self) -> int:
        return self.frame_ids.shape[0]

    @property
    def stored(self):
        """bool [C] slots that hold a frame's record (tombstoned included)."""
        return self.frame_ids != FREE

    @property
    def live(self):
        """bool [C] slots whose frame can be attended."""
        return self.stored & ~self.tombstoned

    @property
    def free(self):
        """bool [C] slots a new frame may take (empty or tombstoned)."""
        return ~self.live

    @property
    def image_tokens(self) -> int:
        return self.k.shape[-1]


def init_state(cfg: ModelConfig, image_hw, capacity: int, kv_dtype=jnp.float32) -> StreamState:
    """An empty state for images of size image_hw = (H, W) with `capacity` history slots."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    cfg.check_image_size(*image_hw)
    p = cfg.tokens_per_frame(*image_hw)
    h, dh = cfg.num_heads, cfg.head_dim
    hc, dc, it = cfg.cam_heads, cfg.cam_head_dim, CAMERA_ITERATIONS
    return StreamState(
        k=jnp.zeros((cfg.depth, h, dh, capacity, p), kv_dtype),
        v=jnp.zeros((cfg.depth, h, capacity, p, dh), kv_dtype),
        frame_ids=jnp.full((capacity,), FREE, jnp.int32),
        key_desc=jnp.zeros((capacity, cfg.num_heads, cfg.head_dim), jnp.float32),
        cam_k=jnp.zeros((cfg.cam_trunk_depth, hc, dc, capacity, it), jnp.float32),
        cam_v=jnp.zeros((cfg.cam_trunk_depth, hc, capacity, it, dc), jnp.float32),
        num_frames=jnp.zeros((), jnp.int32),
        overflowed=jnp.zeros((), bool),
        tombstoned=jnp.zeros((capacity,), bool),
        memory=init_memory(capacity),
    )
