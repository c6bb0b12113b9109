"""Batched streams in one process, and compile counts."""

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.state import init_state
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_HW, random_frames, small_options


@pytest.mark.slow
def test_batched_streams_equal_single_streams(small_model):
    """One process, one device: B streams in one call, each equal to its stream alone;
    bounded streams (the canonical options), which failed to trace in `stream_batch`
    before (the spatial memory's `lax.cond`s under vmap inside shard_map).
    (Sharding over several devices and hosts, and continuing from returned states:
    tests/test_processes.py, two processes of two devices each.)"""
    cfg, params = small_model
    options = small_options()  # each stream alone is the canonical program
    frames = np.stack([random_frames(4, *SMALL_HW, seed=s) for s in range(2)])
    states, out = rvggt_jax.stream_batch(params, frames, cfg=cfg, options=options, capacity=SMALL_CAPACITY)
    assert states.k.shape[0] == 2 and np.asarray(states.num_frames).tolist() == [4, 4]
    for b in range(2):
        _, alone = rvggt_jax.stream(params, frames[b], cfg=cfg, options=options, capacity=SMALL_CAPACITY)
        for k in ("pose_enc", "depth", "world_points_conf", "selected"):
            np.testing.assert_allclose(np.asarray(out[k][b]), np.asarray(alone[k]), rtol=1e-5, atol=1e-5)
    assert not np.allclose(out["depth"][0], out["depth"][1])  # the streams really differ


@pytest.mark.slow
def test_one_compile_per_chunk_shape(small_model):
    from rvggt_jax.stream import scan_traces

    cfg, params = small_model
    options = small_options()  # the canonical program (bounded: 12 frames in 4 slots)
    frames = random_frames(12, *SMALL_HW)
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    jax.clear_caches()  # nothing traced yet in this process's memory: the first call must trace, once
    before = scan_traces()
    state, _ = rvggt_jax.stream(params, frames[:4], cfg=cfg, options=options, state=state)
    compiled = scan_traces()
    assert compiled == before + 1
    for start in (4, 8):  # more chunks of the same shape, at later frame numbers
        state, _ = rvggt_jax.stream(params, frames[start : start + 4], cfg=cfg, options=options, state=state)
    state2 = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    state2, _ = rvggt_jax.stream(params, frames[:4], cfg=cfg, options=options, state=state2)  # a new stream reuses it
    assert scan_traces() == compiled
    assert int(state.num_frames) == 12 and sorted(np.asarray(state.frame_ids).tolist())[-1] == 11
