"""Loading parameters: `load(path) -> (config, params)`.

Accepts our converted `.safetensors` (config in its metadata) and, by converting in
memory, the official `.pth` or `.safetensors` checkpoint.
"""

import json
from pathlib import Path

import jax

from rvggt_jax.config import DEFAULT_WIDTH, ModelConfig

# Weights that ship inside the package, by the name --weights takes (rvggt_jax/weights/).
PACKAGED = {"synthetic": "synthetic.safetensors"}
PACKAGED_DIR = Path(__file__).parent / "weights"


def resolve(path_or_name: str | Path) -> Path:
    """The file --weights names: a packaged model's (`PACKAGED`) or the path itself."""
    name = str(path_or_name)
    return PACKAGED_DIR / PACKAGED[name] if name in PACKAGED else Path(path_or_name)


def native_width(path_or_name: str | Path) -> int:
    """The input width a model runs at by default: its config's `img_size` (the official
    model's 518, the synthetic model's training width 112), read from a converted file's
    header alone; DEFAULT_WIDTH for any other file, or one that cannot be read (loading
    it reports why)."""
    from rvggt_jax.safetensors_io import SafetensorsFile

    try:
        meta = SafetensorsFile(resolve(path_or_name)).metadata
        return ModelConfig.from_dict(json.loads(meta["config"])).img_size
    except Exception:  # noqa: BLE001 - the load that follows names the problem
        return DEFAULT_WIDTH


def load(path: str | Path, config: ModelConfig | None = None) -> tuple[ModelConfig, dict]:
    """Returns (ModelConfig, params pytree of jax arrays).

    Args:
      path: converted file, an official `.pth` / `.safetensors` checkpoint, or the name of
        a packaged model ("synthetic": trained here on procedural rooms, not the official one).
      config: only needed for official checkpoints of a non-standard size (head counts
        and DPT layers are not visible in tensor shapes).
    """
    from rvggt_jax.porting.convert import load_official  # the official format is read in rvggt_jax.porting

    cfg, params = load_official(resolve(path), config)
    # device_put, not jnp.asarray: the latter compiles a small program per distinct shape
    # (hundreds for the full model); a transfer gives the same values without one. Every
    # leaf is memory the loader allocated and filled (never a view of the file), so the
    # weights cannot change if the file is written over, even where device_put shares it.
    return cfg, jax.device_put(params)
