"""The StreamVGGT aggregator for one streamed frame (official `models/aggregator.py`).

Per frame: DINOv2 patch tokens, camera + register tokens, then `depth` pairs of a frame
block (attention within the frame) and a global block (attention over the history
frames' cached K/V plus the frame itself).

The aggregator is split at the one point where the stream state is consulted: global
layer 0's projections give the frame's retrieval descriptors, the caller (`stream.step`)
chooses the history from them, and `finish` runs the rest of the network against that
history. Every global layer reuses the choice, as the official retrieval does. The
aggregator never writes the cache: it returns this frame's K/V rows, which the caller
stores. Cached keys are in final form (k-norm and RoPE applied): both are per-token
functions, so this equals the official "cache raw k, normalise the concatenation"
while doing the work once per frame.
"""

from collections.abc import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from rvggt_jax.config import ModelConfig
from rvggt_jax.kv_layout import frame_rows
from rvggt_jax.nn import block as blk
from rvggt_jax.nn.dino import patch_tokens
from rvggt_jax.nn.history_attention import Backend, History, attend_frame, attend_history
from rvggt_jax.nn.rope import rope_tables, token_positions
from rvggt_jax.params import Params

AGG_LN_EPS = 1e-5


@flax.struct.dataclass
class FirstLayer:
    """The frame after frame block 0 and global block 0's projections.

    Attributes:
      tokens: [P, C] output of frame block 0 (the input of global block 0).
      qkv: global block 0's projections (each [P, H, Dh]).
      rope: (cos, sin) tables [P, Dh] of the frame's token grid.
      query_desc: float32 [H, Dh] patch mean of the q-normed queries (retrieval query).
      key_desc: float32 [H, Dh] patch mean of the raw keys (what the frame is found by).
    """

    tokens: jax.Array
    qkv: blk.AttentionInputs
    rope: tuple[jax.Array, jax.Array]
    query_desc: jax.Array
    key_desc: jax.Array


@flax.struct.dataclass
class AggregatorOutput:
    """Attributes:
    dpt_tokens: [4, P, 2C] frame ++ global tokens of the layers cfg.dpt_layers.
    last_tokens: [P, 2C] frame ++ global tokens of the last layer (camera head input).
    k_rows: [L, H, Dh, P] this frame's keys of every global layer (final form, kv layout),
      float: the state stores them in its cache dtype.
    v_rows: [L, H, P, Dh] this frame's values.
    """

    dpt_tokens: jax.Array
    last_tokens: jax.Array
    k_rows: jax.Array
    v_rows: jax.Array
    layer_tokens: jax.Array | None = None  # [L, P, 2C] every layer's, with `finish(every_layer=True)`


def _layer_params(p, layer):
    """The frame and global block params of one layer (int or int32 [])."""
    take = lambda a: jax.lax.dynamic_index_in_dim(a, layer, keepdims=False)  # noqa: E731
    return jax.tree.map(take, p["frame_blocks"]), jax.tree.map(take, p["global_blocks"])


def _projections(cfg, x, fp, gp, rope, dtype, backend):
    """Frame block, then the global block's projections: (tokens [P, C], AttentionInputs)."""
    qkv = blk.attention_inputs(x, fp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)
    x = blk.attention_output(x, fp, attend_frame(qkv, dtype, backend), ln_eps=AGG_LN_EPS, dtype=dtype)
    return x, blk.attention_inputs(x, gp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)


def first_layer(
    p: Params,
    cfg: ModelConfig,
    image: jax.Array,
    *,
    is_first: jax.Array | bool,
    dtype: DTypeLike = jnp.float32,
    backend: Backend = "xla",
) -> FirstLayer:
    """Patch embedding, frame block 0 and global block 0's projections.

    Args:
      p: params["aggregator"].
      image: [H, W, 3] float in [0, 1].
      is_first: bool [] True for frame 0 of the sequence (selects special-token copy 0).
      dtype: matmul dtype.
      backend: the attention backend (`history_attention.attend_frame`: DINOv2's blocks
        and frame block 0).
    """
    H, W, _ = image.shape
    ns = cfg.num_special_tokens
    patches = patch_tokens(p["patch_embed"], cfg, image, dtype, backend)  # [h*w, C]
    copy = jnp.where(is_first, 0, 1)
    special = jnp.concatenate([p["camera_token"][copy], p["register_token"][copy]], axis=0)
    x = jnp.concatenate([special.astype(jnp.float32), patches], axis=0)  # [P, C]
    rope = rope_tables(token_positions(H // cfg.patch_size, W // cfg.patch_size, ns), cfg.head_dim)
    fp, gp = _layer_params(p, 0)
    x, qkv = _projections(cfg, x, fp, gp, rope, dtype, backend)
    # [H, Dh] patch-token means (special tokens excluded), float32.
    query_desc = qkv.q_normed[ns:].astype(jnp.float32).mean(axis=0)
    key_desc = qkv.k_raw[ns:].astype(jnp.float32).mean(axis=0)
    return FirstLayer(tokens=x, qkv=qkv, rope=rope, query_desc=query_desc, key_desc=key_desc)


# A global layer's history made from the layer's own projections (the training form's
# causal clip: `rvggt_jax.training.clip`): (layer, projections) -> (History, its layer index).
HistoryOf = Callable[[jax.Array, blk.AttentionInputs], tuple[History, jax.Array | int]]


def finish(
    p: Params,
    cfg: ModelConfig,
    first: FirstLayer,
    history: History | HistoryOf,
    dtype: DTypeLike = jnp.float32,
    backend: Backend = "xla",
    every_layer: bool = False,
    remat: bool = False,
) -> AggregatorOutput:
    """Global block 0 against `history`, then layers 1..L-1 (a `lax.scan`).

    Args:
      p: params["aggregator"].
      first: the output of `first_layer`.
      history: the cached K/V and the slots every global layer attends to, or a
        function giving each layer's (`HistoryOf`).
      dtype: matmul dtype.
      backend: how the attention is computed (`history_attention.attend_history`, and
        `attend_frame` for frame blocks 1..L-1).
      every_layer: also return every layer's tokens (`layer_tokens`, the official
        aggregator's output list: a diagnostic, `rvggt_jax.parity` layers).
      remat: recompute each layer in the backward pass (`jax.checkpoint`): a gradient's
        activation memory holds one layer's, not all of them.
    """
    history_of = history if callable(history) else (lambda layer, qkv: (history, layer))
    # The DPT heads read cfg.dpt_layers, where a layer may repeat ((0, 1, 1, 1)): each
    # distinct layer gets one row of the buffer (first appearance order), and the heads'
    # four rows are gathered from it at the end (no gather when the layers are distinct).
    kept = list(range(cfg.depth)) if every_layer else list(dict.fromkeys(cfg.dpt_layers))
    keep_row = np.full((cfg.depth,), len(kept), np.int32)  # len(kept) = not kept; dropped on write
    for i, layer in enumerate(kept):
        keep_row[layer] = i
    keep_row = jnp.asarray(keep_row)

    def global_block(layer, frame_out, qkv, gp, inter):
        layer_history, row = history_of(layer, qkv)
        attended = attend_history(qkv, layer_history, row, dtype, backend)
        x = blk.attention_output(frame_out, gp, attended, ln_eps=AGG_LN_EPS, dtype=dtype)
        inter = inter.at[keep_row[layer]].set(jnp.concatenate([frame_out, x], -1), mode="drop")
        return x, inter

    num_tokens = first.tokens.shape[0]
    inter = jnp.zeros((len(kept), num_tokens, 2 * cfg.embed_dim), jnp.float32)
    x, inter = global_block(0, first.tokens, first.qkv, _layer_params(p, 0)[1], inter)

    def layer(carry, layer_idx):
        x, _, inter = carry
        fp, gp = _layer_params(p, layer_idx)
        frame_out, qkv = _projections(cfg, x, fp, gp, first.rope, dtype, backend)
        x, inter = global_block(layer_idx, frame_out, qkv, gp, inter)
        return (x, frame_out, inter), frame_rows(qkv.k, qkv.v)

    # The K/V buffers in `history` are only read inside the layer loop (a loop
    # invariant); the rows of all layers come out of it for the caller to write once.
    body = jax.checkpoint(layer) if remat else layer
    (x, frame_out, inter), (k_rest, v_rest) = jax.lax.scan(body, (x, first.tokens, inter), jnp.arange(1, cfg.depth))
    k0, v0 = frame_rows(first.qkv.k, first.qkv.v)
    return AggregatorOutput(
        dpt_tokens=inter
        if kept == list(cfg.dpt_layers)
        else inter[np.asarray([kept.index(i) for i in cfg.dpt_layers])],
        last_tokens=jnp.concatenate([frame_out, x], -1),
        k_rows=jnp.concatenate([k0[None], k_rest]),
        v_rows=jnp.concatenate([v0[None], v_rest]),
        layer_tokens=inter if every_layer else None,
    )
