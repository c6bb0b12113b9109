"""Small models and inputs shared by tests, benchmarks and the demo."""

import jax
import numpy as np

from rvggt_jax.config import ModelConfig
from rvggt_jax.params import init_params


def small_config() -> ModelConfig:
    """A random-weight model small enough for many CPU test runs."""
    return ModelConfig(embed_dim=32, depth=2, num_heads=2, vit_dim=32, vit_depth=1, vit_heads=2,
                       cam_trunk_depth=1, cam_heads=2, dpt_features=16, dpt_out_channels=(8, 16, 16, 16),
                       dpt_layers=(0, 1, 1, 1), img_size=56)


def small_model(seed: int = 0):
    cfg = small_config()
    return cfg, init_params(cfg, jax.random.PRNGKey(seed))


def random_frames(t, h, w, seed=0):
    """[t, h, w, 3] float32 uniform noise in [0, 1]."""
    return np.random.default_rng(seed).uniform(0, 1, (t, h, w, 3)).astype(np.float32)
