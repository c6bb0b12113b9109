"""DPT dense heads (official `heads/dpt_head.py`): depth and world points.

Runs in float32 (the official code disables autocast for the heads). Feature maps are
channels-last [h, w, C]. All resize targets are static Python ints.
"""

import jax
import jax.numpy as jnp
import numpy as np

from rvggt_jax.config import ModelConfig
from rvggt_jax.nn import layers
from rvggt_jax.params import Params

DPT_LN_EPS = 1e-5
POS_EMBED_RATIO = 0.1


def _sincos(dim, pos):
    """[M, dim] sin/cos embedding of positions pos [M] (float64, as the official code)."""
    omega = np.arange(dim // 2, dtype=np.float64) / (dim / 2.0)
    omega = 1.0 / 100.0**omega
    out = pos.astype(np.float64)[:, None] * omega[None, :]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def uv_pos_embed(h: int, w: int, channels: int, aspect_ratio: float) -> np.ndarray:
    """[h, w, channels] float32 constant: the DPT sinusoidal uv embedding times 0.1."""
    diag = (aspect_ratio**2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = np.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, dtype=np.float32)
    ys = np.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, dtype=np.float32)
    uu, vv = np.meshgrid(xs, ys, indexing="xy")  # [h, w]
    emb_x = _sincos(channels // 2, uu.reshape(-1))
    emb_y = _sincos(channels // 2, vv.reshape(-1))
    emb = np.concatenate([emb_x, emb_y], axis=-1).astype(np.float32).reshape(h, w, channels)
    return (emb * np.float32(POS_EMBED_RATIO)).astype(np.float32)


def _add_pos_embed(x, image_hw):
    h, w, c = x.shape
    return x + jnp.asarray(uv_pos_embed(h, w, c, image_hw[1] / image_hw[0]))


def _residual_conv_unit(x, p):
    # The official activation is ReLU(inplace=True): its first call overwrites the
    # input, so the skip connection adds relu(x), not x (`heads/dpt_head.py`, ResidualConvUnit).
    x = jax.nn.relu(x)
    out = layers.conv2d(x, p["conv1"], padding=1)
    out = layers.conv2d(jax.nn.relu(out), p["conv2"], padding=1)
    return out + x


def _fusion_block(x, skip, p, out_hw):
    if skip is not None:
        x = x + _residual_conv_unit(skip, p["res_conf_unit1"])
    x = _residual_conv_unit(x, p["res_conf_unit2"])
    x = layers.resize_bilinear_align_corners(x, out_hw)
    return layers.conv2d(x, p["out_conv"])


def dpt_head(p: Params, cfg: ModelConfig, layer_tokens: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
    """Dense prediction for one frame.

    Args:
      p: params["depth_head"] or params["point_head"].
      cfg: model config.
      layer_tokens: [4, P, 2C] aggregator outputs of layers cfg.dpt_layers.
      image_hw: (H, W) static image size.
    Returns:
      [H, W, out_dim] raw head output (before activation).
    """
    H, W = image_hw
    h, w = H // cfg.patch_size, W // cfg.patch_size
    feats = []
    for i in range(4):
        x = layer_tokens[i, cfg.num_special_tokens :]  # [h*w, 2C]
        x = layers.layer_norm(x, p["norm"], DPT_LN_EPS).reshape(h, w, -1)
        x = layers.conv2d(x, p["projects"][str(i)])
        x = _add_pos_embed(x, image_hw)
        if i in (0, 1):
            x = layers.conv_transpose_nonoverlap(x, p["resize_layers"][str(i)])
        elif i == 3:
            x = layers.conv2d(x, p["resize_layers"]["3"], stride=2, padding=1)
        feats.append(x)
    s = p["scratch"]
    rn = [layers.conv2d(f, s[f"layer{i + 1}_rn"], padding=1) for i, f in enumerate(feats)]
    out = _fusion_block(rn[3], None, s["refinenet4"], rn[2].shape[:2])
    out = _fusion_block(out, rn[2], s["refinenet3"], rn[1].shape[:2])
    out = _fusion_block(out, rn[1], s["refinenet2"], rn[0].shape[:2])
    out = _fusion_block(out, rn[0], s["refinenet1"], (2 * rn[0].shape[0], 2 * rn[0].shape[1]))
    out = layers.conv2d(out, s["output_conv1"], padding=1)
    out = layers.resize_bilinear_align_corners(out, (h * cfg.patch_size, w * cfg.patch_size))
    out = _add_pos_embed(out, image_hw)
    out = jax.nn.relu(layers.conv2d(out, s["output_conv2"]["0"], padding=1))
    return layers.conv2d(out, s["output_conv2"]["2"])


def inverse_log(x: jax.Array) -> jax.Array:
    """sign(x) * expm1(|x|)."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def depth_outputs(raw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """[H, W, 2] -> depth [H, W, 1] (exp), confidence [H, W] (1 + exp)."""
    return jnp.exp(raw[..., :1]), 1.0 + jnp.exp(raw[..., 1])


def point_outputs(raw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """[H, W, 4] -> world points [H, W, 3] (inv_log), confidence [H, W] (1 + exp)."""
    return inverse_log(raw[..., :3]), 1.0 + jnp.exp(raw[..., 3])
