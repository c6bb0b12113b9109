"""Batched streams sharded over devices (4 forced CPU devices), and compile counts."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.state import init_state
from rvggt_jax.testing import random_frames

SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    import rvggt_jax
    from rvggt_jax.retrieval import RetrievalConfig
    from rvggt_jax.testing import small_model, random_frames
    assert len(jax.devices()) == 4, jax.devices()
    cfg, params = small_model()
    options = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=1, anchor=1))
    frames = np.stack([random_frames(4, 28, 28, seed=s) for s in range(4)])
    states, out = rvggt_jax.stream_batch(params, frames, cfg=cfg, options=options)
    assert len(out["depth"].sharding.device_set) == 4, out["depth"].sharding
    # The states were made in place, one stream per device, and stay that way.
    assert {tuple(sh.data.shape) for sh in states.k.addressable_shards} == {(1,) + states.k.shape[1:]}
    assert len({sh.device for sh in states.k.addressable_shards}) == 4
    for b in range(4):
        _, alone = rvggt_jax.stream(params, frames[b], cfg=cfg, options=options)
        for k in ("pose_enc", "depth", "world_points_conf", "selected"):
            np.testing.assert_allclose(np.asarray(out[k][b]), np.asarray(alone[k]), rtol=1e-5, atol=1e-5)
    assert not np.allclose(out["depth"][0], out["depth"][1])  # the streams really differ
    print("OK", out["depth"].shape)
""")


@pytest.mark.slow
def test_batched_streams_sharded_over_4_devices_equal_single_streams():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "OK (4, 4, 28, 28, 1)" in r.stdout


def test_one_compile_per_chunk_shape(small_model):
    from rvggt_jax.stream import _scan

    cfg, params = small_model
    frames = random_frames(9, 28, 28)
    state = init_state(cfg, (28, 28), 9)
    before = _scan._cache_size()
    state, _ = rvggt_jax.stream(params, frames[:3], cfg=cfg, state=state)
    compiled = _scan._cache_size()
    assert compiled <= before + 1
    for start in (3, 6):  # more chunks of the same shape, at later frame numbers
        state, _ = rvggt_jax.stream(params, frames[start : start + 3], cfg=cfg, state=state)
    state2 = init_state(cfg, (28, 28), 9)
    state2, _ = rvggt_jax.stream(params, frames[:3], cfg=cfg, state=state2)  # a new stream reuses it too
    assert _scan._cache_size() == compiled
    np.testing.assert_array_equal(np.asarray(state.frame_ids), np.arange(9))
