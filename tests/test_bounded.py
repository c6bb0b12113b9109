"""Capacity-bounded streaming: any length in C slots (the state's shapes are the scan carry's, fixed by
`lax.scan`), the anchor kept, the budget respected."""

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.driver import Chunking, stream_all
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_CHUNK, SMALL_HW, random_frames, small_options


def test_a_bounded_stream_of_10c_frames_keeps_c_live_slots_and_the_anchor(small_model):
    cfg, params = small_model
    c = SMALL_CAPACITY
    frames = random_frames(10 * c, 28, 28)
    at_10c, everything = stream_all(
        params, frames, cfg=cfg, options=small_options(), capacity=c, chunking=Chunking(chunk=SMALL_CHUNK)
    )
    out = {k: v[c:] for k, v in everything.kept().items()}  # the frames that found the memory full
    assert int(at_10c.num_frames) == 10 * c
    ids = np.asarray(at_10c.frame_ids)
    assert 0 in ids and not np.asarray(at_10c.tombstoned)[list(ids).index(0)]  # the anchor survives
    assert np.asarray(at_10c.live).sum() == c  # full: one frame made room for each new one
    assert np.isfinite(np.asarray(out["depth"])).all()
    # Every frame after the first attends to the anchor and to at most the budget.
    sel = np.asarray(out["selected"])
    assert (sel[:, 0] == 0).all() and ((sel >= 0).sum(axis=1) <= 3).all()


def test_unbounded_overflow_is_an_error_bounded_is_not(small_model):
    cfg, params = small_model
    frames = random_frames(8, 28, 28)
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    with pytest.raises(rvggt_jax.CapacityError):  # refused before anything is compiled or run
        rvggt_jax.stream(params, frames, cfg=cfg, state=state, options=small_options(bounded=False))
    new, _ = stream_all(
        params, frames, cfg=cfg, state=state, options=small_options(), chunking=Chunking(chunk=SMALL_CHUNK)
    )
    assert int(new.num_frames) == 8 and not bool(new.overflowed)


def test_nan_poses_never_corrupt_the_grid_or_crash(small_model):
    cfg, params = small_model
    # A NaN bias in the pose branch makes every predicted pose NaN.
    bad = jax.tree.map(lambda a: a, params)
    bad["camera_head"]["pose_branch"]["fc2"]["bias"] = params["camera_head"]["pose_branch"]["fc2"]["bias"] * np.nan
    state, out = stream_all(
        bad,
        random_frames(12, 28, 28),
        cfg=cfg,
        options=small_options(),
        capacity=SMALL_CAPACITY,
        chunking=Chunking(chunk=SMALL_CHUNK),
    )
    assert np.isnan(np.asarray(out["pose_enc"])).all()
    mem = state.memory
    assert int(mem.num_poses) == 0 and not np.asarray(mem.has_pose).any()
    assert np.isfinite(np.asarray(mem.bbox_min)).all() and float(mem.grid_size) == 0
    assert int(state.num_frames) == 12 and 0 in np.asarray(state.frame_ids)
    assert np.isfinite(np.asarray(out["depth"])).all()  # the dense heads do not depend on the pose


@pytest.mark.slow
def test_pose_aware_compression_runs_inside_the_stream(small_model):
    from rvggt_jax.spatial import SpatialConfig

    cfg, params = small_model
    spatial = SpatialConfig(
        pose_aware=True,
        warmup=4,
        grid_update=8,
        compression_start=16,
        compression_interval=16,
        protect_recent=4,
        min_compressible=3,
    )
    options = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=6, anchor=1), spatial=spatial)
    state, out = rvggt_jax.stream(params, random_frames(24, 28, 28), cfg=cfg, options=options, capacity=24)
    tomb = np.asarray(state.tombstoned)
    ids = np.asarray(state.frame_ids)
    assert tomb.any(), "compression at frame 16 tombstoned nothing"
    dropped = set(ids[tomb].tolist())
    assert 0 not in dropped and all(f < 16 - 4 for f in dropped)  # anchor and recent frames protected
    sel = np.asarray(out["selected"])[16:]
    assert not (set(sel.ravel().tolist()) & dropped), "a tombstoned frame was attended"
