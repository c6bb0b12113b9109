"""The initialisation a model trains from (`rvggt train` without --weights).

`rvggt_jax.init_params` is the parity tests' init: layer scales of 0.5 and unit-scale
tokens, so that every path visibly moves the outputs. Trained from, it collapses: the
residual streams start an order of magnitude larger than the signal, and the first
thing the optimiser learns is to shrink what depends on the input, until every frame
gets one depth map and one pose (BENCHMARKS.md, "training from the test init").

This init is the official one's shape (facebookresearch/vggt `aggregator.py`, DINOv2's
`init_weights_vit_timm`, PyTorch's layer defaults), so every residual block starts near
the identity and a block's contribution grows only as it helps:
  - layer scales (ls1, ls2) 0.01 (VGGT's `init_values`);
  - the camera and register tokens N(0, 1e-6) (VGGT), DINO's cls and registers
    N(0, 1e-6) (distinct, so the registers do not train as one), its position embedding
    N(0, 0.02) clipped at 2 sigma;
  - linear kernels N(0, 0.02) clipped at 2 sigma (timm's truncated normal, tighter),
    biases zero (PyTorch draws them), layer norms one and zero;
  - convolution kernels (the DPT heads, the patch projection) U(+-1/sqrt(fan_in)),
    PyTorch's `Conv2d` / `ConvTranspose2d` default.
"""

import jax
import numpy as np

from rvggt_jax.config import ModelConfig
from rvggt_jax.params import Params, flatten, param_shapes, unflatten

LAYER_SCALE = 0.01
TOKEN_STD = 1e-6
LINEAR_STD = 0.02


def _conv_fan_in(name: str, shape: tuple[int, ...]) -> int:
    """A 4-d kernel's fan-in: [kh, kw, in, out], except ConvTranspose [in, s, s, out]
    (the DPT's two upsampling resize layers), whose PyTorch fan-in is its weight's dim 1."""
    if "resize_layers/0" in name or "resize_layers/1" in name:
        return int(shape[-1] * shape[1] * shape[2])
    return int(shape[0] * shape[1] * shape[2])


def training_params(cfg: ModelConfig, key: jax.Array) -> Params:
    """float32 parameters of `cfg` to train from (the module docstring's init),
    deterministic in `key`."""
    flat = flatten(param_shapes(cfg))
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    out = {}
    for name, shape in sorted(flat.items()):
        leaf = name.rsplit("/", 1)[-1]
        if leaf in ("ls1", "ls2"):
            v = np.full(shape, LAYER_SCALE)
        elif leaf == "scale":
            v = np.ones(shape)
        elif leaf == "bias":
            v = np.zeros(shape)
        elif leaf == "kernel" and len(shape) == 4:
            bound = 1.0 / np.sqrt(_conv_fan_in(name, shape))
            v = rng.uniform(-bound, bound, shape)
        elif leaf == "kernel":
            v = np.clip(rng.standard_normal(shape), -2.0, 2.0) * LINEAR_STD
        elif leaf == "pos_embed":
            v = np.clip(rng.standard_normal(shape), -2.0, 2.0) * LINEAR_STD
        elif leaf == "empty_pose_tokens":
            v = np.zeros(shape)  # VGGT's: zeros
        else:  # camera_token, register_token, DINO's cls_token and register_tokens
            v = rng.standard_normal(shape) * TOKEN_STD
        out[name] = jax.device_put(v.astype(np.float32))  # a transfer: jnp.asarray compiles one per shape
    return unflatten(out)
