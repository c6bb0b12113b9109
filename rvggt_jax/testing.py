"""Small random models and inputs shared by tests, benchmarks and the demo."""

import dataclasses
from pathlib import Path

import jax
import numpy as np

from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.params import init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.retrieval import RetrievalConfig

# The suite's canonical small stream: the small model at 28x28 with 4 slots, a budget
# of 3 (anchor 1 + top_k 2), bounded, 4 frames a compiled call. Tests that use exactly
# these share their compiled programs (through the persistent compilation cache, across
# modules and processes), so the suite compiles a handful of programs, not one a test.
SMALL_HW = (28, 28)
SMALL_CAPACITY = 4
SMALL_CHUNK = 4


def small_options(**changes) -> StreamOptions:
    """The canonical small stream's options (`changes` replace fields)."""
    return dataclasses.replace(StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), bounded=True), **changes)


def small_config() -> ModelConfig:
    """A random-weight model small enough for many CPU test runs (preset "small")."""
    return PRESETS["small"][0]


def small_model(seed: int = 0) -> tuple[ModelConfig, dict]:
    """(config, random params) of the "small" preset."""
    cfg = small_config()
    return cfg, init_params(cfg, jax.random.PRNGKey(seed))


def random_frames(t: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """[t, h, w, 3] float32 uniform noise in [0, 1]."""
    return np.random.default_rng(seed).uniform(0, 1, (t, h, w, 3)).astype(np.float32)


def write_images(folder: Path, n: int, size: tuple[int, int] = (70, 56), seed: int = 0) -> Path:
    """n PNG frames of size (W, H): overlapping crops of one random texture, 4 px apart."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (size[1], size[0] + 4 * n, 3), dtype=np.uint8)
    for i in range(n):
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), base[:, 4 * i : 4 * i + size[0]])
    return folder
