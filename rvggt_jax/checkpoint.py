"""Loading parameters: `load(path) -> (config, params)`.

Accepts our converted `.safetensors` (config in its metadata) and, by converting in
memory, the official `.pth` or `.safetensors` checkpoint.
"""

from pathlib import Path

import jax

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
    # (hundreds for the full model); a transfer gives the same values without one. Every
    # leaf is memory the loader allocated and filled (never a view of the file), so the
    # weights cannot change if the file is written over, even where device_put shares it.
    return cfg, jax.device_put(params)
