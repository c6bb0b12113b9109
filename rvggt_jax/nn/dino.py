"""DINOv2 ViT patch embedding (official `layers/vision_transformer.py`, block_chunks=0)."""

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from rvggt_jax.config import IMAGE_MEAN, IMAGE_STD, ModelConfig
from rvggt_jax.nn import layers
from rvggt_jax.nn.block import self_block
from rvggt_jax.nn.history_attention import Backend, attend_frame
from rvggt_jax.params import Params

DINO_LN_EPS = 1e-6


def position_embedding(p: Params, cfg: ModelConfig, h: int, w: int) -> jax.Array:
    """[1 + h*w, D] position embedding for an h x w patch grid.

    The pretrained G x G grid is used as is only for a square image with G x G patches;
    otherwise it is resized with bicubic + antialias (as torch with `size=` given), in
    float32. Without antialias the result is off by O(1).
    """
    g = cfg.pos_embed_grid
    pe = p["pos_embed"].astype(jnp.float32)
    if h == g and w == g:
        return pe
    grid = pe[1:].reshape(g, g, -1)
    grid = jax.image.resize(grid, (h, w, grid.shape[-1]), method="bicubic", antialias=True)
    return jnp.concatenate([pe[:1], grid.reshape(h * w, -1)], axis=0)


def patch_tokens(
    p: Params, cfg: ModelConfig, image: jax.Array, dtype: DTypeLike = jnp.float32, backend: Backend = "xla"
) -> jax.Array:
    """DINOv2 features of one image.

    Args:
      p: params["aggregator"]["patch_embed"].
      cfg: model config.
      image: [H, W, 3] float in [0, 1], H and W multiples of the patch size.
      dtype: matmul dtype.
      backend: the attention backend (`history_attention.attend_frame`).
    Returns:
      [h*w, D] normalised patch tokens (DINO's cls/register outputs are discarded).
    """
    H, W, _ = image.shape
    ps = cfg.patch_size
    h, w = H // ps, W // ps
    x = (image.astype(jnp.float32) - jnp.asarray(IMAGE_MEAN, jnp.float32)) / jnp.asarray(IMAGE_STD, jnp.float32)
    # Patchify = conv k=s=patch: [h, p, w, p, 3] -> [h*w, p, p, 3].
    patches = x.reshape(h, ps, w, ps, 3).transpose(0, 2, 1, 3, 4).reshape(h * w, ps, ps, 3)
    tok = jnp.einsum(
        "nabc,abcd->nd",
        patches.astype(dtype),
        p["proj"]["kernel"].astype(dtype),
        precision=layers.matmul_precision(dtype),
        preferred_element_type=jnp.float32,
    ) + p["proj"]["bias"].astype(jnp.float32)
    x = jnp.concatenate([p["cls_token"].astype(jnp.float32)[None], tok], axis=0)
    x = x + position_embedding(p, cfg, h, w)
    r = cfg.num_register_tokens
    x = jnp.concatenate([x[:1], p["register_tokens"].astype(jnp.float32), x[1:]], axis=0)

    def body(x, bp):
        attend = lambda qkv: attend_frame(qkv, dtype, backend)  # noqa: E731
        return self_block(x, bp, num_heads=cfg.vit_heads, ln_eps=DINO_LN_EPS, attend=attend, dtype=dtype), None

    x, _ = jax.lax.scan(body, x, p["blocks"])
    x = layers.layer_norm(x, p["norm"], DINO_LN_EPS)
    return x[1 + r :]
