"""The built-in default run: a procedural room, rendered here, through the model trained
here on such rooms (`--weights synthetic`, shipped in the package; not the official model)."""

import numpy as np

from rvggt_jax.data import scenes
from rvggt_jax.presets import PRESETS

DEMO_SEED = 900_101  # a room none of the training runs drew
DEMO_SIZE = PRESETS["synthetic"][1]  # the synthetic model's own frame size (84x112)


def demo_sequence(frames: int = 24, seed: int = DEMO_SEED) -> np.ndarray:
    """[frames, 84, 112, 3] float32 frames in [0, 1]: a camera walking a loop round a
    furnished room one and a half times (so it comes back to where it began)."""
    seq = scenes.sequence(seed, frames, DEMO_SIZE, path="loop", laps=1.5)
    return seq.images.astype(np.float32) / 255.0
