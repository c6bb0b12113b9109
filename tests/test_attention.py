"""History-attention backends: each one that runs on the CPU matches the official
fixtures (with every selection exact) and ignores padded and empty slots bit for bit; no
silent fallback. "auto" is measured (test_attention_choice.py). "cudnn" needs a GPU: its
exact call runs here as "dpa"; the Pallas kernels for GPU and TPU run here in interpret
mode (and are exported for their chips in test_accelerator_export.py)."""

import json

import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.nn.history_attention import BACKENDS, resolve_backend
from rvggt_jax.parity import TOLERANCE, compare_outputs, max_relative_error
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import PREDICTIONS
from rvggt_jax.testing import random_frames

# The chip-only backends run here as their exact kernels in Pallas interpret mode
# ("cudnn"'s call as "dpa").
CHIP_ONLY = ("cudnn", "pallas", "splash")
RUN_HERE = tuple(b for b in BACKENDS if b not in CHIP_ONLY)


RETRIEVE = RetrievalConfig(policy="segment", top_k=4, anchor=1)  # the retrieval fixture's
# The interpret-mode kernels are slow: they take the first 12 frames of the fixture
# (streaming is causal, so a prefix is a fixture too): past frame 5 the budget of 5 is
# reached and every frame retrieves.
PREFIX = {b: 12 for b in RUN_HERE if b.endswith("-interpret")}
SPARE = 3  # empty slots past the fixture's frames


def _fixture_starts(reference_dir, tiny_cfg):
    """(frames [24, H, W, 3] of the retrieval fixture, a state of its 24 frames and SPARE
    empty slots, the same state with its empty slots and every cache entry no frame has
    written set to large values)."""
    frames = np.load(reference_dir / "tiny_stream_retrieve.npz")["frames"].transpose(0, 2, 3, 1)
    state = init_state(tiny_cfg, frames.shape[1:3], len(frames) + SPARE)
    noisy = state.replace(k=state.k + 100.0, v=state.v - 50.0, cam_k=state.cam_k + 9.0, key_desc=state.key_desc + 3.0)
    return frames, state, noisy


@pytest.fixture(scope="module")
def xla_streams(reference_dir, tiny_cfg, tiny_params):
    """{"xla": (state, outputs, the outputs from the noisy state)}: the retrieval fixture
    through `rvggt_jax.stream` (the parity command test's program too)."""
    frames, state, noisy = _fixture_starts(reference_dir, tiny_cfg)
    options = rvggt_jax.StreamOptions(retrieval=RETRIEVE, attention="xla")
    (end, out), (_, again) = (
        rvggt_jax.stream(tiny_params, frames, cfg=tiny_cfg, options=options, state=start) for start in (state, noisy)
    )
    return {"xla": (end, out, again)}


@pytest.fixture(scope="module")
def other_streams(reference_dir, tiny_cfg, tiny_params):
    """backend -> (state, outputs, the outputs from the noisy state) for every backend but
    "xla", of the fixture's first PREFIX frames: their scans are one jitted program, called
    for both states. Their steps differ only in the history attention, and XLA compiles
    each distinct kernel once (the five apart: 50 s of compile on 2 cores; together 22 s)."""
    import jax

    from rvggt_jax.stream import _scan_frames, resolve_options

    frames, state, noisy = _fixture_starts(reference_dir, tiny_cfg)
    together = [b for b in RUN_HERE if b != "xla"]
    options = {b: rvggt_jax.StreamOptions(retrieval=RETRIEVE, attention=b) for b in together}
    resolved = {b: resolve_options(options[b], tiny_cfg, frames.shape[1:3], state.capacity) for b in together}

    @jax.jit
    def scans(params, start, frames):
        prefix = {b: frames[: PREFIX.get(b, len(frames))] for b in together}
        return {b: _scan_frames(params, start, prefix[b], tiny_cfg, resolved[b]) for b in together}

    clean, noisy_runs = scans(tiny_params, state, frames), scans(tiny_params, noisy, frames)
    return {b: (*clean[b], noisy_runs[b][1]) for b in together}


@pytest.mark.parametrize("backend", [b if b == "xla" else pytest.param(b, marks=pytest.mark.slow) for b in RUN_HERE])
def test_backend_matches_the_official_stream_and_ignores_empty_and_padded_slots(backend, reference_dir, request):
    """The retrieval fixture through `backend`: every output within the parity
    tolerances, the retrieval descriptors within the fixtures' 1e-4, every selection
    exact; from the noisy state the outputs are the same bits (padded entries and empty
    slots contribute nothing). Policy "full" (every slot valid) is test_parity_stream's."""
    ref = np.load(reference_dir / "tiny_stream_retrieve.npz")
    state, out, again = request.getfixturevalue("xla_streams" if backend == "xla" else "other_streams")[backend]
    t = PREFIX.get(backend, len(ref["frames"]))
    failures = compare_outputs(out, {name: ref[name][:t] for name in PREDICTIONS}, PREDICTIONS)
    assert not failures, (backend, failures)
    assert max_relative_error(state.key_desc[:t], ref["key_descriptors"][:t]) < TOLERANCE
    record = json.loads((reference_dir / "tiny_stream_retrieve_selection.json").read_text())
    selected = np.asarray(out.selected)
    assert selected.shape == (t, 5) and (selected[0] == -1).all()
    rows = [[int(f) for f in row if f >= 0] for row in selected[1:]]
    assert rows == record["selected_history_indices_per_frame_from_frame_1"][: t - 1]
    assert np.isfinite(np.asarray(out.selected_scores)[6]).all()  # a full budget: every entry scored
    for name in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(out[name]), err_msg=f"{backend} {name}")


def test_parity_stream_command_writes_selected(reference_dir, tmp_path, xla_streams):
    """The parity command with the retrieval flags: the retrieval fixture's selections,
    int32, ascending with -1 padding (the program of xla_streams' stream)."""
    from rvggt_jax.parity import main

    out = tmp_path / "o.npz"
    flags = ["--policy", "segment", "--top-k", "4", "--anchor", "1", "--threshold", "mean+0.3std"]
    flags += ["--capacity", str(24 + SPARE), "--attention", "xla"]
    checkpoint = ["--checkpoint", str(reference_dir / "tiny_checkpoint.pth")]
    checkpoint += ["--config", str(reference_dir / "tiny_config.json")]
    frames = ["--frames", str(reference_dir / "tiny_stream_retrieve.npz"), "--out", str(out)]
    assert main(["stream", *checkpoint, *frames, *flags]) == 0
    sel = np.load(out)["selected"]
    assert sel.dtype == np.int32 and sel.shape == (24, 5)
    np.testing.assert_array_equal(sel, np.asarray(xla_streams["xla"][1].selected))
    assert (np.diff(np.where(sel[10] < 0, 10**6, sel[10])) > 0).all()  # ascending


def test_backend_names_are_checked_not_replaced():
    with pytest.raises(ValueError, match="measurement"):
        resolve_backend("auto", "cpu")
    assert [resolve_backend(b, "cpu") for b in RUN_HERE] == list(RUN_HERE)
    # Each backend off its platforms, and cudnn in float32: test_backends, message by message.
    assert resolve_backend("cudnn", "gpu", "bfloat16") == "cudnn"
    assert resolve_backend("pallas", "gpu") == "pallas" and resolve_backend("splash", "tpu") == "splash"
    with pytest.raises(ValueError, match="splash-interpret"):
        resolve_backend("splash", "gpu")
    with pytest.raises(ValueError, match="attention"):
        resolve_backend("flash")
    with pytest.raises(ValueError, match="attention"):
        rvggt_jax.StreamOptions(attention="flash")


@pytest.mark.slow
@pytest.mark.parametrize("block", [1, 2, 3, 5])
def test_blocked_matches_the_reference_for_any_block_size(block):
    """Several blocks, a partial last one, padded entries pointing at garbage slots."""
    import jax
    import jax.numpy as jnp

    from rvggt_jax.nn import history_attention as ha
    from rvggt_jax.nn.block import AttentionInputs

    L, H, Dh, C, P, N = 2, 2, 8, 6, 7, 5
    rng = np.random.default_rng(block)
    normal = lambda *shape: jnp.asarray(rng.standard_normal(shape, np.float32))  # noqa: E731
    q, k, v = normal(P, H, Dh), normal(P, H, Dh), normal(P, H, Dh)
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    reference = jax.jit(lambda h: ha.attend_history(qkv, h, 1, backend="xla"))
    blocked = jax.jit(lambda h: ha._blocked(qkv, h, 1, jnp.float32, block))
    for count in range(N + 1):
        history = ha.History(
            k=normal(L, H, Dh, C, P) * 3,
            v=normal(L, H, C, P, Dh),
            slots=jnp.asarray([4, 0, 2, 5, 1], jnp.int32),
            valid=jnp.arange(N) < count,
        )
        ref, got = reference(history), blocked(history)
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=2e-6, atol=2e-6, err_msg=f"count {count}")


@pytest.mark.parametrize("backend", [b for b in RUN_HERE if not b.endswith("-interpret")])
def test_only_the_reference_materialises_history_logits(backend, small_model, monkeypatch):
    """Structural (no run): the compiled history attention of "blocked" and "cpu-flash"
    (one global layer as the step calls it: a 40-slot state's cache, 31 selected frames,
    the layer a traced index) holds no [H, P, N * P]-shaped array; the reference does (so
    the check can fail). "dpa" is XLA's own attention and materialises them too (cuDNN's
    kernel, which that call stands for here, does not). Only the history attention makes
    arrays with a frame's P queries against N * P keys, so it is checked alone: each
    backend's whole step is compiled and run by the parity test above."""
    import jax
    import jax.numpy as jnp

    from rvggt_jax.nn import history_attention
    from rvggt_jax.nn.block import AttentionInputs
    from rvggt_jax.resources import buffers_spanning

    cfg, _ = small_model
    tokens = cfg.tokens_per_frame(28, 28)
    # 4 of these 9-token frames a block, as 1 of the paper's 1041-token frames is.
    monkeypatch.setattr(history_attention, "BLOCK_KEYS", 4 * tokens)
    resolve_backend(backend, "cpu")  # builds cpu-flash, outside the trace
    state = init_state(cfg, (28, 28), 40)
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.standard_normal((tokens, cfg.num_heads, cfg.head_dim), np.float32)) for _ in "qkv")
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    history = state.history(jnp.arange(31, dtype=jnp.int32), jnp.ones(31, bool))

    def attend(qkv, history, layer):
        return history_attention.attend_history(qkv, history, layer, backend=backend)

    text = jax.jit(attend).lower(qkv, history, jnp.int32(1)).compile().as_text()
    found = buffers_spanning(text, tokens, 31 * tokens // 2)
    assert bool(found) == (backend in ("xla", "dpa")), (backend, found)


@pytest.mark.parametrize("kernel", ["flash_gpu", "splash_tpu"])
def test_pallas_kernels_match_masked_softmax(kernel):
    """The kernels alone (interpret mode): several query and key blocks, a real length
    inside a block, and the padding past it holding large values that must not count."""
    import jax
    import jax.numpy as jnp

    from rvggt_jax.kernels import pallas_attention

    rng = np.random.default_rng(3)
    h, lq, lk, dh = 2, 150, 400, 64
    q = rng.normal(size=(h, lq, dh)).astype(np.float32) / 8
    k = rng.normal(size=(h, lk, dh)).astype(np.float32)
    v = rng.normal(size=(h, lk, dh)).astype(np.float32)
    length = 293
    k[:, length:] *= 50.0
    v[:, length:] += 1000.0
    logits = np.einsum("hqd,hkd->hqk", q, k[:, :length])
    w = np.exp(logits - logits.max(-1, keepdims=True))
    expected = np.einsum("hqk,hkd->hqd", w / w.sum(-1, keepdims=True), v[:, :length])
    fn = jax.jit(lambda *a: getattr(pallas_attention, kernel)(*a, interpret=True))
    out = np.asarray(fn(q, k, v, jnp.int32(length)))
    assert out.shape == (h, lq, dh)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_bfloat16_cache_is_never_copied_to_float32_whole(small_model):
    """Structural (no run): XLA's CPU backend has no bfloat16 gather or slot update, and
    widened the whole K/V cache to float32 for them (13 GB at full size); the cache's
    reads and writes now move raw bits, so no `convert` of a cache-sized bfloat16 array
    is left. The program is the canonical stream in bfloat16, the one test_invariants'
    bfloat16 test runs (compiled once for both)."""
    import jax

    from rvggt_jax.resources import widened_copies
    from rvggt_jax.stream import compiled_stream
    from rvggt_jax.testing import SMALL_CAPACITY, SMALL_HW, small_options

    cfg, params = small_model
    options = small_options(dtype="bfloat16")
    frames = random_frames(4, *SMALL_HW)
    text = compiled_stream(params, frames, cfg=cfg, options=options, capacity=SMALL_CAPACITY).as_text()
    state = jax.eval_shape(lambda: init_state(cfg, SMALL_HW, SMALL_CAPACITY, options.kv_dtype))
    assert f"bf16[{','.join(map(str, state.k.shape))}]" in text  # the cache is in the program, as bfloat16
    assert not widened_copies(text, "bf16", {state.k.size, state.v.size})


@pytest.mark.parametrize(
    "dh, p, cache_dtype",
    [
        (8, 7, "float32"),  # tiny frames, Dh below one vector: everything packed
        (24, 150, "float32"),  # Dh no multiple of the lanes: packed and zero-padded
        (16, 300, "float32"),  # two whole chunks a frame read in place, 44-key tails packed together
        (32, 130, "bfloat16"),  # a bfloat16 cache: converted while packing
        (64, 129, "float32"),  # the full model's head dim
        (128, 1, "bfloat16"),  # the largest head dim, one token a frame
        (24, 150, "int8"),  # an int8 cache: dequantised (times each token's scale) while packing
        (64, 129, "int8"),
    ],
)
@pytest.mark.slow
@pytest.mark.parametrize("march", ["native", "haswell"])
def test_cpu_flash_matches_the_reference(dh, p, cache_dtype, march):
    """The C++ kernel alone, through XLA, against the "xla" form for every valid count (0 =
    the frame's own keys only), padded entries pointing at slots full of large values,
    and under vmap; the native build and, where native is wider, the AVX2 build, each
    registered under its own target. (tests/cpu_flash_check.cc covers every shape.)"""
    import functools

    import jax
    import jax.numpy as jnp

    from rvggt_jax.kernels import cpu_flash
    from rvggt_jax.kv_layout import dequantise, quantise
    from rvggt_jax.nn import history_attention as ha
    from rvggt_jax.nn.block import AttentionInputs

    flags = cpu_flash.cpu_features()
    native = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else None
    if march == "haswell" and not {"avx2", "fma", "bmi2", "f16c", "movbe"} <= flags:
        pytest.skip("this CPU cannot run -march=haswell code")
    if march == "haswell" and native == "avx2":
        pytest.skip("on an AVX2 CPU the native build is the AVX2 build")
    expected = "avx2" if march == "haswell" else native
    assert expected is None or cpu_flash.prepare(march).isa == expected

    L, H, C, N = 2, 3, 6, 4
    rng = np.random.default_rng(dh + p)
    normal = lambda *shape: jnp.asarray(rng.standard_normal(shape, np.float32))  # noqa: E731
    q, k, v = normal(p, H, dh) * 3, normal(p, H, dh), normal(p, H, dh)
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    k_cache, v_cache = normal(L, H, dh, C, p) * 2, normal(L, H, C, p, dh)
    # slots 1 and 3 are never selected: garbage there
    k_cache, v_cache = k_cache.at[:, :, :, 1].set(300.0), v_cache.at[:, :, 1].set(1e4)
    scales = {}
    if cache_dtype == "int8":  # a scale per token and head; the reference reads the dequantised cache
        (k_cache, k_scale), (v_cache, v_scale) = quantise(k_cache, axis=2), quantise(v_cache, axis=4)
        scales = {"k_scale": k_scale, "v_scale": v_scale}
        k_float, v_float = dequantise(k_cache, k_scale, axis=2), dequantise(v_cache, v_scale, axis=4)
    else:
        k_cache, v_cache = k_cache.astype(cache_dtype), v_cache.astype(cache_dtype)
        k_float, v_float = k_cache.astype(jnp.float32), v_cache.astype(jnp.float32)
    slots = jnp.asarray([4, 0, 5, 2], jnp.int32)
    kernel = jax.jit(functools.partial(cpu_flash.history_attention, march=march))
    # The reference jitted too: op by op it compiled some 30 small programs a shape.
    reference = jax.jit(lambda qkv, history, layer: ha.attend_history(qkv, history, layer, backend="xla"))
    for count in range(N + 1):
        history = ha.History(k=k_float, v=v_float, slots=slots.at[count:].set(1), valid=jnp.arange(N) < count)
        ref = np.asarray(reference(qkv, history, 1))
        got = np.asarray(
            kernel(q, k, v, cpu_flash.Cache(k_cache, v_cache, **scales), history.slots, jnp.int32(count), 1)
        )
        np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-5, err_msg=f"count {count}")
    cache = cpu_flash.Cache(k_cache, v_cache, **scales)
    batched = jax.vmap(lambda q, k, v, count: kernel(q, k, v, cache, slots, count, 0))
    both = batched(jnp.stack([q, -q]), jnp.stack([k, k]), jnp.stack([v, v]), jnp.asarray([1, 3]))
    for i, (sign, count) in enumerate([(1, 1), (-1, 3)]):
        history = ha.History(k=k_float, v=v_float, slots=slots, valid=jnp.arange(N) < count)
        flipped = AttentionInputs(q=sign * q, k=k, v=v, q_normed=q, k_raw=k)
        ref = np.asarray(reference(flipped, history, 0))
        np.testing.assert_allclose(np.asarray(both[i]), ref, rtol=2e-5, atol=2e-5)


def test_cpu_flash_says_why_it_cannot_build(tmp_path, monkeypatch):
    """No compiler, or one that fails: a one-line reason, no partial library left, the
    failure remembered (the compiler is not run again); an explicit "cpu-flash" is refused."""
    from rvggt_jax.kernels import cpu_flash

    monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(cpu_flash.BuildError, match="needs a C.. compiler"):
        cpu_flash.build()
    monkeypatch.setenv("CXX", "false")  # a "compiler" that fails (its --version prints nothing)
    with pytest.raises(cpu_flash.BuildError, match=r"failed to compile \(false\)") as failed:
        cpu_flash.build()
    assert "\n" not in str(failed.value)
    assert not [f for f in tmp_path.rglob("*") if f.is_file()]
    monkeypatch.setattr(cpu_flash, "_prepared", {})
    monkeypatch.setenv(cpu_flash.MARCH_ENV, "x86-64")  # a key of its own
    runs = []
    real_run = cpu_flash._run
    monkeypatch.setattr(cpu_flash, "_run", lambda command, what: runs.append(what) or real_run(command, what))
    with pytest.raises(cpu_flash.BuildError, match="failed to compile"):
        cpu_flash.prepare()
    assert runs
    ran = len(runs)
    with pytest.raises(cpu_flash.BuildError, match="failed to compile"):
        cpu_flash.prepare()
    assert len(runs) == ran, runs[ran:]  # remembered: no compiler ran again
    with pytest.raises(ValueError, match="failed to compile"):
        resolve_backend("cpu-flash", "cpu")


@pytest.mark.slow
def test_cpu_flash_runs_the_full_models_head_dim_through_the_step():
    """The full architecture's head dim (64, in the global, frame and DINOv2 blocks: the
    kernel's own template and register blocks) through whole steps with history, against
    the reference backend (the two scans one jitted program: they share every kernel but
    the history attention's)."""
    import dataclasses

    import jax

    from rvggt_jax.params import init_params
    from rvggt_jax.stream import _scan_frames, resolve_options
    from rvggt_jax.testing import small_config

    cfg = dataclasses.replace(small_config(), embed_dim=128, num_heads=2, vit_dim=128, vit_heads=2)
    assert cfg.head_dim == 64
    params = init_params(cfg, jax.random.PRNGKey(1))
    frames = random_frames(3, 28, 42, seed=2)
    options = {
        b: resolve_options(
            rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), attention=b), cfg, (28, 42), 3
        )
        for b in ("xla", "cpu-flash")
    }
    scans = jax.jit(lambda p, s, f: {b: _scan_frames(p, s, f, cfg, o)[1] for b, o in options.items()})
    outs = scans(params, init_state(cfg, (28, 42), 3), frames)
    for name in PREDICTIONS:
        assert max_relative_error(outs["cpu-flash"][name], outs["xla"][name]) < TOLERANCE, name
