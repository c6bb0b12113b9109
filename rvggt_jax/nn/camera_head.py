"""Camera head (official `heads/camera_head.py`) in its streaming form.

Four refinement iterations; in each, the camera token is modulated by the embedding of
the current raw (pre-activation) pose estimate and passed through the trunk. In
streaming mode every trunk block appends the current token's k/v to its cache in
*every* iteration, so iteration r of frame t attends to the 4 iteration entries of
every cached frame plus iterations 0..r of frame t itself (the official `CameraHead`'s
streaming path, `heads/camera_head.py`). This
differs from the batch-causal path and is reproduced here on purpose.
"""

import jax
import jax.numpy as jnp

from rvggt_jax.config import CAMERA_ITERATIONS, ModelConfig
from rvggt_jax.nn import layers
from rvggt_jax.nn.block import cached_block
from rvggt_jax.params import Params

F32 = jnp.float32
TRUNK_LN_EPS = 1e-5
ADALN_EPS = 1e-6


def activate_pose(raw: jax.Array) -> jax.Array:
    """[..., 9] raw encoding -> activated: T and quaternion linear, FoV ReLU."""
    return jnp.concatenate([raw[..., :7], jax.nn.relu(raw[..., 7:])], axis=-1)


def camera_head(
    p: Params, cfg: ModelConfig, camera_token: jax.Array, hist_k: jax.Array, hist_v: jax.Array, hist_mask: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pose of the current frame: `camera_head_iterations`' last iteration (same arguments)."""
    poses, new_k, new_v = camera_head_iterations(p, cfg, camera_token, hist_k, hist_v, hist_mask)
    return poses[-1], new_k, new_v


def camera_head_iterations(
    p: Params,
    cfg: ModelConfig,
    camera_token: jax.Array,
    hist_k: jax.Array,
    hist_v: jax.Array,
    hist_mask: jax.Array,
    detach: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The current frame's pose after each refinement iteration (training supervises all).

    detach: the estimate enters each iteration detached (official training,
    `pred_pose_enc.detach()`): an iteration's gradient then flows through its own delta
    only, so each learns to refine what it is given. Values are the same either way;
    False gives the function's true gradient (what the finite-difference test checks).

    Args:
      p: params["camera_head"].
      cfg: model config.
      camera_token: [2C] last aggregator layer's camera token (frame ++ global half).
      hist_k: [Lc, Hc, Dc, N] cached trunk keys of earlier frames (N = slots x 4
        iterations, head-major as `layers.attention` takes cached parts).
      hist_v: [Lc, Hc, N, Dc] cached trunk values.
      hist_mask: [N] bool, True where the cache entry is live.
    Returns:
      poses [4, 9] (activated, one per iteration; the last is the head's output),
      new_k [Lc, 4, Hc, Dc], new_v [Lc, 4, Hc, Dc]: this frame's cache entries, one per
      (block, iteration).
    """
    heads = cfg.cam_heads
    depth = cfg.cam_trunk_depth
    t = layers.layer_norm(camera_token[None], p["token_norm"], 1e-5)  # [1, 2C]
    # The carries start as zeros "like" the token: under shard_map (batched streams) they
    # then vary over the batch axis as the values written into them do.
    own_k = jnp.zeros_like(t, F32, shape=(depth, CAMERA_ITERATIONS, heads, cfg.cam_head_dim))
    own_v = jnp.zeros_like(own_k)
    iteration_ids = jnp.arange(CAMERA_ITERATIONS)

    # The iterations and the trunk's blocks are `lax.scan`s, not Python loops: one copy of
    # a block in the compiled program instead of 4 x depth (the step's compile time).
    def trunk_block(carry, b):
        y, own_k, own_v, it = carry
        bp = jax.tree.map(lambda a: a[b], p["trunk"])
        # History = cached frames + this frame's earlier iterations; the block appends the
        # current iteration's own token itself.
        own = (jnp.transpose(own_k[b], (1, 2, 0)), jnp.swapaxes(own_v[b], 0, 1), iteration_ids < it)
        y, aux = cached_block(
            y, bp, num_heads=heads, ln_eps=TRUNK_LN_EPS, cached=[(hist_k[b], hist_v[b], hist_mask), own]
        )
        return (y, own_k.at[b, it].set(aux.k[0]), own_v.at[b, it].set(aux.v[0]), it), None

    def iteration(carry, it):
        raw, own_k, own_v = carry  # raw [1, 9]: the estimate so far (unused at iteration 0)
        first = it == 0
        raw = jax.lax.stop_gradient(raw) if detach else raw
        pose_in = jnp.where(first, p["empty_pose_tokens"][None], raw)
        e = layers.linear(pose_in, p["embed_pose"])  # [1, 2C]
        mod = layers.linear(jax.nn.silu(e), p["pose_ln_modulation"])  # [1, 6C]
        shift, scale, gate = jnp.split(mod, 3, axis=-1)
        y = gate * (layers.layer_norm(t, None, ADALN_EPS) * (1 + scale) + shift) + t
        (y, own_k, own_v, _), _ = jax.lax.scan(trunk_block, (y, own_k, own_v, it), jnp.arange(depth))
        delta = layers.mlp(layers.layer_norm(y, p["trunk_norm"], TRUNK_LN_EPS), p["pose_branch"])
        raw = jnp.where(first, delta, raw + delta)  # where: iteration 0 adds nothing
        return (raw, own_k, own_v), activate_pose(raw[0])

    raw = jnp.zeros_like(t, F32, shape=(1, p["empty_pose_tokens"].shape[-1]))
    (raw, own_k, own_v), poses = jax.lax.scan(iteration, (raw, own_k, own_v), iteration_ids)
    return poses, own_k, own_v
