"""The stream state: a pytree of fixed-shape arrays carried from frame to frame, and the
only functions that write it.

Its shapes depend only on the model config, the image size and the slot capacity C
chosen when it is made, never on how many frames have been streamed. Every per-slot
write (K/V rows, camera cache, frame number, descriptor, pose record, tombstones)
happens in `write_frame`; `make_room` is the bounded mode's eviction and `unless_padding`
undoes a padding frame.
"""

import dataclasses
import functools
import operator

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from rvggt_jax.config import CAMERA_ITERATIONS, ModelConfig
from rvggt_jax.kv_layout import K_SLOT_AXIS, SCALE_SLOT_AXIS, V_SLOT_AXIS, KVLayout, quantise
from rvggt_jax.nn.history_attention import History
from rvggt_jax.nn.layers import as_bits, from_bits
from rvggt_jax.shapes import Array, Bool, Float, Int, Shaped
from rvggt_jax.spatial import (
    SpatialConfig,
    SpatialMemory,
    evict_for_space,
    init_memory,
    record_pose,
    scheduled_compression,
)

FREE = -1  # frame number of an empty slot
# Marks the per-slot buffers written only through `_write_slot` (a padding frame's slot
# index C writes nothing there); every other field is put back after a padding frame.
SLOT_BUFFER = "slot_buffer"


@flax.struct.dataclass
class StreamState:
    """Per-slot memory of the streamed history.

    Attributes:
      k: [L, H, Dh, C, P] per global layer, the cached keys of each slot in final form
        (k-norm and RoPE applied), in the cache dtype (float32, bfloat16 or int8); the
        layout is `rvggt_jax.kv_layout`'s.
      v: [L, H, C, P, Dh] cached values, cache dtype.
      frame_ids: int32 [C] frame number held by each slot, FREE (-1) if empty.
      key_desc: float32 [C, H, Dh] layer-0 key descriptor of each slot (patch mean of the
        raw key, before k-norm and RoPE).
      cam_k: float32 [Lc, Hc, Dc, C, 4] camera-trunk keys: per block, slot and refinement
        iteration (the official streaming camera cache, bounded by the slots).
      cam_v: float32 [Lc, Hc, C, 4, Dc] camera-trunk values.
      num_frames: int32 [] frames streamed so far (the next frame's number).
      overflowed: bool [] True once a frame found no free slot (its K/V were not cached).
      tombstoned: bool [C] slot's frame was dropped by the memory bound or compression:
        never attended again, its metadata kept until the slot is reused.
      memory: the pose-aware spatial memory of the slots (see `rvggt_jax.spatial`).
      k_scale, v_scale: float32 [L, H, C, P] an int8 cache's scale per token and head
        (`kv_layout.quantise`); None for a float cache.
      image_hw: (H, W) static: the frame size the state was made for (its RoPE grid).
    """

    k: Shaped[Array, "layers heads head_dim slots tokens"] = flax.struct.field(metadata={SLOT_BUFFER: True})
    v: Shaped[Array, "layers heads slots tokens head_dim"] = flax.struct.field(metadata={SLOT_BUFFER: True})
    frame_ids: Int[Array, " slots"]
    key_desc: Float[Array, "slots heads head_dim"]
    cam_k: Float[Array, "cam_layers cam_heads cam_dim slots iterations"] = flax.struct.field(
        metadata={SLOT_BUFFER: True}
    )
    cam_v: Float[Array, "cam_layers cam_heads slots iterations cam_dim"] = flax.struct.field(
        metadata={SLOT_BUFFER: True}
    )
    num_frames: Int[Array, ""]
    overflowed: Bool[Array, ""]
    tombstoned: Bool[Array, " slots"]
    memory: SpatialMemory
    k_scale: Float[Array, "layers heads slots tokens"] | None = flax.struct.field(
        default=None, metadata={SLOT_BUFFER: True}
    )
    v_scale: Float[Array, "layers heads slots tokens"] | None = flax.struct.field(
        default=None, metadata={SLOT_BUFFER: True}
    )
    image_hw: tuple[int, int] = flax.struct.field(pytree_node=False, default=(0, 0))

    @property
    def capacity(self) -> int:
        return self.frame_ids.shape[-1]

    @property
    def stored(self) -> jax.Array:
        """bool [C] slots that hold a frame's record (tombstoned included)."""
        return self.frame_ids != FREE

    @property
    def live(self) -> jax.Array:
        """bool [C] slots whose frame can be attended."""
        return self.stored & ~self.tombstoned

    @property
    def free(self) -> jax.Array:
        """bool [C] slots a new frame may take (empty or tombstoned)."""
        return ~self.live

    @property
    def nbytes(self) -> int:
        return sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(self))

    def history(self, slots: jax.Array, valid: jax.Array) -> History:
        """The aggregator's view of the selected slots (slots int32 [N], valid bool [N])."""
        return History(k=self.k, v=self.v, slots=slots, valid=valid, k_scale=self.k_scale, v_scale=self.v_scale)

    def camera_history(self, slot: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The camera head's cache: keys [Lc, Hc, Dc, C*4], values [Lc, Hc, C*4, Dc] and the
        mask [C*4] of every stored slot except `slot` (the one being written).

        The official camera cache is never pruned: it sees every stored frame,
        tombstoned ones included, until their slot is reused.
        """
        lc, hc, dc, c, it = self.cam_k.shape
        keys = self.cam_k.reshape(lc, hc, dc, c * it)  # free reshapes: slot-major entries
        values = self.cam_v.reshape(lc, hc, c * it, dc)
        mask = jnp.repeat(self.stored & (jnp.arange(c) != slot), it)
        return keys, values, mask


@flax.struct.dataclass
class FrameRecord:
    """What one frame leaves in its slot.

    Attributes:
      k_rows: [L, H, Dh, P] keys of every global layer (kv layout), float (the cache's
        dtype is applied, or the rows quantised, as they are written).
      v_rows: [L, H, P, Dh] values.
      key_desc: float32 [H, Dh] layer-0 key descriptor.
      cam_k, cam_v: float32 [Lc, 4, Hc, Dc] camera-trunk entries per block and iteration.
      pose_enc: float32 [9] predicted pose (recorded in the spatial memory).
    """

    k_rows: jax.Array
    v_rows: jax.Array
    key_desc: jax.Array
    cam_k: jax.Array
    cam_v: jax.Array
    pose_enc: jax.Array


def init_state(
    cfg: ModelConfig, image_hw: tuple[int, int], capacity: int, kv_dtype: DTypeLike = jnp.float32
) -> StreamState:
    """An empty state for images of size image_hw = (H, W) with `capacity` history slots,
    its K/V cache stored in `kv_dtype` (float32, bfloat16, or int8 with scales)."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    cfg.check_image_size(*image_hw)
    image_hw = (operator.index(image_hw[0]), operator.index(image_hw[1]))
    layout = KVLayout(cfg.depth, cfg.num_heads, cfg.head_dim, operator.index(capacity), cfg.tokens_per_frame(*image_hw))
    camera = (cfg.cam_trunk_depth, cfg.cam_heads, cfg.cam_head_dim)
    return _empty_state(layout, camera, image_hw, kv_dtype)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _empty_state(
    layout: KVLayout, camera: tuple[int, int, int], image_hw: tuple[int, int], kv_dtype: DTypeLike
) -> StreamState:
    """`init_state`'s arrays as one program (eagerly, each zeros would compile one of its
    own); `camera` is the camera head's (trunk depth, heads, head dim)."""
    capacity, num_heads, head_dim = layout.slots, layout.heads, layout.head_dim
    k, v = layout.empty(kv_dtype)
    k_scale, v_scale = layout.empty_scales(kv_dtype)
    (trunk, hc, dc), it = camera, CAMERA_ITERATIONS
    return StreamState(
        k=k,
        v=v,
        frame_ids=jnp.full((capacity,), FREE, jnp.int32),
        key_desc=jnp.zeros((capacity, num_heads, head_dim), jnp.float32),
        cam_k=jnp.zeros((trunk, hc, dc, capacity, it), jnp.float32),
        cam_v=jnp.zeros((trunk, hc, capacity, it, dc), jnp.float32),
        num_frames=jnp.zeros((), jnp.int32),
        overflowed=jnp.zeros((), bool),
        tombstoned=jnp.zeros((capacity,), bool),
        memory=init_memory(capacity),
        k_scale=k_scale,
        v_scale=v_scale,
        image_hw=image_hw,
    )


def _write_slot(buf, slot, rows, axis):
    """buf with `rows` written at index `slot` of `axis`, in place; a slot >= the axis
    size writes nothing. rows has buf's shape without `axis`."""
    c = buf.shape[axis]
    ok = slot < c
    slot = jnp.minimum(slot, c - 1)
    bits = as_bits(buf)  # raw bits: no float32 copy of a bfloat16 cache on the CPU
    old = jax.lax.dynamic_slice_in_dim(bits, slot, 1, axis=axis)
    new = jnp.where(ok, jnp.expand_dims(as_bits(rows.astype(buf.dtype)), axis), old)
    return from_bits(jax.lax.dynamic_update_slice_in_dim(bits, new, slot, axis=axis), buf.dtype)


def next_slot(state: StreamState) -> jax.Array:
    """int32 []: the first empty slot, else the tombstoned slot of the oldest frame,
    else C (an out-of-range index that writes nothing)."""
    empty = state.frame_ids == FREE
    key = jnp.where(empty, -1, jnp.where(state.tombstoned, state.frame_ids, 2**30))
    best = jnp.argmin(key)
    return jnp.where(state.free.any(), best, state.capacity).astype(jnp.int32)


def make_room(state: StreamState, spatial: SpatialConfig, anchor: int) -> StreamState:
    """Bounded mode: when every slot is live, tombstone frames to free at least one
    (region thinning, else the oldest non-anchor frame of the most populated region).
    The O(C^2) grouping runs on every frame, selected when the memory is full (not a
    `lax.cond`: see `spatial.scheduled_compression`)."""
    room = ~state.free.any() & evict_for_space(spatial, state.memory, state.live, state.frame_ids, anchor)
    return state.replace(tombstoned=state.tombstoned | room)


def write_frame(
    state: StreamState, slot: jax.Array, record: FrameRecord, spatial: SpatialConfig, anchor: int
) -> StreamState:
    """The state after the current frame: its record stored in `slot` (int32 []; C =
    no free slot, nothing cached), its pose in the spatial memory, the periodic
    compression's tombstones applied and the frame counter advanced."""
    frame_ids = state.frame_ids.at[slot].set(state.num_frames, mode="drop")
    tombstoned = state.tombstoned.at[slot].set(False, mode="drop")
    memory = record_pose(state.memory, spatial, slot, record.pose_enc, frame_ids != FREE)
    total = state.num_frames + 1
    tombstoned |= scheduled_compression(spatial, memory, (frame_ids != FREE) & ~tombstoned, frame_ids, total, anchor)
    k_rows, v_rows, scales = record.k_rows, record.v_rows, {}
    if state.k_scale is not None:  # int8: a scale per token and head, over the head dim
        k_rows, k_scale = quantise(k_rows, axis=2)  # [L, H, Dh, P] -> scale [L, H, P]
        v_rows, v_scale = quantise(v_rows, axis=3)  # [L, H, P, Dh] -> scale [L, H, P]
        scales = {
            "k_scale": _write_slot(state.k_scale, slot, k_scale, axis=SCALE_SLOT_AXIS),
            "v_scale": _write_slot(state.v_scale, slot, v_scale, axis=SCALE_SLOT_AXIS),
        }
    return state.replace(
        k=_write_slot(state.k, slot, k_rows, axis=K_SLOT_AXIS),  # k_rows [L, H, Dh, P]
        v=_write_slot(state.v, slot, v_rows, axis=V_SLOT_AXIS),  # v_rows [L, H, P, Dh]
        **scales,
        frame_ids=frame_ids,
        tombstoned=tombstoned,
        memory=memory,
        key_desc=state.key_desc.at[slot].set(record.key_desc, mode="drop"),
        cam_k=_write_slot(state.cam_k, slot, jnp.transpose(record.cam_k, (0, 2, 3, 1)), axis=3),  # [Lc, Hc, Dc, 4]
        cam_v=_write_slot(state.cam_v, slot, jnp.transpose(record.cam_v, (0, 2, 1, 3)), axis=2),  # [Lc, Hc, 4, Dc]
        num_frames=total,
        overflowed=state.overflowed | (slot >= state.capacity),
    )


def unless_padding(is_frame: jax.Array | bool, new: StreamState, before: StreamState) -> StreamState:
    """`new`, or for a padding frame (is_frame False) the state `before` it: a padding
    frame wrote no slot (its slot index was C), so every field but the slot buffers is
    put back (a new field included, whatever it is); the K/V and camera buffers are
    left out, as selecting them would copy them."""
    small = [
        f.name
        for f in dataclasses.fields(StreamState)
        if f.metadata.get("pytree_node", True) and not f.metadata.get(SLOT_BUFFER)
    ]
    return new.replace(
        **{
            name: jax.tree.map(lambda a, b: jnp.where(is_frame, a, b), getattr(new, name), getattr(before, name))
            for name in small
        }
    )
