"""Named model configurations and their default frame sizes, in one place.

full   the published StreamVGGT (1.2B parameters), 392x518 frames (the paper's size)
mid    C 256, 8 + 8 blocks: a CPU-sized model with the real structure, 112x154
tiny   the reference fixtures' tiny_config.json (their random checkpoint fits it), 56x70
small  the smallest useful model (tests, the demo), 28x28
synthetic  the model trained here on procedural rooms (--weights synthetic), 84x112
"""

from pathlib import Path

from rvggt_jax.config import ModelConfig

_MID = dict(
    embed_dim=256,
    depth=8,
    num_heads=8,
    vit_dim=256,
    vit_depth=6,
    vit_heads=8,
    cam_trunk_depth=2,
    cam_heads=8,
    dpt_features=64,
    dpt_out_channels=(64, 128, 256, 256),
    dpt_layers=(1, 3, 5, 7),
)
_TINY = dict(
    embed_dim=64,
    depth=4,
    num_heads=4,
    vit_dim=64,
    vit_depth=2,
    vit_heads=4,
    cam_trunk_depth=2,
    cam_heads=4,
    dpt_features=32,
    dpt_out_channels=(16, 32, 64, 64),
    dpt_layers=(0, 1, 2, 3),
)
_SMALL = dict(
    embed_dim=32,
    depth=2,
    num_heads=2,
    vit_dim=32,
    vit_depth=1,
    vit_heads=2,
    cam_trunk_depth=1,
    cam_heads=2,
    dpt_features=16,
    dpt_out_channels=(8, 16, 16, 16),
    dpt_layers=(0, 1, 1, 1),
    img_size=56,
)

# The model trained here on procedural rooms (`rvggt train`, MODEL_CARD.md of
# rvggt_jax/weights): C 128, 4 + 4 blocks, trained at 84x112.
_SYNTHETIC = dict(
    embed_dim=128,
    depth=4,
    num_heads=4,
    vit_dim=128,
    vit_depth=1,
    vit_heads=4,
    cam_trunk_depth=1,
    cam_heads=4,
    dpt_features=32,
    dpt_out_channels=(16, 32, 128, 128),
    dpt_layers=(0, 1, 2, 3),
    img_size=112,
)

PRESETS: dict[str, tuple[ModelConfig, tuple[int, int]]] = {
    "full": (ModelConfig.streamvggt(), (392, 518)),
    "mid": (ModelConfig(**_MID), (112, 154)),
    "tiny": (ModelConfig(**_TINY), (56, 70)),
    "small": (ModelConfig(**_SMALL), (28, 28)),
    "synthetic": (ModelConfig(**_SYNTHETIC), (84, 112)),
}


def resolve_config(name_or_path: str | Path) -> ModelConfig:
    """A preset by name, or a config JSON file (the fixtures' format)."""
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)][0]
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"config {name_or_path!r} is neither a preset ({', '.join(PRESETS)}) nor a JSON file")
    return ModelConfig.from_json(path)


def default_size(name: str, fallback: tuple[int, int] = (56, 70)) -> tuple[int, int]:
    """The preset's frame size (H, W), or `fallback` for a JSON config."""
    return PRESETS[name][1] if name in PRESETS else fallback
