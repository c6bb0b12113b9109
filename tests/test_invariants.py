"""Properties that need no reference: a step by hand == the stream's frame, attention
mixes tokens, causality, slot filling, capacity errors, full-size shapes without
allocation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.config import ModelConfig
from rvggt_jax.state import init_state
from rvggt_jax.stream import FIELDS, PREDICTIONS, resolve_options, stream_padded
from rvggt_jax.testing import SMALL_CAPACITY, SMALL_CHUNK, SMALL_HW, random_frames, small_options


@pytest.mark.slow
def test_one_step_by_hand_from_the_saved_state_equals_the_streams_frame(small_model):
    cfg, params = small_model
    frames = random_frames(4, *SMALL_HW)
    options = small_options()
    # The canonical 4-frame stream jitted (the program the tests below compile too), then
    # its last frame as one `step` from the state after frames 0-2 (the same program, the
    # last frame padding): it attends to cached K/V and runs the bounded memory's
    # bookkeeping. The step is jitted too (an eager step took 30 s: some 750 single-op
    # compiles); op by op against jitted is checked where Python-level logic lives: the
    # selection policies (test_retrieval) and the spatial memory's pose record (test_spatial).
    _, streamed = rvggt_jax.stream(params, frames, cfg=cfg, options=options, capacity=SMALL_CAPACITY)
    state = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    state, _ = stream_padded(params, frames, 3, cfg=cfg, options=options, state=state, donate=True)
    resolved = resolve_options(options, cfg, SMALL_HW, SMALL_CAPACITY)  # what stream ran
    one_step = jax.jit(functools.partial(rvggt_jax.step, cfg=cfg, options=resolved))
    state, out = one_step(params, state, jnp.asarray(frames[3]))
    assert int(state.num_frames) == 4
    for k in FIELDS:
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(streamed[k][3]), rtol=1e-5, atol=1e-5)


def test_changing_one_patch_changes_other_tokens(small_model):
    cfg, params = small_model
    stream = functools.partial(rvggt_jax.stream, cfg=cfg, options=small_options(), capacity=SMALL_CAPACITY)
    frames = random_frames(SMALL_CHUNK, *SMALL_HW)  # the canonical stream's program; frame 0 is looked at
    _, a = stream(params, frames)
    frames2 = frames.copy()
    frames2[0, :14, :14] = 1.0 - frames2[0, :14, :14]  # patch (0, 0) only
    _, b = stream(params, frames2)
    # Pixels of the other corner's patch (1, 1) change: information crossed tokens.
    far = np.abs(np.asarray(a["depth"][0, 14:, 14:]) - np.asarray(b["depth"][0, 14:, 14:])).max()
    assert far > 1e-4
    assert not np.allclose(a["pose_enc"][0], b["pose_enc"][0])


@pytest.mark.slow
def test_frame_outputs_do_not_depend_on_later_frames(small_model):
    cfg, params = small_model
    frames = random_frames(4, 28, 28)
    stream = functools.partial(rvggt_jax.stream, cfg=cfg, options=small_options(), capacity=SMALL_CAPACITY)
    _, a = stream(params, frames)
    frames2 = frames.copy()
    frames2[3] = random_frames(1, 28, 28, seed=9)[0]
    frames2[2] = frames2[2][::-1]
    _, b = stream(params, frames2)
    for k in PREDICTIONS:
        np.testing.assert_array_equal(np.asarray(a[k][:2]), np.asarray(b[k][:2]))
        assert not np.allclose(a[k][2:], b[k][2:])
    # ...and earlier frames do matter to later ones (history is attended).
    frames3 = frames.copy()
    frames3[0] = frames3[0][:, ::-1]
    _, c = stream(params, frames3)
    assert not np.allclose(a["depth"][3], c["depth"][3])


@pytest.mark.slow
def test_frames_take_the_first_free_slots_and_overflow_is_an_error(small_model):
    """3 frames into 4 slots (the canonical program, its last frame padding), then 3
    more into the unbounded default: refused before anything runs."""
    cfg, params = small_model
    state0 = init_state(cfg, SMALL_HW, SMALL_CAPACITY)
    state, _ = stream_padded(params, random_frames(4, *SMALL_HW), 3, cfg=cfg, options=small_options(), state=state0)
    assert int(state.num_frames) == 3
    np.testing.assert_array_equal(np.asarray(state.frame_ids), [0, 1, 2, -1])
    with pytest.raises(rvggt_jax.CapacityError, match="do not fit"):
        rvggt_jax.stream(params, random_frames(3, *SMALL_HW), cfg=cfg, state=state)


@pytest.mark.slow
def test_full_size_model_and_state_shapes_without_allocation():
    cfg = ModelConfig.streamvggt()
    params = jax.eval_shape(lambda k: rvggt_jax.init_params(cfg, k), jax.random.PRNGKey(0))
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    assert n == 1_190_595_096
    state = jax.eval_shape(lambda: init_state(cfg, (392, 518), 49, jnp.bfloat16))
    assert state.k.shape == (24, 16, 64, 49, 1041) and state.v.shape == (24, 16, 49, 1041, 64)
    out = jax.eval_shape(
        lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=rvggt_jax.StreamOptions(attention="blocked"))[1],
        params,
        state,
        jax.ShapeDtypeStruct((392, 518, 3), jnp.float32),
    )
    assert out["world_points"].shape == (392, 518, 3) and out["pose_enc"].shape == (9,)


@pytest.mark.slow
def test_bfloat16_option_runs_close_to_float32(small_model):
    cfg, params = small_model
    frames = random_frames(4, *SMALL_HW)
    stream = functools.partial(rvggt_jax.stream, cfg=cfg, capacity=SMALL_CAPACITY)
    _, f32 = stream(params, frames, options=small_options())  # the canonical program
    state, bf16 = stream(params, frames, options=small_options(dtype="bfloat16"))
    assert state.k.dtype == jnp.bfloat16
    for k in PREDICTIONS:
        err = np.abs(np.asarray(bf16[k]) - np.asarray(f32[k])).max() / np.abs(np.asarray(f32[k])).max()
        assert 0 < err < 5e-2, (k, err)


def test_config_validation():
    with pytest.raises(ValueError, match="vit_dim"):
        ModelConfig(vit_dim=768)
    with pytest.raises(ValueError, match="unknown config keys"):
        ModelConfig.from_dict({"embed_dim": 64, "bogus": 1})
    with pytest.raises(ValueError, match="multiples of 14"):
        init_state(ModelConfig.streamvggt(), (100, 518), 4)
