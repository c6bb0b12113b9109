"""The K/V cache's precision, independent of the compute dtype (`StreamOptions.cache_dtype`):
the default is bit for bit what it was; a bfloat16 or int8 cache keeps every selection of
the official retrieval fixture, stays within its stated error, is read the same by every
CPU backend, is never copied whole to float32, and saves and restores as it is."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.parity import max_relative_error
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS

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


@pytest.mark.slow
def test_the_default_cache_is_the_compute_dtypes_bit_for_bit(small_model):
    """On the canonical small stream (the program most tests compile): the default cache
    and a cache named float32 trace one program and give the same bits."""
    from rvggt_jax.stream import resolve_options, scan_traces
    from rvggt_jax.testing import SMALL_CAPACITY, SMALL_HW, random_frames, small_options

    cfg, params = small_model
    frames = random_frames(4, *SMALL_HW)
    stream = lambda **o: rvggt_jax.stream(params, frames, cfg=cfg, options=small_options(**o), capacity=SMALL_CAPACITY)  # noqa: E731
    state, out = stream()
    traced = scan_traces()
    named_state, named = stream(cache_dtype="float32")
    assert scan_traces() == traced  # the default is spelled out as the compute dtype: one program
    # ...whatever an earlier module traced (programs stay across modules): the resolved
    # options, which the program is traced with, are equal.
    resolve = lambda **o: resolve_options(small_options(**o), cfg, SMALL_HW, SMALL_CAPACITY)  # noqa: E731
    assert resolve() == resolve(cache_dtype="float32")
    assert state.k.dtype == jnp.float32 and state.k_scale is None
    for name in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(named[name]), np.asarray(out[name]), err_msg=name)
    assert jax.tree.structure(named_state) == jax.tree.structure(state)


# The compact caches streamed, as (cache dtype, backend): through the CPU's default backend
# ("auto" picks cpu-flash here), and int8 through "blocked" too (the widening check's two
# ways of reading a compact cache); every backend's reading of the cache is the
# layer-level test below.
COMPACT_STREAMS = (("bfloat16", "cpu-flash"), ("int8", "cpu-flash"), ("int8", "blocked"))


@pytest.fixture(scope="module")
def compact_streams(fixture_prefix, tiny_cfg, tiny_params):
    """(the compiled program, {(cache dtype, backend): (state, outputs)}): the fixture
    prefix through each of COMPACT_STREAMS, the scans of one jitted program (they differ
    only in the cache's reading and writing, and XLA compiles each distinct kernel once)."""
    from rvggt_jax.stream import _scan_frames, resolve_options

    frames, _, _ = fixture_prefix
    hw = frames.shape[1:3]
    options = {
        (dtype, backend): resolve_options(
            rvggt_jax.StreamOptions(retrieval=RETRIEVE, attention=backend, cache_dtype=dtype), tiny_cfg, hw, PREFIX
        )
        for dtype, backend in COMPACT_STREAMS
    }

    def scans(params, frames):
        def scan(dtype, backend):
            start = init_state(tiny_cfg, hw, PREFIX, dtype)
            return _scan_frames(params, start, frames, tiny_cfg, options[dtype, backend])

        return {run: scan(*run) for run in COMPACT_STREAMS}

    program = jax.jit(scans).lower(tiny_params, frames).compile()
    return program, program(tiny_params, frames)


@pytest.mark.slow
@pytest.mark.parametrize("cache_dtype", ["bfloat16", "int8"])
def test_a_compact_cache_keeps_the_selections_and_its_error_bound(cache_dtype, fixture_prefix, compact_streams):
    """Float32 compute over a bfloat16 or int8 cache: the retrieval descriptors stay float32
    (they come from the frame's own first layer, before any history is read), so every
    selection is the official one; each output within CACHE_TOLERANCE of the official."""
    _, ref, selections = fixture_prefix
    for (dtype, backend), (state, out) in compact_streams[1].items():
        if dtype != cache_dtype:
            continue
        assert state.k.dtype == cache_dtype and state.key_desc.dtype == jnp.float32
        assert (state.k_scale is not None) == (cache_dtype == "int8")
        rows = [[int(f) for f in row if f >= 0] for row in np.asarray(out.selected)[1:]]
        assert rows == selections, backend
        for name in PREDICTIONS:
            err = max_relative_error(out[name], ref[name])
            assert err < CACHE_TOLERANCE[cache_dtype], (backend, name, err)
            assert err > 1e-6, (backend, name, "the cache was not compacted")  # float32 gives ~1e-6


@pytest.mark.slow
# cpu-flash over int8: test_attention's `test_cpu_flash_matches_the_reference` (against "xla",
# both marches, vmapped) and tests/cpu_flash_check.cc (every head dim and cache dtype).
@pytest.mark.parametrize("backend", ["xla", "blocked", "dpa", "pallas-interpret", "splash-interpret"])
def test_every_backend_reads_an_int8_cache_as_its_dequantised_values(backend):
    """One global layer's history attention over an int8 cache (codes and scales) equals the
    same backend over the float32 cache those codes stand for, for every valid count;
    padded entries point at an unselected slot whose garbage differs between the two caches."""
    from rvggt_jax.kv_layout import dequantise, quantise
    from rvggt_jax.nn import history_attention as ha
    from rvggt_jax.nn.block import AttentionInputs

    L, H, Dh, C, P, N = 2, 2, 16, 5, 24, 3
    rng = np.random.default_rng(1)
    normal = lambda *shape: jnp.asarray(rng.standard_normal(shape, np.float32))  # noqa: E731
    q, k, v = normal(P, H, Dh), normal(P, H, Dh), normal(P, H, Dh)
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    (k8, ks), (v8, vs) = quantise(normal(L, H, Dh, C, P), axis=2), quantise(normal(L, H, C, P, Dh), axis=4)
    # Slot 1 is never selected (padding points at it): its garbage differs between the two
    # caches (huge scales in the int8 one, other values in the float one), so a backend that
    # let a padded entry count would give two different answers.
    floats = dict(
        k=dequantise(k8, ks, axis=2).at[:, :, :, 1].set(-7.0), v=dequantise(v8, vs, axis=4).at[:, :, 1].set(9.0)
    )
    ks, vs = ks.at[:, :, 1].set(1e3), vs.at[:, :, 1].set(1e3)
    slots = jnp.asarray([3, 0, 4], jnp.int32)
    attend = jax.jit(lambda qkv, history: ha.attend_history(qkv, history, 1, backend=backend))
    for count in range(N + 1):
        common = dict(slots=slots.at[count:].set(1), valid=jnp.arange(N) < count)
        got = attend(qkv, ha.History(k=k8, v=v8, k_scale=ks, v_scale=vs, **common))
        want = attend(qkv, ha.History(**floats, **common))
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5, err_msg=f"{count}")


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


@pytest.mark.slow
def test_an_int8_cache_is_never_copied_to_float32_whole(fixture_prefix, tiny_cfg, compact_streams):
    """Structural (no run): only the selected frames are dequantised (blocked: one block;
    cpu-flash: inside the kernel), so no `convert` of a cache-sized int8 array is in the
    compiled program of the int8 streams (`compact_streams`: both backends)."""
    from rvggt_jax.resources import widened_copies

    frames, _, _ = fixture_prefix
    text = compact_streams[0].as_text()
    state = jax.eval_shape(lambda: init_state(tiny_cfg, frames.shape[1:3], PREFIX, "int8"))
    assert f"s8[{','.join(map(str, state.k.shape))}]" in text  # the cache is in the program, as int8
    assert not widened_copies(text, "s8", {state.k.size, state.v.size})


@pytest.mark.slow
def test_an_int8_state_saves_and_restores_bit_for_bit(fixture_prefix, tiny_cfg, compact_streams, tmp_path):
    """A saved int8 state (codes and scales) restores leaf for leaf, bit for bit (a resumed
    stream then continues exactly: the step is deterministic, test_cli's resume test)."""
    from rvggt_jax.app.state_io import load_state, save_state

    frames, _, _ = fixture_prefix
    state, _ = compact_streams[1][("int8", "blocked")]
    meta = {"image_hw": list(frames.shape[1:3]), "capacity": len(frames), "kv_dtype": str(state.k.dtype)}
    save_state(tmp_path / "s.npz", state, meta)
    loaded, _ = load_state(tmp_path / "s.npz", tiny_cfg, {})
    assert jax.tree.structure(loaded) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(state), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.k.dtype == jnp.int8 and loaded.k_scale.shape == state.k_scale.shape
    assert np.asarray(loaded.k_scale).any()  # the frames' scales, not the empty slots' zeros
