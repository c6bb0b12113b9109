"""Loading parameters: `load(path) -> (config, params)`.

Accepts our converted `.safetensors` (config in its metadata) and, by converting in
memory, the official `.pth` or `.safetensors` checkpoint.
"""

from pathlib import Path

import jax
import numpy as np

from rvggt_jax.config import ModelConfig


def load(path: str | Path, config: ModelConfig | None = None) -> tuple[ModelConfig, dict]:
    """Returns (ModelConfig, params pytree of jax arrays).

    Args:
      path: converted file, or an official `.pth` / `.safetensors` checkpoint.
      config: only needed for official checkpoints of a non-standard size (head counts
        and DPT layers are not visible in tensor shapes).
    """
    from weights_convert.convert import load_official  # the converter owns foreign formats

    cfg, params = load_official(path, config)
    # device_put, not jnp.asarray: the latter compiles a small program per distinct shape
    # (hundreds for the full model); a transfer gives the same values without one.
    # A leaf that is a view of a file (a memory map) is copied first: on the CPU device_put
    # may share its memory, and the weights must not change if the file is written over.
    owned = jax.tree.map(lambda a: np.array(a) if _views_a_file(a) else a, params)
    return cfg, jax.device_put(owned)


def _views_a_file(a: np.ndarray) -> bool:
    """Whether `a`'s memory is a file's memory map (a np.memmap anywhere in its bases)."""
    while a is not None:
        if isinstance(a, np.memmap):
            return True
        a = getattr(a, "base", None)
    return False
