"""A built-in default run: a procedurally rendered sequence through a tiny random model."""

import numpy as np


def synthetic_sequence(t: int = 12, h: int = 56, w: int = 70, seed: int = 0) -> np.ndarray:
    """[t, h, w, 3] float32 frames of a textured plane seen by a sliding camera."""
    rng = np.random.default_rng(seed)
    texture = rng.uniform(0, 1, (h * 2, w * 3, 3)).astype(np.float32)
    yy, xx = np.mgrid[0 : h * 2, 0 : w * 3]
    texture *= (0.6 + 0.4 * ((yy // 7 + xx // 7) % 2))[..., None]
    frames = []
    for i in range(t):
        dx = int(i * (w * 2 - 1) / max(t - 1, 1))
        frames.append(texture[h // 2 : h // 2 + h, dx : dx + w])
    return np.stack(frames).astype(np.float32)
