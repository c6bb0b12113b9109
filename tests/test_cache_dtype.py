"""The K/V cache's precision, independent of the compute dtype (`StreamOptions.cache_dtype`):
the default is bit for bit what it was; a bfloat16 or int8 cache keeps every selection of
the official retrieval fixture, stays within its stated error, is read the same by every
CPU backend, is never copied whole to float32, and saves and restores as it is."""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.parity import max_relative_error
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS, resolve_options
from rvggt_jax.testing import random_frames

RETRIEVE = RetrievalConfig(policy="segment", top_k=4, anchor=1)  # the retrieval fixture's
PREFIX = 12  # frames of the fixture: past frame 5 the budget is full and every frame retrieves
# Max relative error (max |ours - official| / max |official|) a compact cache may add, per
# output, float32 compute. Measured on this fixture (BENCHMARKS.md, "cache precision"):
# bfloat16 4.2e-4, int8 1.2e-3 at most (pose); the bounds leave a factor of about 2.5.
CACHE_TOLERANCE = {"bfloat16": 1e-3, "int8": 3e-3}


@pytest.fixture(scope="module")
def fixture_prefix(reference_dir):
    ref = np.load(reference_dir / "tiny_stream_retrieve.npz")
    record = json.loads((reference_dir / "tiny_stream_retrieve_selection.json").read_text())
    selections = record["selected_history_indices_per_frame_from_frame_1"][: PREFIX - 1]
    return ref["frames"][:PREFIX].transpose(0, 2, 3, 1), {k: ref[k][:PREFIX] for k in PREDICTIONS}, selections


def _stream(params, cfg, frames, **options):
    return rvggt_jax.stream(params, frames, cfg=cfg, options=rvggt_jax.StreamOptions(retrieval=RETRIEVE, **options))


def test_the_default_cache_is_the_compute_dtypes_bit_for_bit(fixture_prefix, tiny_cfg, tiny_params):
    frames, _, _ = fixture_prefix
    state, out = _stream(tiny_params, tiny_cfg, frames, attention="xla")
    named_state, named = _stream(tiny_params, tiny_cfg, frames, attention="xla", cache_dtype="float32")
    assert state.k.dtype == jnp.float32 and state.k_scale is None
    for name in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(named[name]), np.asarray(out[name]), err_msg=name)
    assert jax.tree.structure(named_state) == jax.tree.structure(state)


@pytest.mark.parametrize("cache_dtype", ["bfloat16", "int8"])
def test_a_compact_cache_keeps_the_selections_and_its_error_bound_on_every_cpu_backend(
    cache_dtype, fixture_prefix, tiny_cfg, tiny_params
):
    """Float32 compute over a bfloat16 or int8 cache: the retrieval descriptors stay float32
    (they come from the frame's own first layer, before any history is read), so every
    selection is the official one; each output within CACHE_TOLERANCE of the official;
    "xla", "blocked", "cpu-flash" and "dpa" (the cudnn call on XLA) read the same cache to
    1e-5 of each other."""
    frames, ref, selections = fixture_prefix
    outs = {}
    for backend in ("xla", "blocked", "cpu-flash", "dpa"):
        state, out = _stream(tiny_params, tiny_cfg, frames, attention=backend, cache_dtype=cache_dtype)
        assert state.k.dtype == cache_dtype and state.key_desc.dtype == jnp.float32
        assert (state.k_scale is not None) == (cache_dtype == "int8")
        rows = [[int(f) for f in row if f >= 0] for row in np.asarray(out.selected)[1:]]
        assert rows == selections, backend
        for name in PREDICTIONS:
            err = max_relative_error(out[name], ref[name])
            assert err < CACHE_TOLERANCE[cache_dtype], (backend, name, err)
            assert err > 1e-6, (backend, name, "the cache was not compacted")  # float32 gives ~1e-6
        outs[backend] = out
    for backend in ("blocked", "cpu-flash", "dpa"):
        for name in PREDICTIONS:
            assert max_relative_error(outs[backend][name], outs["xla"][name]) < 1e-5, (backend, name)


def test_slot_bytes_follow_the_cache_dtype(tiny_cfg):
    """Bytes a slot adds to the state (shapes only): bfloat16 half of float32's K/V, int8
    a quarter plus a float32 scale per token and head (1/Dh of the codes)."""

    def per_slot(kv_dtype):
        sizes = [jax.eval_shape(lambda c=c: init_state(tiny_cfg, (56, 70), c, kv_dtype)).nbytes for c in (1, 2)]
        return sizes[1] - sizes[0]

    f32, bf16, int8 = per_slot("float32"), per_slot("bfloat16"), per_slot("int8")
    layout = init_state(tiny_cfg, (56, 70), 1).k.shape  # [L, H, Dh, 1, P]
    kv_f32 = 2 * 4 * int(np.prod(layout))
    rest = f32 - kv_f32  # camera cache, descriptors, memory: float32 whatever the cache
    assert bf16 == rest + kv_f32 // 2
    assert int8 == rest + kv_f32 // 4 + 2 * 4 * kv_f32 // (8 * layout[2])


@pytest.mark.parametrize("backend", ["blocked", "cpu-flash"])
def test_an_int8_cache_is_never_copied_to_float32_whole(backend, small_model):
    """Structural (no run): only the selected frames are dequantised (blocked: one block;
    cpu-flash: inside the kernel), so no float32 array of the cache's size is in the program."""
    cfg, params = small_model
    state = init_state(cfg, (28, 28), 12, "int8")
    retrieval = RetrievalConfig(top_k=4, anchor=1)
    options = rvggt_jax.StreamOptions(retrieval=retrieval, attention=backend, cache_dtype="int8")
    options = resolve_options(options, cfg, (28, 28), 12)
    fn = jax.jit(lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=options))
    text = fn.lower(params, state, random_frames(1, 28, 28)[0]).compile().as_text()
    sizes = {int(np.prod([int(d) for d in dims.split(",") if d])) for dims in re.findall(r"f32\[([\d,]*)\]", text)}
    assert state.k.dtype == jnp.int8 and f"s8[{','.join(map(str, state.k.shape))}]" in text
    assert state.k.size not in sizes and state.v.size not in sizes


def test_an_int8_state_saves_and_resumes_exactly(small_model, tmp_path):
    """A saved int8 state (codes and scales) restores bit for bit, and the stream resumed
    from it equals the stream that never stopped."""
    from rvggt_jax.app.state_io import load_state, save_state

    cfg, params = small_model
    frames = random_frames(6, 28, 28)
    options = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), attention="xla", cache_dtype="int8")
    whole_state, whole = rvggt_jax.stream(params, frames, cfg=cfg, options=options, capacity=6)
    half, _ = rvggt_jax.stream(params, frames[:3], cfg=cfg, options=options, capacity=6)
    save_state(tmp_path / "s.npz", half, {"image_hw": [28, 28], "capacity": 6, "kv_dtype": str(half.k.dtype)})
    loaded, _ = load_state(tmp_path / "s.npz", cfg, {})
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(half), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.k.dtype == jnp.int8 and loaded.k_scale.shape == half.k_scale.shape
    end, rest = rvggt_jax.stream(params, frames[3:], cfg=cfg, options=options, state=loaded)
    for name in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(rest[name]), np.asarray(whole[name])[3:], err_msg=name)
    np.testing.assert_array_equal(np.asarray(end.k_scale), np.asarray(whole_state.k_scale))
