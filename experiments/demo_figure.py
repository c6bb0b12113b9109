"""The README's picture: what `rvggt demo` reconstructs, beside the renderer's truth.

  rvggt demo --out demo_out && python -m experiments.demo_figure demo_out docs/demo_synthetic.png

Rows: four of the demo's input frames; the depth the model wrote (depth/*.png); the true
depth of the same frames (each pair of depth maps coloured on one median-scaled range); and
the demo's preview.png (the point cloud seen from above the first camera) beside the true
and predicted camera paths seen from above (true black, predicted red, Sim(3)-aligned).
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from rvggt_jax.data import scenes
from rvggt_jax.demo import DEMO_SEED, DEMO_SIZE
from rvggt_jax.eval.pose_metrics import umeyama_sim3

SCALE = 2  # each 84x112 tile drawn at 168x224


def _tile(img: np.ndarray) -> np.ndarray:
    return cv2.resize(img, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)


def _colour(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    x = np.clip((depth - lo) / (hi - lo), 0, 1)
    return cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)


def _paths(pred: np.ndarray, true: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    rot, t, s = umeyama_sim3(pred, true)
    pred = s * pred @ rot.T + t
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    xz = np.concatenate([true[:, [0, 2]], pred[:, [0, 2]]])
    lo, hi = xz.min(0), xz.max(0)
    span = max(hi - lo) * 1.1 + 1e-9

    def px(p):
        q = (p[:, [0, 2]] - (lo + hi) / 2) / span
        return np.stack([w / 2 + q[:, 0] * (w - 20), h / 2 + q[:, 1] * (h - 20)], -1).astype(np.int32)

    cv2.polylines(img, [px(true)], False, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.polylines(img, [px(pred)], False, (0, 0, 220), 2, cv2.LINE_AA)
    cv2.putText(img, "cameras from above: true / predicted", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    out_dir, png = Path(argv[0]), Path(argv[1])
    frames = json.loads((out_dir / "cameras.json").read_text())["frames"]
    n = len(frames)
    seq = scenes.sequence(DEMO_SEED, n, DEMO_SIZE, path="loop", laps=1.5)
    pick = np.linspace(0, n - 1, 4).astype(int)
    rows = [[], [], []]
    for i in pick:
        pred = cv2.imread(str(out_dir / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
        true = seq.depth[i].astype(np.float64)
        pred = pred * np.median(true) / np.median(pred[pred > 0])
        lo, hi = np.percentile(true, 2), np.percentile(true, 98)
        rows[0].append(_tile(cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2BGR)))
        rows[1].append(_tile(_colour(pred, lo, hi)))
        rows[2].append(_tile(_colour(true, lo, hi)))
    grid = np.concatenate([np.concatenate(r, 1) for r in rows], 0)
    preview = cv2.imread(str(out_dir / "preview.png"))
    width = grid.shape[1] // 2
    preview = cv2.resize(preview, (width, int(preview.shape[0] * width / preview.shape[1])))
    c2w = np.stack([np.asarray(f["c2w"])[:3] for f in frames])
    paths = _paths(c2w[:, :, 3], seq.c2w[:, :3, 3], preview.shape[:2])
    bottom = np.concatenate([preview, paths], 1)
    bottom = np.pad(bottom, ((0, 0), (0, grid.shape[1] - bottom.shape[1]), (0, 0)), constant_values=255)
    labels = np.full((24, grid.shape[1], 3), 255, np.uint8)
    text = "input frames | depth written by rvggt demo (median-scaled) | true depth"
    cv2.putText(labels, text, (8, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.imwrite(str(png), np.concatenate([labels, grid, bottom], 0))


if __name__ == "__main__":
    main()
