"""The StreamVGGT aggregator for one streamed frame (official `models/aggregator.py`).

Per frame: DINOv2 patch tokens, camera + register tokens, then `depth` pairs of a frame
block (attention within the frame) and a global block (attention over the history
frames' cached K/V plus the frame itself). The layer loop is a `lax.scan` over the
stacked block parameters; the K/V buffers of the stream state ride in its carry and
are written in place.

Which cached frames the global blocks see is decided once, at global layer 0, by a
caller-supplied `select_history(query_desc)`; every layer reuses that choice, as the
official retrieval does. Cached keys are stored in final form (k-norm and RoPE applied):
both are per-token functions, so this equals the official "cache raw k, normalise the
concatenation" while doing the work once per frame.
"""

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.config import ModelConfig
from rvggt_jax.nn import block as blk
from rvggt_jax.nn.dino import patch_tokens
from rvggt_jax.nn.rope import rope_tables, token_positions

AGG_LN_EPS = 1e-5


def aggregate(p, cfg: ModelConfig, image, kv_k, kv_v, *, is_first, write_slot,
              select_history, dtype=jnp.float32):
    """Runs the aggregator on one frame.

    Args:
      p: params["aggregator"].
      cfg: model config.
      image: [H, W, 3] float in [0, 1].
      kv_k, kv_v: [L, C, P, H, Dh] per-global-layer cached keys (final form) and values
        of the C history slots.
      is_first: bool[] True for frame 0 of the sequence (selects special-token copy 0).
      write_slot: int32[] slot that receives this frame's K/V; an index >= C writes
        nothing.
      select_history: fn(query_desc [H, Dh]) -> (slots [N] int32, mask [N] bool, info
        pytree). Called once, at global layer 0.
      dtype: matmul dtype (K/V are stored in kv_k.dtype).
    Returns:
      dict with "dpt_tokens" [4, P, 2C] (layers cfg.dpt_layers), "last_tokens" [P, 2C],
      "kv_k", "kv_v" (updated), "key_desc" [H, Dh] (this frame's layer-0 descriptor:
      patch mean of the raw key), "query_desc" [H, Dh] and "selection" (info of
      select_history).
    """
    H, W, _ = image.shape
    h, w = H // cfg.patch_size, W // cfg.patch_size
    ns = cfg.num_special_tokens
    patches = patch_tokens(p["patch_embed"], cfg, image, dtype)  # [h*w, C]
    copy = jnp.where(is_first, 0, 1)
    special = jnp.concatenate([p["camera_token"][copy], p["register_token"][copy]], axis=0)
    x = jnp.concatenate([special.astype(jnp.float32), patches], axis=0)  # [P, C]
    num_tokens = x.shape[0]
    rope = rope_tables(token_positions(h, w, ns), cfg.head_dim)

    # Layer -> slot of the DPT intermediate buffer (4 = not kept; dropped on write).
    keep_slot = np.full((cfg.depth,), 4, np.int32)
    for i, layer in enumerate(cfg.dpt_layers):
        keep_slot[layer] = i
    keep_slot = jnp.asarray(keep_slot)

    def describe(qkv):
        # [H, Dh] patch-token means (special tokens excluded), float32.
        return (qkv["q_normed"][ns:].astype(jnp.float32).mean(axis=0),
                qkv["k_raw"][ns:].astype(jnp.float32).mean(axis=0))

    sel_shape = jax.eval_shape(select_history, jax.ShapeDtypeStruct((cfg.num_heads, cfg.head_dim), jnp.float32))
    sel0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), sel_shape)
    desc0 = jnp.zeros((cfg.num_heads, cfg.head_dim), jnp.float32)

    def layer(carry, xs):
        x, _, kv_k, kv_v, inter, selection, q_desc, k_desc = carry
        layer_idx, fp, gp = xs
        x = blk.block(x, fp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)[0]
        frame_out = x

        qkv = blk.attention_inputs(x, gp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)
        first_layer = layer_idx == 0
        q_desc, k_desc = jax.tree.map(
            lambda new, old: jnp.where(first_layer, new, old), describe(qkv), (q_desc, k_desc))
        selection = jax.lax.cond(first_layer, lambda: select_history(q_desc), lambda: selection)
        slots, slot_mask = selection[0], selection[1]
        k_hist = jnp.take(kv_k[layer_idx], slots, axis=0, mode="clip")  # [N, P, H, Dh]
        v_hist = jnp.take(kv_v[layer_idx], slots, axis=0, mode="clip")
        n = slots.shape[0]
        history = (
            k_hist.reshape(n * num_tokens, cfg.num_heads, cfg.head_dim),
            v_hist.reshape(n * num_tokens, cfg.num_heads, cfg.head_dim),
            jnp.repeat(slot_mask, num_tokens),
        )
        x = blk.attention_output(x, gp, qkv, ln_eps=AGG_LN_EPS, dtype=dtype, history=history)

        kv_k = kv_k.at[layer_idx, write_slot].set(qkv["k"].astype(kv_k.dtype), mode="drop")
        kv_v = kv_v.at[layer_idx, write_slot].set(qkv["v"].astype(kv_v.dtype), mode="drop")
        inter = inter.at[keep_slot[layer_idx]].set(jnp.concatenate([frame_out, x], -1), mode="drop")
        return (x, frame_out, kv_k, kv_v, inter, selection, q_desc, k_desc), None

    inter0 = jnp.zeros((4, num_tokens, 2 * cfg.embed_dim), jnp.float32)
    carry0 = (x, x, kv_k, kv_v, inter0, sel0, desc0, desc0)
    xs = (jnp.arange(cfg.depth), p["frame_blocks"], p["global_blocks"])
    (x, frame_out, kv_k, kv_v, inter, selection, q_desc, k_desc), _ = jax.lax.scan(layer, carry0, xs)
    return {
        "dpt_tokens": inter,
        "last_tokens": jnp.concatenate([frame_out, x], -1),
        "kv_k": kv_k,
        "kv_v": kv_v,
        "key_desc": k_desc,
        "query_desc": q_desc,
        "selection": selection[2],
    }
