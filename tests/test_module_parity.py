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
from rvggt_jax.nn import block as blk
from rvggt_jax.nn import layers
from rvggt_jax.nn.aggregator import AGG_LN_EPS
from rvggt_jax.nn.camera_head import camera_head_iterations
from rvggt_jax.nn.dino import patch_tokens
from rvggt_jax.nn.dpt_head import depth_outputs, dpt_head, point_outputs
from rvggt_jax.nn.history_attention import attend_frame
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
    ours = patch_tokens(tiny_params["aggregator"]["patch_embed"], tiny_cfg, jnp.asarray(official["image"]))
    assert_agrees(ours, official["dino_patch_tokens"])


def test_frame_block(official, tiny_cfg, tiny_params):
    p = layer(tiny_params["aggregator"]["frame_blocks"], 0)
    x = jnp.asarray(official["tokens"])
    qkv = blk.attention_inputs(x, p, num_heads=tiny_cfg.num_heads, ln_eps=AGG_LN_EPS, rope=rope(tiny_cfg))
    assert_agrees(blk.attention_output(x, p, attend_frame(qkv), ln_eps=AGG_LN_EPS), official["frame_block"])


def test_global_block_over_cached_frames(official, tiny_cfg, tiny_params):
    """The official cache holds raw keys (before k-norm and RoPE) and normalises and rotates
    them with the current frame's; ours caches them in final form. Same function."""
    p = layer(tiny_params["aggregator"]["global_blocks"], 1)
    x = jnp.asarray(official["tokens"])
    cos, sin = rope(tiny_cfg)
    qkv = blk.attention_inputs(x, p, num_heads=tiny_cfg.num_heads, ln_eps=AGG_LN_EPS, rope=(cos, sin))
    past_k = jnp.asarray(official["past_k"]).transpose(1, 2, 0, 3)  # [F, P, H, Dh]
    final = lambda k: apply_rope(layers.layer_norm(k, p["attn"]["k_norm"], blk.QK_NORM_EPS), cos, sin)  # noqa: E731
    past_k = jax.vmap(final)(past_k)
    frames, tokens, heads, dim = past_k.shape
    keys = past_k.reshape(frames * tokens, heads, dim).transpose(1, 2, 0)  # [H, Dh, K]
    values = jnp.asarray(official["past_v"]).reshape(heads, frames * tokens, dim)  # [H, K, Dh]
    cached = [(keys, values, jnp.ones(frames * tokens, bool))]
    attended = layers.attention(qkv.q, qkv.k, qkv.v, extra=cached)
    assert_agrees(blk.attention_output(x, p, attended, ln_eps=AGG_LN_EPS), official["global_block"])


def test_camera_head_streaming_cache(official, tiny_cfg, tiny_params):
    """Frame 1 with an empty cache, then frame 2 with frame 1's four iterations cached:
    every refinement iteration's estimate."""
    p = tiny_params["camera_head"]
    depth, heads, dim = tiny_cfg.cam_trunk_depth, tiny_cfg.cam_heads, tiny_cfg.cam_head_dim
    empty_k, empty_v = jnp.zeros((depth, heads, dim, 4)), jnp.zeros((depth, heads, 4, dim))
    token = jnp.asarray(official["layer_tokens"][-1, 0])
    poses, new_k, new_v = camera_head_iterations(p, tiny_cfg, token, empty_k, empty_v, jnp.zeros(4, bool))
    assert_agrees(poses, official["camera_poses"])
    cached_k, cached_v = new_k.transpose(0, 2, 3, 1), new_v.transpose(0, 2, 1, 3)  # [Lc, Hc, Dc, 4], [Lc, Hc, 4, Dc]
    token = jnp.asarray(official["second_layer_tokens"][-1, 0])
    poses, _, _ = camera_head_iterations(p, tiny_cfg, token, cached_k, cached_v, jnp.ones(4, bool))
    assert_agrees(poses, official["camera_poses_cached"])


@pytest.mark.parametrize("head", ["depth", "point"])
def test_dpt_head(official, tiny_cfg, tiny_params, head):
    tokens = jnp.asarray(official["layer_tokens"][np.asarray(tiny_cfg.dpt_layers)])
    raw = dpt_head(tiny_params[f"{head}_head"], tiny_cfg, tokens, official["image"].shape[:2])
    value, conf = (depth_outputs if head == "depth" else point_outputs)(raw)
    name = "depth" if head == "depth" else "world_points"
    assert_agrees(value, official[name])
    assert_agrees(conf, official[f"{name}_conf"])


def test_fixture_moves_every_module(official):
    """The check can fail: every module's output differs from its input by far more than
    the tolerance, so an identity or a skipped term would not pass."""
    assert parity.max_relative_error(official["frame_block"], official["tokens"]) > 100 * parity.TOLERANCE
    assert parity.max_relative_error(official["global_block"], official["tokens"]) > 100 * parity.TOLERANCE
    assert parity.max_relative_error(official["camera_poses_cached"], official["camera_poses"]) > 100 * parity.TOLERANCE
