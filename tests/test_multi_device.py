"""Batched streams in one process, and compile counts."""

import functools

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.state import init_state
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_CHUNK, SMALL_HW, random_frames, small_options


@pytest.mark.slow
def test_batched_streams_equal_single_streams(small_model):
    """One process, one device: B streams in one call, each equal to its stream alone;
    bounded streams (the canonical options), which failed to trace in `stream_batch`
    before (the spatial memory's `lax.cond`s under vmap inside shard_map).
    (Sharding over several devices and hosts, and continuing from returned states:
    tests/test_processes.py, two processes of two devices each.)"""
    cfg, params = small_model
    options = small_options()  # each stream alone is the canonical program
    frames = np.stack([random_frames(8, *SMALL_HW, seed=s) for s in range(2)])
    # 8 frames in 4 slots, 4 a call: the second call's frames evict (the bounded memory's
    # selects run for real inside the batch).
    states, first = rvggt_jax.stream_batch(params, frames[:, :4], cfg=cfg, options=options, capacity=SMALL_CAPACITY)
    after_4 = states
    states, second = rvggt_jax.stream_batch(params, frames[:, 4:], cfg=cfg, options=options, states=states)
    assert np.asarray(after_4.num_frames).tolist() == [4, 4]  # a caller's states stay usable (the scan took a copy)
    assert states.k.shape[0] == 2 and np.asarray(states.num_frames).tolist() == [8, 8]
    # Frame 7 holds a slot in each stream: the 4 slots were full after frame 3, so frames were evicted.
    assert (np.asarray(states.frame_ids) == 7).any(axis=1).all()
    for b in range(2):
        state, a = rvggt_jax.stream(params, frames[b, :4], cfg=cfg, options=options, capacity=SMALL_CAPACITY)
        _, c = rvggt_jax.stream(params, frames[b, 4:], cfg=cfg, options=options, state=state)
        for k in ("pose_enc", "depth", "world_points_conf", "selected"):
            both = np.concatenate([np.asarray(first[k][b]), np.asarray(second[k][b])])
            np.testing.assert_allclose(both, np.concatenate([a[k], c[k]]), rtol=1e-5, atol=1e-5)
    assert not np.allclose(first["depth"][0], first["depth"][1])  # the streams really differ


@pytest.mark.slow
def test_one_compile_per_chunk_shape(small_model):
    """Chunks of the canonical stream's shape at later frame numbers, and a new stream,
    run the program the first chunk traced."""
    from rvggt_jax.stream import scan_traces

    cfg, params = small_model
    stream = functools.partial(rvggt_jax.stream, cfg=cfg, options=small_options())
    frames = random_frames(3 * SMALL_CHUNK, *SMALL_HW)
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    jax.clear_caches()  # nothing traced yet in this process's memory: the first call must trace, once
    before = scan_traces()
    state, _ = stream(params, frames[:SMALL_CHUNK], state=state)
    compiled = scan_traces()
    assert compiled == before + 1
    for start in (SMALL_CHUNK, 2 * SMALL_CHUNK):  # more chunks of the same shape, at later frame numbers
        state, _ = stream(params, frames[start : start + SMALL_CHUNK], state=state)
    stream(params, frames[:SMALL_CHUNK], capacity=SMALL_CAPACITY)  # a new stream reuses it too
    assert scan_traces() == compiled
    assert int(state.num_frames) == 3 * SMALL_CHUNK
