"""The chunk driver: a video of any length through the jitted scan, a chunk at a time.

Every entry point (the `rvggt` tool, the evaluation runner, the benchmarks, the GPU
checks) streams through `stream_chunks`. It
- takes frames lazily from any iterable, so the input's length never costs memory;
- pads the last chunk to the chunk length (padding frames leave the state untouched),
  so a video compiles once;
- overlaps the device with the host: chunk k+1 is dispatched before chunk k's outputs
  are copied to the host and handed to the caller;
- checks an unbounded stream's capacity without a device round trip per chunk;
- donates each chunk's state to the next chunk's call, so a state never lives twice;
- stops between chunks when asked (`stop`), handing over the chunk in flight, so the
  last state handed over always covers exactly the frames handed over;
- or localises the frames against a saved map (`localize`): the map is read, never
  written or donated, and every frame sees all of it.
"""

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import numpy as np

from rvggt_jax.config import DEFAULT_CHUNK, ModelConfig, StreamOptions
from rvggt_jax.params import Params
from rvggt_jax.state import StreamState, init_state
from rvggt_jax.stream import FIELDS, CapacityError, FrameOutputs, check_fits, localize_padded, stream_padded


@dataclasses.dataclass
class ChunkResult:
    """One finished chunk.

    Attributes:
      items: the caller's items of the chunk's real frames, in order.
      outputs: `FrameOutputs` of host arrays [n, ...]: the requested fields (padding
        removed), None for the others.
      state: the stream state after the chunk (on the device). The next chunk's call
        takes over its buffers, so only the last result's state stays usable.
      first_frame: frame number of items[0] in the stream.
      seconds: wall time from this chunk's dispatch (or the previous chunk's arrival,
        whichever is later) to its outputs' arrival on the host; the first chunk's
        includes compilation.
    """

    items: list
    outputs: FrameOutputs
    state: StreamState
    first_frame: int
    seconds: float

    def __len__(self) -> int:
        return len(self.items)


def _batches(items: Iterable, size: int) -> Iterator[list]:
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _never() -> bool:
    return False


def _identity(item: Any) -> Any:
    return item


@dataclasses.dataclass(frozen=True)
class Chunking:
    """How the frames go through the scan, apart from what is computed.

    Attributes:
      chunk: frames per jitted scan call (the compiled length).
      image_of: turns an item into a float32 [H, W, 3] frame in [0, 1].
      keep: the output fields copied to the host.
      overlap: dispatch the next chunk before handing over this one (False: each chunk
        runs alone, for clean per-chunk timings, and a live frame's outputs go out as
        soon as they are done).
      stop: asked before each new chunk is read; True ends the stream there (the chunk
        in flight is finished and handed over first).
    """

    chunk: int = DEFAULT_CHUNK
    image_of: Callable[[Any], np.ndarray] = _identity
    keep: Sequence[str] = FIELDS
    overlap: bool = True
    stop: Callable[[], bool] = _never


def stream_chunks(
    params: Params,
    items: Iterable,
    *,
    cfg: ModelConfig,
    options: StreamOptions = StreamOptions(),
    state: StreamState | None = None,
    capacity: int | None = None,
    chunking: Chunking = Chunking(),
    localize: bool = False,
) -> Iterator[ChunkResult]:
    """Streams `items` through the model, yielding one `ChunkResult` per chunk.

    Args:
      params: model parameters.
      items: frames, or anything `chunking.image_of` turns into a frame.
      cfg, options: static configuration.
      state: the state to continue from, or None for a new one of `capacity` slots made
        at the first frame's size.
      capacity: slots of a new state (required when `state` is None).
      chunking: chunk length, host copies, overlap and stop (`Chunking`).
      localize: `state` is a map to localise every frame against (`stream.localize`):
        it is only read, and every result's state is it.
    The `state` passed in is consumed (donated to the first chunk's call), unless localising.
    Raises:
      CapacityError: before dispatching a chunk an unbounded state cannot hold.
    """
    chunk, keep, overlap, stop = chunking.chunk, tuple(chunking.keep), chunking.overlap, chunking.stop
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if localize and state is None:
        raise ValueError("localising needs a map (a state)")
    pending = None  # (items, outputs on device, state, first frame, dispatch time)
    ready_at = time.perf_counter()
    free_known = None  # unbounded mode: free slots at the last host read, minus frames sent since
    next_frame = int(state.num_frames) if state is not None else 0  # one host read, before the first chunk
    batches = _batches(items, chunk)
    while True:
        try:  # reading and checking the next chunk; on any failure the chunk in flight is still handed over
            batch = None if stop() else next(batches, None)
            if batch is None:
                break
            images, state, free_known = _prepare(batch, chunking, cfg, options, state, capacity, free_known, localize)
        except BaseException:
            if pending is not None:
                yield _receive(pending, keep, ready_at)
            raise
        first_frame, next_frame = next_frame, next_frame + len(batch)
        dispatched = time.perf_counter()
        if localize:
            out = localize_padded(params, images, cfg=cfg, options=options, state=state)
        else:
            state, out = stream_padded(params, images, len(batch), cfg=cfg, options=options, state=state, donate=True)
        if pending is not None:
            result = _receive(pending, keep, ready_at)
            ready_at = time.perf_counter()
            yield result
        pending = (batch, out, state, first_frame, dispatched)
        if not overlap:
            result = _receive(pending, keep, ready_at)
            ready_at = time.perf_counter()
            pending = None
            yield result
    if pending is not None:
        yield _receive(pending, keep, ready_at)


def _prepare(batch, chunking: Chunking, cfg, options, state, capacity, free_known, localize=False):
    """The chunk's frames [chunk, H, W, 3] (padded), the state (made at the first frame's
    size if None) and the host's count of free slots, after the checks (localising
    writes no slot: no capacity check)."""
    chunk = chunking.chunk
    images = np.stack([np.asarray(chunking.image_of(item), np.float32) for item in batch])
    if state is None:
        if capacity is None:
            raise ValueError("a new stream needs a capacity")
        state = init_state(cfg, images.shape[1:3], capacity, options.kv_dtype)
    if images.shape[1:3] != tuple(state.image_hw):
        raise ValueError(
            f"frame of {images.shape[2]}x{images.shape[1]} does not match the stream's "
            f"{state.image_hw[1]}x{state.image_hw[0]}"
        )
    if not options.bounded and not localize:
        if free_known is None or len(batch) > free_known:
            check_fits(state, len(batch), options)  # a host read only when the count says it may not fit
            free_known = int(np.min(np.sum(np.asarray(state.free), axis=-1)))
        free_known -= len(batch)
    if len(batch) < chunk:
        images = np.concatenate([images, np.zeros((chunk - len(batch),) + images.shape[1:], np.float32)])
    return images, state, free_known


def _receive(pending, keep, ready_at) -> ChunkResult:
    batch, out, state, first_frame, dispatched = pending
    host = FrameOutputs(**{name: np.asarray(getattr(out, name))[: len(batch)] for name in keep})
    jax.block_until_ready([a for a in jax.tree.leaves(state) if not a.is_deleted()])  # donated ones: taken over
    return ChunkResult(
        items=batch,
        outputs=host,
        state=state,
        first_frame=first_frame,
        seconds=time.perf_counter() - max(dispatched, ready_at),
    )


def stream_all(params: Params, items: Iterable, **kwargs: Any) -> tuple[StreamState, FrameOutputs]:
    """`stream_chunks` to the end: (final state, every kept output concatenated [T, ...]
    on the host; the fields not kept are None)."""
    parts, state = [], kwargs.get("state")
    for result in stream_chunks(params, items, **kwargs):
        parts.append(result.outputs)
        state = result.state
    if not parts:
        raise ValueError("no frames to stream")
    return state, FrameOutputs(**{k: np.concatenate([p[k] for p in parts]) for k in parts[0].kept()})


__all__ = ["CapacityError", "ChunkResult", "Chunking", "stream_all", "stream_chunks"]
