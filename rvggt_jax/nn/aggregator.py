"""The StreamVGGT aggregator for one streamed frame (official `models/aggregator.py`).

Per frame: DINOv2 patch tokens, camera + register tokens, then `depth` pairs of a frame
block (attention within the frame) and a global block (attention over the history
frames' cached K/V plus the frame itself). The layer loop is a `lax.scan` over the
stacked block parameters.

Which cached frames the global blocks see is decided once, at global layer 0, by a
caller-supplied `select_history(query_desc)`; every layer reuses that choice, as the
official retrieval does. The buffers are read-only inside the layer loop and this
frame's rows are written once after it. Cached keys are stored in final form (k-norm and RoPE applied):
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


def write_slot(buf, slot, rows, axis):
    """buf with `rows` written at index `slot` of `axis`, in place; a slot >= the axis
    size writes nothing. rows has buf's shape without `axis`."""
    c = buf.shape[axis]
    ok = slot < c
    slot = jnp.minimum(slot, c - 1)
    old = jax.lax.dynamic_slice_in_dim(buf, slot, 1, axis=axis)
    new = jnp.where(ok, jnp.expand_dims(rows.astype(buf.dtype), axis), old)
    return jax.lax.dynamic_update_slice_in_dim(buf, new, slot, axis=axis)


def aggregate(p, cfg: ModelConfig, image, kv_k, kv_v, *, is_first, write_slot_index,
              select_history, dtype=jnp.float32):
    """Runs the aggregator on one frame.

    Args:
      p: params["aggregator"].
      cfg: model config.
      image: [H, W, 3] float in [0, 1].
      kv_k: [L, H, Dh, C, P] per-global-layer cached keys of the C slots (final form),
        head-major with the head dim before the slot axis, so a gather of slots is
        directly the [H, Dh, N * P] operand of q @ k.
      kv_v: [L, H, C, P, Dh] cached values (a gather is the [H, N * P, Dh] operand).
      is_first: bool[] True for frame 0 of the sequence (selects special-token copy 0).
      write_slot_index: int32[] slot that receives this frame's K/V; an index >= C
        writes nothing.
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
        x, _, inter, selection, q_desc, k_desc = carry
        layer_idx, fp, gp = xs
        x = blk.block(x, fp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)[0]
        frame_out = x

        qkv = blk.attention_inputs(x, gp, num_heads=cfg.num_heads, ln_eps=AGG_LN_EPS, dtype=dtype, rope=rope)
        first_layer = layer_idx == 0
        q_desc, k_desc = jax.tree.map(
            lambda new, old: jnp.where(first_layer, new, old), describe(qkv), (q_desc, k_desc))
        selection = jax.lax.cond(first_layer, lambda: select_history(q_desc), lambda: selection)
        slots, slot_mask = selection[0], selection[1]
        # One gather per buffer straight from the flattened rows, so only the N selected
        # frames of this layer are read (slicing the layer first would copy all C).
        n = slots.shape[0]
        L, H, Dh, C, P = kv_k.shape
        k_rows = (layer_idx * H * Dh + jnp.arange(H * Dh))[:, None] * C + slots[None, :]  # [H*Dh, N]
        k_hist = jnp.take(kv_k.reshape(-1, P), k_rows, axis=0, mode="clip").reshape(H, Dh, n * P)
        v_rows = (layer_idx * H + jnp.arange(H))[:, None] * C + slots[None, :]  # [H, N]
        v_hist = jnp.take(kv_v.reshape(-1, P * Dh), v_rows, axis=0, mode="clip").reshape(H, n * P, Dh)
        history = [(k_hist, v_hist, jnp.repeat(slot_mask, P))]
        x = blk.attention_output(x, gp, qkv, ln_eps=AGG_LN_EPS, dtype=dtype, history=history)
        inter = inter.at[keep_slot[layer_idx]].set(jnp.concatenate([frame_out, x], -1), mode="drop")
        new_kv = (jnp.transpose(qkv["k"], (1, 2, 0)).astype(kv_k.dtype),  # [H, Dh, P]
                  jnp.swapaxes(qkv["v"], 0, 1).astype(kv_v.dtype))  # [H, P, Dh]
        return (x, frame_out, inter, selection, q_desc, k_desc), new_kv

    inter0 = jnp.zeros((4, num_tokens, 2 * cfg.embed_dim), jnp.float32)
    carry0 = (x, x, inter0, sel0, desc0, desc0)
    xs = (jnp.arange(cfg.depth), p["frame_blocks"], p["global_blocks"])
    # The K/V buffers are only read inside the layer loop (a loop invariant); this frame's
    # rows of all layers come out of it and are written after it with one in-place update
    # per buffer. Writing inside the loop made XLA copy both buffers at every layer.
    (x, frame_out, inter, selection, q_desc, k_desc), (k_new, v_new) = jax.lax.scan(layer, carry0, xs)
    kv_k = write_slot(kv_k, write_slot_index, k_new, axis=3)  # k_new [L, H, Dh, P]
    kv_v = write_slot(kv_v, write_slot_index, v_new, axis=2)  # v_new [L, H, P, Dh]
    return {
        "dpt_tokens": inter,
        "last_tokens": jnp.concatenate([frame_out, x], -1),
        "kv_k": kv_k,
        "kv_v": kv_v,
        "key_desc": k_desc,
        "query_desc": q_desc,
        "selection": selection[2],
    }
