"""The official image preprocessing, "crop" mode (`utils/load_fn.py`): width 518, height
round(h * 518 / w / 14) * 14 with PIL bicubic, then a centre crop of the height to 518
if taller."""

import numpy as np
from PIL import Image

PATCH = 14
TARGET_WIDTH = 518


def resized_height(input_hw: tuple[int, int], target: int = TARGET_WIDTH) -> int:
    """The height a frame of input_hw (h, w) is resized to, before the crop to `target`."""
    h, w = input_hw
    return round(h * (target / w) / PATCH) * PATCH


def preprocessed_hw(input_hw: tuple[int, int], target: int = TARGET_WIDTH) -> tuple[int, int]:
    """(H, W) of a frame of input_hw after `preprocess`."""
    return min(resized_height(input_hw, target), target), target


def preprocess(rgb: np.ndarray, target: int = TARGET_WIDTH) -> np.ndarray:
    """uint8 [h, w, 3] RGB -> float32 [H, W, 3] in [0, 1] (official crop mode)."""
    h, w = rgb.shape[:2]
    new_h = resized_height((h, w), target)
    if new_h < PATCH:
        raise ValueError(f"frame of {w}x{h} is too flat for a {target}-wide model input")
    img = Image.fromarray(rgb).resize((target, new_h), Image.Resampling.BICUBIC)
    out = np.asarray(img, np.float32) / 255.0
    if new_h > target:
        start = (new_h - target) // 2
        out = out[start : start + target]
    return out
