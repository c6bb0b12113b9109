"""The training form of the network: a whole clip at once, frame-causal.

StreamVGGT trains on a clip of S frames with a frame-causal mask in every global block
(frame t sees frames 0..t and itself; frame blocks and the DPT heads are per frame). That
is what the stream computes with policy "full" and room for the clip, so this form and
`stream.stream` give the same outputs (tests/test_gradients.py) and either can be
differentiated:

  - the aggregator runs vmapped over the frames, named axis `FRAME_AXIS`; each global
    layer's history is the layer's own K/V of every frame of the clip, gathered over that
    axis (`lax.all_gather`), with frames >= t masked (`causal_history`), so the same
    `aggregator.finish` and attention backends run as in the stream;
  - the camera head is a scan over the frames with the streaming camera cache (every
    refinement iteration of earlier frames), the path inference runs. The official
    training applies its causal mask per iteration instead (porting brief, camera head):
    a model trained here is trained on the path it is run on.

Retrieval does not enter: a clip is shorter than the budget, so every earlier frame is
attended (the training form of policy "full").
"""

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from rvggt_jax.config import CAMERA_ITERATIONS, ModelConfig
from rvggt_jax.kv_layout import frame_rows
from rvggt_jax.nn import aggregator
from rvggt_jax.nn.block import AttentionInputs
from rvggt_jax.nn.camera_head import camera_head_iterations
from rvggt_jax.nn.dpt_head import depth_outputs, dpt_head, point_outputs
from rvggt_jax.nn.history_attention import Backend, History
from rvggt_jax.params import Params

FRAME_AXIS = "clip_frame"


@flax.struct.dataclass
class ClipOutputs:
    """The network's predictions for a clip of S frames (each as `stream.FrameOutputs`).

    Attributes:
      pose_enc: float32 [S, 9] absT (3), quaternion xyzw (4), FoV h, w (2).
      depth: float32 [S, H, W, 1]; depth_conf: float32 [S, H, W].
      world_points: float32 [S, H, W, 3] in frame 0's camera; world_points_conf: float32 [S, H, W].
      pose_iterations: float32 [S, 4, 9] the camera head's estimate after each refinement
        iteration (the last is pose_enc): the camera loss supervises all of them.
    """

    pose_enc: jax.Array
    depth: jax.Array
    depth_conf: jax.Array
    world_points: jax.Array
    world_points_conf: jax.Array
    pose_iterations: jax.Array


@dataclasses.dataclass(frozen=True)
class ClipOptions:
    """How a clip is computed (static under jit).

    Attributes:
      dtype: matmul dtype, "float32" or "bfloat16" (the stream's `StreamOptions.dtype`).
      kv_dtype: the dtype K/V are read in, as the stream's cache stores them (float32 or bfloat16).
      attention: an attention backend (`rvggt_jax.nn.history_attention`), resolved.
      remat: recompute each aggregator layer in the backward pass (`jax.checkpoint`).
      detach_pose: each camera-head iteration refines a detached estimate (official
        training; `camera_head_iterations`). Outputs are unchanged.
    """

    dtype: str = "float32"
    kv_dtype: str = "float32"
    attention: Backend = "xla"
    remat: bool = False
    detach_pose: bool = False


def causal_history(kv_dtype: DTypeLike) -> aggregator.HistoryOf:
    """A global layer's history inside the frame-vmapped clip: the layer's K/V of every
    frame (gathered over FRAME_AXIS, in kv_dtype) as a one-layer cache whose slot j is
    frame j, valid for j < this frame (ascending, valid first: `select_history`'s order)."""

    def history_of(layer, qkv: AttentionInputs) -> tuple[History, int]:
        k, v = frame_rows(qkv.k, qkv.v)  # [H, Dh, P], [H, P, Dh]
        k_all = jax.lax.all_gather(k.astype(kv_dtype), FRAME_AXIS)  # [S, H, Dh, P]
        v_all = jax.lax.all_gather(v.astype(kv_dtype), FRAME_AXIS)  # [S, H, P, Dh]
        frames = k_all.shape[0]
        me = jax.lax.axis_index(FRAME_AXIS)
        history = History(
            k=jnp.transpose(k_all, (1, 2, 0, 3))[None],  # [1, H, Dh, S, P]
            v=jnp.transpose(v_all, (1, 0, 2, 3))[None],  # [1, H, S, P, Dh]
            slots=jnp.arange(frames, dtype=jnp.int32),
            valid=jnp.arange(frames) < me,
        )
        return history, 0

    return history_of


def clip_tokens(
    params: Params, images: jax.Array, *, cfg: ModelConfig, options: ClipOptions = ClipOptions()
) -> tuple[jax.Array, jax.Array]:
    """The aggregator on a whole clip, frame-causal: (the tokens of the layers the DPT heads
    read [S, 4, T, 2C], the last layer's tokens [S, T, 2C], camera token first).
    images: [S, H, W, 3] float in [0, 1], frame 0 first."""
    dtype = jnp.dtype(options.dtype)
    p = params["aggregator"]
    history_of = causal_history(jnp.dtype(options.kv_dtype))

    def frame(image, index):
        first = aggregator.first_layer(p, cfg, image, is_first=index == 0, dtype=dtype, backend=options.attention)
        agg = aggregator.finish(p, cfg, first, history_of, dtype, options.attention, remat=options.remat)
        return agg.dpt_tokens, agg.last_tokens

    return jax.vmap(frame, axis_name=FRAME_AXIS)(images, jnp.arange(images.shape[0]))


def forward_clip(
    params: Params, images: jax.Array, *, cfg: ModelConfig, options: ClipOptions = ClipOptions()
) -> ClipOutputs:
    """The network on a whole clip, frame-causal.

    Args:
      params: model parameters (`rvggt_jax.params`).
      images: [S, H, W, 3] float in [0, 1], frame 0 first.
      cfg, options: static configuration.
    Returns:
      ClipOutputs, frame t's equal to what `stream.step` gives it after frames 0..t-1.
    """
    S, H, W, _ = images.shape
    cfg.check_image_size(H, W)
    dpt_tokens, last_tokens = clip_tokens(params, images, cfg=cfg, options=options)
    camera_tokens = last_tokens[:, 0]
    pose_iterations = causal_camera_head(params["camera_head"], cfg, camera_tokens, options.detach_pose)

    def heads(tokens):
        depth, depth_conf = depth_outputs(dpt_head(params["depth_head"], cfg, tokens, (H, W)))
        points, points_conf = point_outputs(dpt_head(params["point_head"], cfg, tokens, (H, W)))
        return depth, depth_conf, points, points_conf

    if options.remat:
        heads = jax.checkpoint(heads)
    depth, depth_conf, points, points_conf = jax.vmap(heads)(dpt_tokens)  # lax.map: a 12x slower backward on CPU
    return ClipOutputs(pose_iterations[:, -1], depth, depth_conf, points, points_conf, pose_iterations)


def causal_camera_head(p: Params, cfg: ModelConfig, camera_tokens: jax.Array, detach: bool = False) -> jax.Array:
    """float32 [S, 4, 9]: the camera head frame by frame with the streaming cache, each
    frame's estimate after each refinement iteration (the last is its pose).

    camera_tokens: [S, 2C] each frame's last-layer camera token. The cache holds every
    refinement iteration of the earlier frames, as `StreamState.cam_k` / `cam_v` do."""
    S = camera_tokens.shape[0]
    depth, heads, dim = cfg.cam_trunk_depth, cfg.cam_heads, cfg.cam_head_dim
    it = CAMERA_ITERATIONS
    keys = jnp.zeros((depth, heads, dim, S, it), jnp.float32)
    values = jnp.zeros((depth, heads, S, it, dim), jnp.float32)

    def one(carry, xs):
        keys, values = carry
        token, t = xs
        mask = jnp.repeat(jnp.arange(S) < t, it)
        pose, new_k, new_v = camera_head_iterations(
            p,
            cfg,
            token,
            keys.reshape(depth, heads, dim, S * it),
            values.reshape(depth, heads, S * it, dim),
            mask,
            detach,
        )
        keys = jax.lax.dynamic_update_index_in_dim(keys, jnp.transpose(new_k, (0, 2, 3, 1)), t, axis=3)
        values = jax.lax.dynamic_update_index_in_dim(values, jnp.transpose(new_v, (0, 2, 1, 3)), t, axis=2)
        return (keys, values), pose

    _, poses = jax.lax.scan(one, (keys, values), (camera_tokens, jnp.arange(S)))
    return poses
