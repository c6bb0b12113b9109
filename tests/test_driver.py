"""The chunk driver: equal to one scan, one compile for a whole video (padded last
chunk), padding leaves the state untouched, capacity checked before dispatch."""

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.driver import Chunking, stream_all, stream_chunks
from rvggt_jax.state import init_state
from rvggt_jax.stream import FIELDS, _scan, resolve_options, scan_traces, stream_padded
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_CHUNK, SMALL_HW, random_frames, small_options

OPTIONS = small_options()  # the canonical small stream (rvggt_jax.testing): programs shared with other tests


@pytest.mark.slow
def test_chunks_equal_one_scan_and_compile_once(small_model):
    cfg, params = small_model
    frames = random_frames(11, 28, 28)
    state1, whole = rvggt_jax.stream(params, frames, cfg=cfg, options=OPTIONS, capacity=4)
    list(
        stream_chunks(params, frames[:4], cfg=cfg, options=OPTIONS, capacity=4, chunking=Chunking(chunk=4))
    )  # compile the chunk
    traced = scan_traces()
    results = list(
        stream_chunks(params, iter(frames), cfg=cfg, options=OPTIONS, capacity=4, chunking=Chunking(chunk=4))
    )
    assert scan_traces() == traced  # 4 + 4 + 3 frames: the short last chunk is padded, no new trace
    assert [(r.first_frame, len(r)) for r in results] == [(0, 4), (4, 4), (8, 3)]
    for k in FIELDS:
        np.testing.assert_array_equal(np.concatenate([r.outputs[k] for r in results]), np.asarray(whole[k]), err_msg=k)
    for a, b in zip(jax.tree.leaves(results[-1].state), jax.tree.leaves(state1)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_padding_frames_leave_the_state_untouched(small_model):
    """...and a state the caller passes in stays usable, through the same program as a
    state the stream makes (and takes over) itself."""
    cfg, params = small_model
    state, _ = rvggt_jax.stream(params, random_frames(4, 28, 28), cfg=cfg, options=OPTIONS, capacity=SMALL_CAPACITY)
    traced = scan_traces()
    padded, _ = stream_padded(params, random_frames(4, 28, 28, seed=5), 0, cfg=cfg, options=OPTIONS, state=state)
    rvggt_jax.stream(params, random_frames(4, 28, 28, seed=6), cfg=cfg, options=OPTIONS, state=state)  # kept too
    assert scan_traces() == traced
    assert not any(a.is_deleted() for a in jax.tree.leaves(state))
    for a, b in zip(jax.tree.leaves(padded), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_unbounded_overflow_is_refused_before_the_chunk_runs(small_model):
    cfg, params = small_model
    options = small_options(bounded=False)  # 8 slots, chunks of 4: test_retrieval's budget test's program
    done = []
    with pytest.raises(rvggt_jax.CapacityError, match="do not fit"):
        for r in stream_chunks(
            params, random_frames(11, 28, 28), cfg=cfg, options=options, capacity=8, chunking=Chunking(chunk=4)
        ):
            done.append(r.first_frame)
    assert done == [0, 4]  # frames 0-7 ran and were handed over; 8-10 would not fit and never ran
    state, out = stream_all(
        params, random_frames(4, 28, 28), cfg=cfg, options=options, capacity=8, chunking=Chunking(chunk=4)
    )
    assert out["depth"].shape[0] == 4 and np.asarray(state.frame_ids).tolist() == [0, 1, 2, 3, -1, -1, -1, -1]


def test_frames_of_another_size_are_refused(small_model):
    """Bug: step checked only the token count, so a 28x42 state accepted 42x28 frames."""
    cfg, params = small_model
    state = init_state(cfg, (28, 42), 4)
    with pytest.raises(ValueError, match="does not match"):
        rvggt_jax.stream(params, random_frames(1, 42, 28), cfg=cfg, state=state)
    with pytest.raises(ValueError, match="does not match"):
        list(stream_chunks(params, random_frames(2, 42, 28), cfg=cfg, state=state))


def test_the_driver_donates_each_state_and_stops_between_chunks(small_model):
    """A state never lives twice: each chunk's call takes over the previous state's
    buffers (so only the last result's state is alive), and `stop` ends the stream after
    the chunk in flight, whose state then covers exactly the frames handed over."""
    cfg, params = small_model
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    options = resolve_options(OPTIONS, cfg, SMALL_HW, SMALL_CAPACITY)
    chunk = SMALL_CHUNK
    lowered = _scan.lower(params, state, random_frames(chunk, 28, 28), cfg, options, np.ones(chunk, bool))
    assert lowered.compile().memory_analysis().alias_size_in_bytes >= state.nbytes
    asked = []
    results = []
    for r in stream_chunks(
        params,
        random_frames(12, 28, 28),
        cfg=cfg,
        options=OPTIONS,
        state=state,
        chunking=Chunking(chunk=chunk, stop=lambda: asked),
    ):
        results.append(r)
        asked.append(r.first_frame)
    # Asked to stop while chunk 1 (frames 4-7) was in flight: it is finished, 8-11 never run.
    assert [(r.first_frame, len(r)) for r in results] == [(0, 4), (4, 4)]
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(state))
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(results[0].state))
    assert int(results[-1].state.num_frames) == 8
