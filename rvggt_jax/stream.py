"""Streaming inference: a pure per-frame step and a whole-video `lax.scan`.

`step(params, state, image) -> (state, FrameOutputs)` is the network for one frame,
read top to bottom:
  1. bounded mode: make room in a full memory (`state.make_room`);
  2. patch embedding, frame block 0 and global block 0's projections, which give the
     frame's retrieval descriptors (`aggregator.first_layer`);
  3. retrieval: relevance of every cached slot, the policy's fixed-size choice of
     history slots (`retrieval.select_history`; all live slots for "full", StreamVGGT);
  4. the rest of the aggregator, every global layer attending to exactly those slots
     plus the frame itself (`aggregator.finish`), then the camera and DPT heads;
  5. the frame's record written into its slot (`state.write_frame`).
`stream` runs a [T, H, W, 3] video as one jitted scan whose carry is the state; nothing
leaves the device inside it.
"""

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from rvggt_jax import shapes
from rvggt_jax.attention_choice import AttentionShape, Choice, choose
from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.nn import aggregator
from rvggt_jax.nn.camera_head import camera_head
from rvggt_jax.nn.dpt_head import depth_outputs, dpt_head, point_outputs
from rvggt_jax.params import Params
from rvggt_jax.retrieval import relevance, select_history
from rvggt_jax.shapes import Array, Float, Int
from rvggt_jax.state import (
    FREE,
    FrameRecord,
    StreamState,
    init_state,
    make_room,
    next_slot,
    unless_padding,
    write_frame,
)


@flax.struct.dataclass
class FrameOutputs:
    """What a frame produces (a leading [T] or [B, T] axis when stacked by a scan).

    On the device every field is there; a host copy (`driver.ChunkResult.outputs`) holds
    only the fields asked for (`Chunking.keep`) and None for the rest: `kept()` lists them.

    Attributes:
      pose_enc: float32 [9] absT (3), quaternion xyzw (4), FoV h, w (2); see `rvggt_jax.pose`.
      depth: float32 [H, W, 1]; depth_conf: float32 [H, W].
      world_points: float32 [H, W, 3] in frame 0's camera; world_points_conf: float32 [H, W].
      selected: int32 [N] history frame numbers attended, ascending, -1 padded (N = the
        budget, or the capacity for policy "full").
      selected_scores: float32 [N] their relevance, NaN where padded.
      score_mean, score_std: float32 [] the frame's relevance over every live cached
        frame (what a retrieved frame stands out of: `app.revisits`); NaN with no history.
    """

    pose_enc: Float[Array, "9"] | None = None
    depth: Float[Array, "height width 1"] | None = None
    depth_conf: Float[Array, "height width"] | None = None
    world_points: Float[Array, "height width 3"] | None = None
    world_points_conf: Float[Array, "height width"] | None = None
    selected: Int[Array, " budget"] | None = None
    selected_scores: Float[Array, " budget"] | None = None
    score_mean: Float[Array, ""] | None = None
    score_std: Float[Array, ""] | None = None

    def __getitem__(self, name: str) -> jax.Array:
        """By-name access, for loops over `PREDICTIONS`."""
        return getattr(self, name)

    def kept(self) -> dict:
        """The fields present, by name (a host copy's: those asked for)."""
        return {name: getattr(self, name) for name in FIELDS if getattr(self, name) is not None}


FIELDS = tuple(f.name for f in flax.struct.dataclasses.fields(FrameOutputs))
PREDICTIONS = FIELDS[:5]  # the network's outputs, compared with the official code


class CapacityError(ValueError):
    """The state has fewer free slots than frames to stream."""


def attention_shape(
    cfg: ModelConfig, options: StreamOptions, image_hw: tuple[int, int], capacity: int
) -> AttentionShape:
    """The shape class of a stream's global-layer attention: the frames each attends to
    in steady state are the budget (every slot for policy "full"), at most `capacity`."""
    retrieval = options.retrieval
    history = capacity if retrieval.policy == "full" else min(retrieval.budget, capacity)
    return AttentionShape(
        heads=cfg.num_heads,
        head_dim=cfg.head_dim,
        tokens=cfg.tokens_per_frame(*image_hw),
        history=history,
        dtype=options.dtype,
        cache_dtype="" if options.kv_dtype == options.dtype else options.kv_dtype,
    )


def choose_attention(
    options: StreamOptions, cfg: ModelConfig, image_hw: tuple[int, int], capacity: int, platform: str | None = None
) -> Choice:
    """Which attention backend a stream of these options and shapes runs, and why
    (`attention_choice.choose`: "auto" measured once per machine and shape class, an
    explicit name checked, the cpu-flash kernel built). Never call it inside a trace."""
    return choose(options.attention, attention_shape(cfg, options, image_hw, capacity), platform)


def resolve_options(
    options: StreamOptions, cfg: ModelConfig, image_hw: tuple[int, int], capacity: int, platform: str | None = None
) -> StreamOptions:
    """`options` with `attention` resolved to the backend that runs (see `choose_attention`)
    and the cache dtype spelled out (None is the compute dtype: one program either way);
    the options a step is traced with. Resolved options come back unchanged."""
    backend = choose_attention(options, cfg, image_hw, capacity, platform).backend
    resolved = dataclasses.replace(options, attention=backend, cache_dtype=options.kv_dtype)
    return options if resolved == options else resolved


def step(
    params: Params,
    state: StreamState,
    image: jax.Array,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    is_frame: jax.Array | bool = True,
) -> tuple[StreamState, FrameOutputs]:
    """One frame (`step_with_layers` without the layers).

    Args:
      params: model parameters (see `rvggt_jax.params`).
      state: the stream state (see `rvggt_jax.state`).
      image: [H, W, 3] float in [0, 1], the size the state was made for.
      cfg, options: static configuration.
      is_frame: bool [] False for a padding frame (the chunk driver pads the last
        chunk to the compiled length): it leaves the state exactly as it was and its
        outputs are meaningless.
    Returns:
      (new_state, outputs).
    """
    with shapes.strict_dtypes():
        new_state, outputs, _ = _step(params, state, image, cfg, options, is_frame, every_layer=False)
    return new_state, outputs


def step_with_layers(
    params: Params,
    state: StreamState,
    image: jax.Array,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    is_frame: jax.Array | bool = True,
) -> tuple[StreamState, FrameOutputs, jax.Array]:
    """`step`, and every aggregator layer's tokens float32 [L, P, 2C] (frame ++ global
    tokens, the official aggregator's output list): the per-layer parity diagnostic's."""
    with shapes.strict_dtypes():
        return _step(params, state, image, cfg, options, is_frame, every_layer=True)


def _step(params, state, image, cfg, options, is_frame, every_layer: bool):
    """`step`; with every_layer also the layer tokens [L, P, 2C] (else None)."""
    dtype = jnp.dtype(options.dtype)
    H, W, _ = image.shape
    if (H, W) != tuple(state.image_hw):
        raise ValueError(f"image {H}x{W} does not match the state's frame size {state.image_hw[0]}x{state.image_hw[1]}")
    anchor = options.retrieval.anchor
    before = state
    if options.bounded:
        state = make_room(state, options.spatial, anchor)
    slot = jnp.where(is_frame, next_slot(state), state.capacity)  # a padding frame writes no slot

    backend = options.attention
    if backend == "auto":
        raise ValueError(
            "StreamOptions.attention 'auto' must be resolved before tracing: "
            "rvggt_jax.stream.resolve_options(options, cfg, image_hw, capacity) (stream, stream_chunks and "
            "stream_batch do it)"
        )
    is_first = state.num_frames == 0
    first = aggregator.first_layer(params["aggregator"], cfg, image, is_first=is_first, dtype=dtype, backend=backend)
    scores = relevance(first.query_desc, state.key_desc)  # [C]
    slots, valid = select_history(options.retrieval, scores, state.live, state.frame_ids, state.num_frames)
    history = state.history(slots, valid)
    shapes.check(state=state, history=history, image=(image, Float[Array, "height width 3"]))
    agg = aggregator.finish(params["aggregator"], cfg, first, history, dtype, backend, every_layer)

    pose_enc, cam_k, cam_v = camera_head(params["camera_head"], cfg, agg.last_tokens[0], *state.camera_history(slot))
    depth, depth_conf = depth_outputs(dpt_head(params["depth_head"], cfg, agg.dpt_tokens, (H, W)))
    points, points_conf = point_outputs(dpt_head(params["point_head"], cfg, agg.dpt_tokens, (H, W)))

    record = FrameRecord(
        k_rows=agg.k_rows, v_rows=agg.v_rows, key_desc=first.key_desc, cam_k=cam_k, cam_v=cam_v, pose_enc=pose_enc
    )
    new_state = unless_padding(is_frame, write_frame(state, slot, record, options.spatial, anchor), before)
    outputs = FrameOutputs(
        pose_enc=pose_enc,
        depth=depth,
        depth_conf=depth_conf,
        world_points=points,
        world_points_conf=points_conf,
        selected=jnp.where(valid, state.frame_ids[slots], FREE),
        selected_scores=jnp.where(valid, scores[slots], jnp.nan),
        **_score_spread(scores, state.live),
    )
    shapes.check(state=new_state, outputs=outputs, image=(image, Float[Array, "height width 3"]))
    return new_state, outputs, agg.layer_tokens


def as_of(state: StreamState, frame: jax.Array | int) -> StreamState:
    """The map `state` as a frame numbered `frame` (int32 []; -1: the whole map) saw it
    when it was streamed: the slots of frames numbered `frame` and later read as empty,
    the frame count is `frame`. Exact for an unbounded map (a bounded one keeps its final
    tombstones). Only the slot table changes: the K/V buffers are not touched."""
    frame = jnp.asarray(frame, jnp.int32)
    whole = frame < 0
    return state.replace(
        frame_ids=jnp.where(whole | (state.frame_ids < frame), state.frame_ids, FREE),
        num_frames=jnp.where(whole, state.num_frames, frame),
    )


def localize_step(
    params: Params,
    state: StreamState,
    image: jax.Array,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
) -> FrameOutputs:
    """The outputs of `image` [H, W, 3] streamed as the next frame of the map `state`,
    without writing it: it retrieves from the map's live slots and its camera attends to
    the map's camera cache, and nothing is stored (the state is only read). Its pose and
    points are in the map's world frame (the map's frame 0's camera)."""
    local = dataclasses.replace(options, bounded=False)  # nothing is written: no room to make
    _, outputs, _ = _step(params, state, image, cfg, local, False, every_layer=False)
    return outputs


def _localize_frames(params, state, frames, cfg, options, views):
    """frames [T, H, W, 3]; views int32 [T] (each frame's `as_of`, -1: the whole map)."""
    global _traces
    _traces += 1  # runs at trace time only

    def one(xs):
        image, view = xs
        return localize_step(params, as_of(state, view), image, cfg=cfg, options=options)

    return jax.lax.map(one, (frames, views))


_localize = jax.jit(_localize_frames, static_argnames=("cfg", "options"))


def localize(
    params: Params,
    state: StreamState,
    frames: ArrayLike,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    as_of_frames: ArrayLike | None = None,
) -> FrameOutputs:
    """Every frame of `frames` [T, H, W, 3] localised against the saved map `state`, which
    is left as it was (one jitted `lax.map`; the state is read, never written).

    Args:
      state: the map (a stream state); `options` should be the ones it was streamed with.
      as_of_frames: int32 [T] or None: frame t sees the map as of its frame as_of_frames[t]
        (`as_of`: only the map frames numbered below it; -1 = the whole map). A map frame
        localised as of its own number gets the outputs its stream gave it.
    Returns:
      FrameOutputs stacked [T, ...]; `selected` holds map frame numbers.
    """
    frames = jnp.asarray(frames, jnp.float32)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got {tuple(frames.shape)}")
    views = jnp.full(frames.shape[:1], -1, jnp.int32) if as_of_frames is None else jnp.asarray(as_of_frames, jnp.int32)
    options = resolve_options(options, cfg, frames.shape[1:3], state.capacity)
    return _localize(params, state, frames, cfg, options, views)


def _score_spread(scores: jax.Array, live: jax.Array) -> dict[str, jax.Array]:
    """Mean and std (float32 []) of scores [C] over the live slots (NaN if none)."""
    n = jnp.sum(live.astype(jnp.float32))
    mean = jnp.sum(jnp.where(live, scores, 0.0)) / jnp.maximum(n, 1.0)
    std = jnp.sqrt(jnp.sum(jnp.where(live, jnp.square(scores - mean), 0.0)) / jnp.maximum(n, 1.0))
    none = n == 0
    return {"score_mean": jnp.where(none, jnp.nan, mean), "score_std": jnp.where(none, jnp.nan, std)}


_traces = 0


def scan_traces() -> int:
    """How many times this process has traced the stream's scan: one per compiled
    program (a new chunk length, frame size, capacity or option set), so a caller can
    check that a long video compiled once."""
    return _traces


def _scan_frames(params, state, frames, cfg, options, is_frame=None):
    """frames [T, H, W, 3]; is_frame bool [T] (None: all real frames)."""
    global _traces
    _traces += 1  # runs at trace time only
    if is_frame is None:
        is_frame = jnp.ones(frames.shape[:1], bool)

    def body(state, xs):
        image, real = xs
        return step(params, state, image, cfg=cfg, options=options, is_frame=real)

    return jax.lax.scan(body, state, (frames, is_frame))


# The input state's buffers become the output state's, so a state never lives twice
# during a call (a full-size state is several GB). A state the caller keeps is copied
# first (`own_copy`), so there is one program a shape, not a donating and a keeping one:
# a kept input costs that copy either way (the scan's carry cannot live in it).
_scan = jax.jit(_scan_frames, static_argnames=("cfg", "options"), donate_argnames=("state",))


def own_copy(state):
    """A copy of `state` (any pytree of arrays) that a donating call may take over."""
    return jax.tree.map(jnp.copy, state)


def free_slots(state: StreamState) -> int:
    """The fewest free slots of any stream in `state` (one host read; a batch's: of this
    process's streams, read shard by shard, as a state sharded over many hosts is)."""
    return min(int(jnp.min(jnp.sum(shard.data, axis=-1))) for shard in jnp.asarray(state.free).addressable_shards)


def check_fits(state: StreamState, num_frames: int, options: StreamOptions) -> None:
    """Raises CapacityError if an unbounded stream of `num_frames` more frames would not
    fit the state's free slots (one host read, before the scan)."""
    if options.bounded:
        return
    free = free_slots(state)
    if num_frames > free:
        raise CapacityError(
            f"{num_frames} frames do not fit: the state has {free} free of {state.capacity} slots "
            "(make a larger state, or stream with StreamOptions(bounded=True))"
        )


def stream(
    params: Params,
    frames: ArrayLike,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    state: StreamState | None = None,
    capacity: int | None = None,
) -> tuple[StreamState, FrameOutputs]:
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
    program, args = _stream_call(params, frames, cfg, options, state, capacity, run=True)
    return program(*args)


def compiled_stream(
    params: Params,
    frames: ArrayLike,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    state: StreamState | None = None,
    capacity: int | None = None,
) -> jax.stages.Compiled:
    """The compiled program `stream` runs for these arguments, not run (`frames` may be
    a `jax.ShapeDtypeStruct`): its `as_text()`, `memory_analysis()`. Compiling costs
    nothing more where the process, or JAX's persistent compilation cache, holds it.
    The program takes over (donates) the state it is called with: `stream` hands it a
    copy of a caller's state, so a caller running it directly should do the same."""
    program, args = _stream_call(params, frames, cfg, options, state, capacity, run=False)
    return program.lower(*args).compile()


def _stream_call(params, frames, cfg, options, state, capacity, run: bool):
    """(the jitted scan, its arguments) of `stream`. `run`: the call will run, so refuse
    frames an unbounded state cannot hold (before the backend is chosen: "auto" may
    measure) and hand the scan a copy of a caller's state (it takes over its input)."""
    if not isinstance(frames, jax.ShapeDtypeStruct):
        frames = jnp.asarray(frames, jnp.float32)
    if len(frames.shape) != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got {tuple(frames.shape)}")
    t, h, w, _ = frames.shape
    kept = state is not None  # a caller's state stays usable; one made here is taken over
    if not kept:
        state = init_state(cfg, (h, w), capacity if capacity is not None else t, options.kv_dtype)
    if run:
        check_fits(state, t, options)
    options = resolve_options(options, cfg, (h, w), state.capacity)
    if run and kept:  # after "auto"'s measurement, so the state is not held twice through it
        state = own_copy(state)
    return _scan, (params, state, frames, cfg, options, jnp.ones((t,), bool))


def stream_padded(
    params: Params,
    frames: ArrayLike,
    num_frames: int,
    *,
    cfg: ModelConfig,
    options: StreamOptions,
    state: StreamState,
    donate: bool = False,
) -> tuple[StreamState, FrameOutputs]:
    """`stream` over the first `num_frames` of `frames` [T, H, W, 3]; the rest is padding
    that leaves the state untouched, so chunks of one length T compile once. Outputs
    have all T rows; rows from num_frames on are meaningless. `donate`: the new state
    takes over `state`'s buffers (`state` is unusable afterwards)."""
    frames = jnp.asarray(frames, jnp.float32)
    is_frame = jnp.arange(frames.shape[0]) < num_frames
    options = resolve_options(options, cfg, frames.shape[1:3], state.capacity)
    return _scan(params, state if donate else own_copy(state), frames, cfg, options, is_frame)


def localize_padded(
    params: Params, frames: ArrayLike, *, cfg: ModelConfig, options: StreamOptions, state: StreamState
) -> FrameOutputs:
    """`localize` of every frame of `frames` [T, H, W, 3] against the whole map `state`
    (the chunk driver's call: rows past the real frames are padding, their outputs
    meaningless; the map is read, never written or donated)."""
    frames = jnp.asarray(frames, jnp.float32)
    options = resolve_options(options, cfg, frames.shape[1:3], state.capacity)
    return _localize(params, state, frames, cfg, options, jnp.full(frames.shape[:1], -1, jnp.int32))
