"""Where a run starts: a new state, a resumed one or a map, checked against this input.

`start(run)` loads a saved state (--resume, --map, `rvggt localize`) and checks that it
belongs to this config, weights and input, reads the first frame, and fits the stream's
memory (`memory_fit`) before any compute; `save_final_state` writes the state a later
--resume continues; `choose_backend` keeps a resumed stream on the backend it ran.
"""

import dataclasses
import itertools
from collections.abc import Iterable

from rvggt_jax.app import UserError
from rvggt_jax.app.memory_fit import check_chunk, fit_capacity, fit_chunk, size_text, slot_and_fixed, state_bytes
from rvggt_jax.app.run_spec import Run
from rvggt_jax.app.state_io import load_state, save_state
from rvggt_jax.config import DEFAULT_CHUNK
from rvggt_jax.resources import memory_limit_bytes
from rvggt_jax.state import StreamState
from rvggt_jax.stream import choose_attention, free_slots


@dataclasses.dataclass
class Start:
    """Where the stream starts.

    state: the saved state (None: a new one of `capacity` slots).
    skip: the input's frames already in it.
    first_number: the stream number of the input's frame 0 (after a map's frames).
    frames: the frames to stream (the first already read).
    image_hw: the frames' (H, W) at the model's size.
    capacity, capacity_from: the state's slots and how they were chosen.
    expect: what a saved state must match (config, options, sampling, weights).
    saved_backend: the attention backend a resumed state or map was streamed with
      (None: a new stream, or a state saved before states recorded it).
    chunk: frames per scan call.
    """

    state: StreamState | None
    skip: int
    first_number: int
    frames: Iterable
    image_hw: tuple[int, int]
    capacity: int
    capacity_from: str
    expect: dict
    saved_backend: str | None = None
    chunk: int = DEFAULT_CHUNK


@dataclasses.dataclass
class _Saved:
    """A loaded state, its metadata, the input's frames already in it and the stream
    number of the input's frame 0 (all empty for a new stream)."""

    state: StreamState | None = None
    meta: dict | None = None
    skip: int = 0
    first_number: int = 0


def _expected(run: Run) -> dict:
    """What a state saved from this run records, and a resumed one must match."""
    # The cache dtype spelled out: a float32 stream's state is the same with or without --cache-dtype float32.
    spelled = dataclasses.replace(run.options, cache_dtype=run.options.kv_dtype)
    expect = {"config": run.cfg.to_dict(), "options": repr(spelled), "sampling": run.source.sampling()}
    if any(p is not None for p in (run.save_state_to, run.resume_from, run.map_from, run.localize_map)):
        from rvggt_jax.params import fingerprint  # a state belongs to the weights that made it

        expect["weights"] = fingerprint(run.params)
    return expect


def _load_saved(run: Run, expect: dict) -> _Saved:
    map_path = run.map_from or run.localize_map
    if map_path is not None:  # another input's map: its config and weights, and for --map its options
        unchecked = {"sampling"} | ({"options"} if run.localize_map else set())  # localize streams with the map's
        state, meta = load_state(map_path, run.cfg, {k: v for k, v in expect.items() if k not in unchecked})
        if run.capacity is not None and run.capacity != state.capacity:
            raise UserError(f"the map has {state.capacity} slots; --capacity {run.capacity} cannot change it")
        run.log(
            f"{'continuing' if run.map_from else 'localising against'} the map {map_path} "
            f"({int(state.num_frames)} frames, {state.capacity} slots)"
        )
        return _Saved(state, meta, 0, int(state.num_frames) if run.map_from else 0)
    if run.resume_from is None:
        return _Saved()
    state, meta = load_state(run.resume_from, run.cfg, {k: v for k, v in expect.items() if k != "sampling"})
    if meta.get("sampling") != expect["sampling"]:
        raise UserError(
            f"{run.resume_from} was saved from another input or sampling "
            f"({meta.get('sampling')} vs {expect['sampling']})"
        )
    if run.capacity is not None and run.capacity != state.capacity:
        raise UserError(
            f"the saved state has {state.capacity} slots; --capacity {run.capacity} cannot change it "
            "(leave --capacity out when resuming)"
        )
    first_number = int(meta.get("first_number", 0))  # a continued map's: its own frames come after
    skip = int(state.num_frames) - first_number
    run.log(f"resuming after {skip} frames from {run.resume_from}")
    return _Saved(state, meta, skip, first_number)


def _frames_after(frames, skip: int, meta: dict | None):
    """The source's frames from number `skip` on; the frame before must be the one the
    saved state ended with, else the input or its sampling differs from the first run."""
    for frame in frames:
        if frame.index < skip:
            if (
                meta is not None
                and frame.index == skip - 1
                and (frame.source_index != meta["last_source_index"] or frame.name != meta["last_name"])
            ):
                raise UserError(
                    f"the input does not line up with the saved state: its frame {skip - 1} is "
                    f"{frame.name!r}, the state's was {meta['last_name']!r}"
                )
            continue
        yield frame


def start(run: Run) -> Start:
    """A resumed state checked against this run, the first frame read, and a new
    state's memory checked against the machine's."""
    expect = _expected(run)
    saved = _load_saved(run, expect)
    frames = _frames_after(iter(run.source), saved.skip, saved.meta)
    first = next(frames, None)
    if first is None:
        raise UserError(
            "no frames to process" + (f" after the {saved.skip} already in the state" if saved.skip else "")
        )
    image_hw = tuple(first.image.shape[:2])
    if saved.state is not None and image_hw != tuple(saved.state.image_hw):
        h, w = saved.state.image_hw
        raise UserError(
            f"the input's frames are {image_hw[1]}x{image_hw[0]} at this --size; the saved state's are {w}x{h} "
            f"(use --size {w} and an input of the same aspect ratio)"
        )
    _check_known_cameras(run, first)
    limit = memory_limit_bytes()
    if saved.state is not None:
        capacity = saved.state.capacity
        how = "the map's" if (run.map_from or run.localize_map) else "the resumed state's"
    else:
        bytes_of = lambda slots: state_bytes(run.cfg, image_hw, slots, run.options.kv_dtype)  # noqa: E731
        hw = f"{image_hw[1]}x{image_hw[0]}"
        capacity, how = fit_capacity(run.capacity, run.options.retrieval.budget, bytes_of, limit, hw)
        slot, _ = slot_and_fixed(bytes_of)
        run.log(
            f"stream memory: {capacity} history slots at {hw}, cache in {run.options.kv_dtype}, "
            f"{size_text(bytes_of(capacity))}, {size_text(slot)} a slot ({how}; set with --capacity)"
        )
    _check_unbounded_room(run, saved, capacity)
    exact = run.source.exact_frames
    chunk, note = fit_chunk(run.settings.chunk, None if exact is None else exact - saved.skip)
    if note:
        run.log(note)
    check_chunk(chunk, run.settings.chunk, image_hw, limit)
    return Start(
        state=saved.state,
        skip=saved.skip,
        first_number=saved.first_number,
        frames=itertools.chain([first], frames),
        image_hw=image_hw,
        capacity=capacity,
        capacity_from=how,
        expect=expect,
        saved_backend=(saved.meta or {}).get("attention"),
        chunk=chunk,
    )


def _check_unbounded_room(run: Run, saved: _Saved, capacity: int) -> None:
    """An unbounded stream (--no-bound) of an image list too long for its free slots:
    refused before any compute, naming the flags (the chunk driver would refuse it only
    when the slots ran out, after the frames before had streamed). A video's frame count
    is the container's estimate and a live source's unknown: the driver refuses those."""
    exact = run.source.exact_frames
    if run.options.bounded or run.localize_map is not None or exact is None:
        return
    frames = exact - saved.skip
    free = capacity if saved.state is None else free_slots(saved.state)
    if frames <= free:
        return
    if saved.state is None:
        raise UserError(
            f"{frames} frames do not fit an unbounded stream of {capacity} slots (--no-bound): "
            f"use --capacity {frames} or more, or leave out --no-bound"
        )
    raise UserError(
        f"{frames} more frames do not fit: the {'map' if run.map_from else 'saved state'} has {free} free of its "
        f"{capacity} slots and an unbounded stream (--no-bound) drops none"
    )


def _check_known_cameras(run: Run, first) -> None:
    """Given intrinsics cover every frame of a file list and fit the first frame's size:
    checked before any compute (a frame they miss would otherwise fail the run midway)."""
    known = run.settings.intrinsics
    if known is None:
        return
    known.for_frame(first)
    for name, index in run.source.camera_names(known.in_order):
        known.camera(name, index)


def choose_backend(run: Run, start: Start):
    """The attention backend of this run. With --attention auto, a resumed state or a
    map runs the backend it was streamed with (where that backend runs here): backends
    agree only to rounding, so this keeps a resumed or continued stream bit for bit one
    run, whatever a measurement on a busy machine or another run's cached choice says."""
    if run.options.attention == "auto" and start.saved_backend:
        try:  # a name this version lacks, another chip's backend, no compiler here: choose afresh
            saved = dataclasses.replace(run.options, attention=start.saved_backend)
            choice = choose_attention(saved, run.cfg, start.image_hw, start.capacity)
        except ValueError:
            pass
        else:
            return dataclasses.replace(choice, how="saved")
    return choose_attention(run.options, run.cfg, start.image_hw, start.capacity)


def save_final_state(run: Run, start: Start, state: StreamState, last_frame, frames: int, backend: str) -> bool:
    """--save-state: `state` after the last exported frame `last_frame`, unless an abort
    handed it to a chunk that never finished (then its buffers are gone and nothing is
    saved). `frames`: how many the state holds (the saved state's and this run's);
    `backend`: the attention backend that streamed them (a resume's "auto" runs it again)."""
    import jax

    if run.save_state_to is None or any(a.is_deleted() for a in jax.tree.leaves(state)):
        return False
    options = dataclasses.replace(run.options, attention="auto")  # what is computed; how is each run's own
    save_state(
        run.save_state_to,
        state,
        {
            **start.expect,
            "image_hw": list(start.image_hw),
            "capacity": state.capacity,
            "kv_dtype": str(state.k.dtype),
            "frames": frames,
            "first_number": start.first_number,
            "stream_options": options.to_dict(),  # what `rvggt localize` streams with
            "attention": backend,
            "last_source_index": last_frame.source_index,
            "last_name": last_frame.name,
        },
    )
    return True
