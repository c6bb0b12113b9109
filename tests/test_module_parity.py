"""Each network module against the official PyTorch module, one at a time.

`tests/data/official_modules.npz` was made by the official code itself, from the shared
tiny checkpoint and seeded inputs: `python experiments/official_runner.py modules
--checkout RetrieveVGGT --config ../shared/fixtures/reference/tiny_config.json --weights
../shared/fixtures/reference/tiny_checkpoint.safetensors --out
tests/data/official_modules.npz` (torch 2.13.0 CPU, RetrieveVGGT 17ce059). The end-to-end
stream fixtures say that the whole network agrees; these say which module does not when
one stops agreeing. Tolerance: the fixtures README's, max |ours - ref| / max |ref| per
array (`parity.TOLERANCE`)."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvggt_jax import parity
from rvggt_jax.kernels import cpu_flash
from rvggt_jax.nn import block as blk
from rvggt_jax.nn import layers
from rvggt_jax.nn.aggregator import AGG_LN_EPS
from rvggt_jax.nn.camera_head import camera_head_iterations
from rvggt_jax.nn.dino import patch_tokens
from rvggt_jax.nn.dpt_head import depth_outputs, dpt_head, point_outputs
from rvggt_jax.nn.history_attention import History, attend_frame, attend_history
from rvggt_jax.nn.rope import apply_rope, rope_tables, token_positions

MODULES = Path(__file__).parent / "data" / "official_modules.npz"
GRID = (4, 5)  # the fixture's patch grid (56x70 pixels)


@pytest.fixture(scope="module")
def official():
    return dict(np.load(MODULES))


def assert_agrees(ours, ref):
    ours = np.asarray(ours)
    assert ours.shape == ref.shape
    err = parity.max_relative_error(ours, ref)
    assert err < parity.TOLERANCE, f"max relative error {err:.2e}"


def layer(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def rope(cfg):
    return rope_tables(token_positions(*GRID, cfg.num_special_tokens), cfg.head_dim)


def test_dino_patch_tokens(official, tiny_cfg, tiny_params):
    ours = jax.jit(lambda p, im: patch_tokens(p, tiny_cfg, im))(
        tiny_params["aggregator"]["patch_embed"], official["image"]
    )
    assert_agrees(ours, official["dino_patch_tokens"])


def test_frame_block(official, tiny_cfg, tiny_params):
    @jax.jit
    def frame_block(p, x):
        qkv = blk.attention_inputs(x, p, num_heads=tiny_cfg.num_heads, ln_eps=AGG_LN_EPS, rope=rope(tiny_cfg))
        return blk.attention_output(x, p, attend_frame(qkv), ln_eps=AGG_LN_EPS)

    assert_agrees(
        frame_block(layer(tiny_params["aggregator"]["frame_blocks"], 0), official["tokens"]), official["frame_block"]
    )


def _global_block_inputs(official):
    """The fixture's arrays a global block reads (the arguments of a jitted block)."""
    return {name: official[name] for name in ("tokens", "past_k", "past_v")}


def _global_block_parts(official, cfg, params):
    """Global block 1's params, its projections of the tokens, and the History the stream
    would hold for the three cached frames. The official cache holds raw keys (before
    k-norm and RoPE) and normalises and rotates them with the frame's own; ours caches
    them in final form, in the state's layout (keys [L, H, Dh, C, P], values [L, H, C, P, Dh])."""
    p = layer(params["aggregator"]["global_blocks"], 1)
    x = jnp.asarray(official["tokens"])
    cos, sin = rope(cfg)
    qkv = blk.attention_inputs(x, p, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, rope=(cos, sin))
    final = lambda k: apply_rope(layers.layer_norm(k, p["attn"]["k_norm"], blk.QK_NORM_EPS), cos, sin)  # noqa: E731
    past_k = jax.vmap(final)(jnp.asarray(official["past_k"]).transpose(1, 2, 0, 3))  # [F, P, H, Dh]
    keys = past_k.transpose(2, 3, 0, 1)[None]  # [1, H, Dh, F, P]
    values = jnp.asarray(official["past_v"])[None]  # [1, H, F, P, Dh]
    frames = keys.shape[3]
    history = History(k=keys, v=values, slots=jnp.arange(frames, dtype=jnp.int32), valid=jnp.ones(frames, bool))
    return p, x, qkv, history


@pytest.mark.parametrize("backend", ["xla", "blocked", "cpu-flash"])
def test_global_block_over_cached_frames(official, tiny_cfg, tiny_params, backend):
    """The stream's own path: the cached frames as a `History`, attended by the backend."""
    if backend == "cpu-flash" and cpu_flash.available():
        pytest.skip(cpu_flash.available())
    if backend == "cpu-flash":
        cpu_flash.prepare()  # the kernel is built outside any trace

    @jax.jit
    def global_block(params, official):
        p, x, qkv, history = _global_block_parts(official, tiny_cfg, params)
        return blk.attention_output(x, p, attend_history(qkv, history, 0, backend=backend), ln_eps=AGG_LN_EPS)

    assert_agrees(global_block(tiny_params, _global_block_inputs(official)), official["global_block"])


def test_global_block_without_its_cache_disagrees(official, tiny_cfg, tiny_params):
    """The check can fail: the same block over its own tokens only misses the fixture."""

    @jax.jit
    def block_alone(params, official):
        p, x, qkv, _ = _global_block_parts(official, tiny_cfg, params)
        return blk.attention_output(x, p, attend_frame(qkv), ln_eps=AGG_LN_EPS)

    alone = block_alone(tiny_params, _global_block_inputs(official))
    assert parity.max_relative_error(np.asarray(alone), official["global_block"]) > 100 * parity.TOLERANCE


def test_camera_head_streaming_cache(official, tiny_cfg, tiny_params):
    """Frame 1 with an empty cache, then frame 2 with frame 1's four iterations cached:
    every refinement iteration's estimate."""
    p = tiny_params["camera_head"]
    iterations = jax.jit(lambda *args: camera_head_iterations(p, tiny_cfg, *args))  # token, k, v, mask
    depth, heads, dim = tiny_cfg.cam_trunk_depth, tiny_cfg.cam_heads, tiny_cfg.cam_head_dim
    empty_k, empty_v = jnp.zeros((depth, heads, dim, 4)), jnp.zeros((depth, heads, 4, dim))
    token = jnp.asarray(official["layer_tokens"][-1, 0])
    poses, new_k, new_v = iterations(token, empty_k, empty_v, jnp.zeros(4, bool))
    assert_agrees(poses, official["camera_poses"])
    cached_k, cached_v = new_k.transpose(0, 2, 3, 1), new_v.transpose(0, 2, 1, 3)  # [Lc, Hc, Dc, 4], [Lc, Hc, 4, Dc]
    token = jnp.asarray(official["second_layer_tokens"][-1, 0])
    poses, _, _ = iterations(token, cached_k, cached_v, jnp.ones(4, bool))
    assert_agrees(poses, official["camera_poses_cached"])
    # The check can fail: the second frame with its cache masked off misses the fixture.
    alone, _, _ = iterations(token, cached_k, cached_v, jnp.zeros(4, bool))
    assert parity.max_relative_error(np.asarray(alone), official["camera_poses_cached"]) > 100 * parity.TOLERANCE


@pytest.mark.parametrize("head", ["depth", "point"])
def test_dpt_head(official, tiny_cfg, tiny_params, head):
    tokens = official["layer_tokens"][np.asarray(tiny_cfg.dpt_layers)]
    outputs = depth_outputs if head == "depth" else point_outputs
    head_of = jax.jit(lambda p, t: outputs(dpt_head(p, tiny_cfg, t, official["image"].shape[:2])))
    value, conf = head_of(tiny_params[f"{head}_head"], tokens)
    name = "depth" if head == "depth" else "world_points"
    assert_agrees(value, official[name])
    assert_agrees(conf, official[f"{name}_conf"])


def test_fixture_moves_every_module(official):
    """The blocks' outputs differ from their inputs by far more than the tolerance, so an
    identity would not pass."""
    assert parity.max_relative_error(official["frame_block"], official["tokens"]) > 100 * parity.TOLERANCE
    assert parity.max_relative_error(official["global_block"], official["tokens"]) > 100 * parity.TOLERANCE
