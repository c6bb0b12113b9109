"""Streaming inference: a pure per-frame step and a whole-video `lax.scan`.

`step(params, state, image) -> (state, outputs)` is the network for one frame: at
global layer 0 the frame's query descriptor scores every cached slot, the retrieval
policy picks a fixed-size set of history slots (all live slots for policy "full", i.e.
StreamVGGT), every global layer attends to exactly those plus the frame itself, and the
frame is then written into the next free slot. `stream` runs a [T, H, W, 3] video as
one jitted scan whose carry is the state; nothing leaves the device inside it.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.nn.aggregator import aggregate, write_slot
from rvggt_jax.nn.camera_head import camera_head
from rvggt_jax.nn.dpt_head import depth_outputs, dpt_head, point_outputs
from rvggt_jax.retrieval import relevance, select_mask, select_slots
from rvggt_jax.spatial import evict_for_space, record_pose, scheduled_compression
from rvggt_jax.state import FREE, StreamState, init_state

OUTPUT_NAMES = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


class CapacityError(ValueError):
    """The state has fewer free slots than frames to stream."""


def _free_slot(state: StreamState):
    """int32[]: the first empty slot, else the tombstoned slot of the oldest frame,
    else C (an out-of-range index that writes nothing)."""
    empty = state.frame_ids == FREE
    key = jnp.where(empty, -1, jnp.where(state.tombstoned, state.frame_ids, 2**30))
    best = jnp.argmin(key)
    return jnp.where(state.free.any(), best, state.capacity).astype(jnp.int32)


def step(params, state: StreamState, image, *, cfg: ModelConfig, options: StreamOptions = StreamOptions()):
    """One frame.

    Args:
      params: model parameters (see `rvggt_jax.params`).
      state: the stream state (see `rvggt_jax.state`).
      image: [H, W, 3] float in [0, 1], the size the state was made for.
      cfg, options: static configuration.
    Returns:
      (new_state, outputs) with outputs pose_enc [9], depth [H, W, 1], depth_conf [H, W],
      world_points [H, W, 3], world_points_conf [H, W], and the retrieval record
      selected int32 [N] (history frame numbers attended, ascending, -1 padded; N =
      budget, or the capacity for policy "full") and selected_scores float32 [N]
      (their relevance, NaN where padded).
    """
    dtype = jnp.dtype(options.dtype)
    H, W, _ = image.shape
    if cfg.tokens_per_frame(H, W) != state.image_tokens:
        raise ValueError(f"image {H}x{W} does not match the state's token count {state.image_tokens}")
    anchor = options.retrieval.anchor
    if options.bounded:
        # Make room only when every slot is live (the O(C^2) grouping is skipped otherwise).
        room = jax.lax.cond(~state.free.any(),
                            lambda: evict_for_space(options.spatial, state.memory, state.live, state.frame_ids, anchor),
                            lambda: jnp.zeros_like(state.tombstoned))
        state = state.replace(tombstoned=state.tombstoned | room)
    slot = _free_slot(state)
    live = state.live

    retrieval = options.retrieval

    def select_history(query_desc):
        scores = relevance(query_desc, state.key_desc)  # [C]
        if retrieval.policy == "full":
            slots, valid = select_slots(live, state.frame_ids, state.capacity)
        else:
            mask = select_mask(retrieval, scores, live, state.frame_ids, state.num_frames)
            slots, valid = select_slots(mask, state.frame_ids, min(retrieval.budget, state.capacity))
        record = (jnp.where(valid, state.frame_ids[slots], FREE), jnp.where(valid, scores[slots], jnp.nan))
        return slots, valid, record

    agg = aggregate(
        params["aggregator"], cfg, image, state.k, state.v,
        is_first=state.num_frames == 0, write_slot_index=slot,
        select_history=select_history, dtype=dtype,
    )
    lc, hc, dc, c, it = state.cam_k.shape
    cam_hist_k = state.cam_k.reshape(lc, hc, dc, c * it)  # free reshapes: slot-major entries
    cam_hist_v = state.cam_v.reshape(lc, hc, c * it, dc)
    # The official camera cache is never pruned: it sees every stored frame, tombstoned
    # ones included, until their slot is reused.
    cam_mask = jnp.repeat(state.stored & (jnp.arange(state.capacity) != slot), it)
    pose_enc, cam_k_new, cam_v_new = camera_head(
        params["camera_head"], cfg, agg["last_tokens"][0], cam_hist_k, cam_hist_v, cam_mask)
    depth, depth_conf = depth_outputs(dpt_head(params["depth_head"], cfg, agg["dpt_tokens"], (H, W)))
    points, points_conf = point_outputs(dpt_head(params["point_head"], cfg, agg["dpt_tokens"], (H, W)))

    frame_ids = state.frame_ids.at[slot].set(state.num_frames, mode="drop")
    tombstoned = state.tombstoned.at[slot].set(False, mode="drop")
    memory = record_pose(state.memory, options.spatial, slot, pose_enc, frame_ids != FREE)
    total = state.num_frames + 1
    tombstoned |= scheduled_compression(options.spatial, memory, (frame_ids != FREE) & ~tombstoned,
                                        frame_ids, total, anchor)
    new_state = state.replace(
        k=agg["kv_k"],
        v=agg["kv_v"],
        frame_ids=frame_ids,
        tombstoned=tombstoned,
        memory=memory,
        key_desc=state.key_desc.at[slot].set(agg["key_desc"], mode="drop"),
        cam_k=write_slot(state.cam_k, slot, jnp.transpose(cam_k_new, (0, 2, 3, 1)), axis=3),  # [Lc, Hc, Dc, 4]
        cam_v=write_slot(state.cam_v, slot, jnp.transpose(cam_v_new, (0, 2, 1, 3)), axis=2),  # [Lc, Hc, 4, Dc]
        num_frames=total,
        overflowed=state.overflowed | (slot >= state.capacity),
    )
    outputs = {
        "pose_enc": pose_enc,
        "depth": depth,
        "depth_conf": depth_conf,
        "world_points": points,
        "world_points_conf": points_conf,
        "selected": agg["selection"][0],
        "selected_scores": agg["selection"][1],
    }
    return new_state, outputs


@functools.partial(jax.jit, static_argnames=("cfg", "options"))
def _scan(params, state, frames, cfg, options):
    def body(state, image):
        return step(params, state, image, cfg=cfg, options=options)

    return jax.lax.scan(body, state, frames)


def stream(params, frames, *, cfg: ModelConfig, options: StreamOptions = StreamOptions(),
           state: StreamState | None = None, capacity: int | None = None):
    """Streams a whole video through one jitted `lax.scan`.

    Args:
      params: model parameters.
      frames: [T, H, W, 3] float in [0, 1].
      cfg, options: static configuration.
      state: a state to continue from (None = start a new stream).
      capacity: slots of a new state (default T). Ignored when `state` is given.
    Returns:
      (state, outputs) with every output stacked along a leading frame axis [T, ...].
    Raises:
      CapacityError: if the state cannot hold all T frames (full-cache semantics never
        drop history silently).
    """
    frames = jnp.asarray(frames, jnp.float32)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got {tuple(frames.shape)}")
    t, h, w, _ = frames.shape
    if state is None:
        kv_dtype = jnp.dtype(options.dtype)
        state = init_state(cfg, (h, w), capacity if capacity is not None else t, kv_dtype)
    if not options.bounded:
        free = int(jnp.sum(state.free))  # one host read, before the scan
        if t > free:
            raise CapacityError(f"{t} frames do not fit: the state has {free} free of {state.capacity} slots "
                                "(make a larger state, or stream with StreamOptions(bounded=True))")
    return _scan(params, state, frames, cfg, options)


@functools.partial(jax.jit, static_argnames=("cfg", "options"))
def _scan_batch(params, states, frames, cfg, options):
    return jax.vmap(lambda s, f: _scan.__wrapped__(params, s, f, cfg, options))(states, frames)


def stream_batch(params, frames, *, cfg: ModelConfig, options: StreamOptions = StreamOptions(),
                 states: StreamState | None = None, capacity: int | None = None, devices=None):
    """B independent streams at once, sharded over the devices along the batch axis.

    Each stream is exactly what `stream` computes for it alone (the batch axis is a
    vmap; nothing mixes streams). The streams are split over a 1-D `jax.sharding.Mesh`
    named "batch" of the largest number of the given devices that divides B; the
    parameters are replicated.

    Args:
      frames: [B, T, H, W, 3] float in [0, 1].
      states: a batched state (every leaf with a leading B axis), or None for new ones.
      capacity: slots per new state (default T).
      devices: devices to use (default all).
    Returns:
      (states, outputs) with a leading [B, T] on every output.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    frames = jnp.asarray(frames, jnp.float32)
    if frames.ndim != 5 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [B, T, H, W, 3], got {tuple(frames.shape)}")
    b, t, h, w, _ = frames.shape
    if states is None:
        one = init_state(cfg, (h, w), capacity if capacity is not None else t, jnp.dtype(options.dtype))
        states = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), one)
    if not options.bounded:
        free = int(jnp.min(jnp.sum(states.free, axis=-1)))
        if t > free:
            raise CapacityError(f"{t} frames do not fit: a state has only {free} free slots")
    devices = list(devices if devices is not None else jax.devices())
    n = max(d for d in range(1, len(devices) + 1) if b % d == 0)
    mesh = Mesh(np.asarray(devices[:n]), ("batch",))
    batched, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    frames = jax.device_put(frames, batched)
    states = jax.device_put(states, batched)
    params = jax.device_put(params, replicated)
    return _scan_batch(params, states, frames, cfg, options)
