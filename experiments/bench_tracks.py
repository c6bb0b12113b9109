"""Cost of the COLMAP tracks (`app.scene_tracks`): points x frames depth-consistency checks.

  python -m experiments.bench_tracks --points 1000000 --frames 200 --size 518 392

A constructed scene, no model: a wall at z = 5 (with a gentle relief) seen by cameras
panning sideways; the points are a random subset of every frame's pixels unprojected
with the frame's depth. Their depth maps go through the real `PointSpool` (float16 on
disk, one frame read back at a time). Times (1) the consistency pass alone, every frame
against the points of the cells it can see (`image_observations`; `--every-point`: against
every point, as before the cells), and (2) the whole binary model written
(`scene_model.write_colmap`: images.bin, the track transposition, points3D.bin), and
prints one JSON line with the observation count, the files' size and the CPU.
"""

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from rvggt_jax.app import exports, scene_model, scene_tracks


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def scene(frames: int, hw: tuple[int, int], span: float):
    """(k [3, 3], w2c [T, 3, 4], depth float32 [T, H, W]): cameras along x over `span`."""
    h, w = hw
    k = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]])
    w2c = np.zeros((frames, 3, 4))
    w2c[:, :, :3] = np.eye(3)
    w2c[:, 0, 3] = -np.linspace(0, span, frames)
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    depth = np.empty((frames, h, w), np.float32)
    for t in range(frames):
        x = (u - k[0, 2]) / k[0, 0] * 5 - w2c[t, 0, 3]  # the wall's x under each pixel (approx.)
        depth[t] = 5 + 0.05 * np.sin(x) + 0 * v
    return k, w2c, depth


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", type=int, nargs=2, default=[518, 392], metavar=("W", "H"))
    ap.add_argument("--span", type=float, default=20.0, help="camera travel along x (wall units; 5 = its distance)")
    ap.add_argument(
        "--every-point",
        action="store_true",
        help="visit every point in every frame (no cell culling: the cost before it)",
    )
    ap.add_argument("--out", default=None, help="folder for the spools and the model (default: a temporary one)")
    args = ap.parse_args(argv)
    w, h = args.size
    k, w2c, depth = scene(args.frames, (h, w), args.span)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(dir=args.out) as folder:
        out = Path(folder)
        spool = exports.PointSpool(out)
        for t in range(args.frames):
            spool.add_depth(depth[t])
        # A random subset of every frame's pixels, unprojected with its depth.
        flat = rng.choice(args.frames * h * w, args.points, replace=False)
        frame, rest = np.divmod(flat, h * w)
        v, u = np.divmod(rest, w)
        z = depth[frame, v, u].astype(np.float64)
        cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)
        xyz = (cam - w2c[frame, :, 3]).astype(np.float32)  # rotation-free cameras: world = cam - t
        if not args.every_point:  # numbered cell by cell, as the export numbers them
            order = scene_tracks.cell_order(xyz)
            xyz, frame, u, v = xyz[order], frame[order], u[order], v[order]
        t0 = time.perf_counter()
        points = scene_tracks.TrackPoints.of(xyz, frame, np.stack([u, v], 1))
        cells_s = time.perf_counter() - t0
        if args.every_point:
            object.__setattr__(points, "candidates", lambda *a: np.arange(len(points)))
        views = [scene_model.View(f"f{t:05d}.png", w2c[t], k, (h, w)) for t in range(args.frames)]

        def observe(t, pose=None):
            return scene_tracks.image_observations(points, t, w2c[t] if pose is None else pose, k, spool.depth(t))

        t0 = time.perf_counter()
        observations = sum(len(observe(t).point) for t in range(args.frames))
        consistency_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        model = scene_model.write_colmap(out, views, xyz, np.zeros((len(xyz), 3), np.uint8), observe)
        write_s = time.perf_counter() - t0
        size = sum((out / name).stat().st_size for name in model.files[:3])
        spool.close()
    row = {
        "points": args.points,
        "frames": args.frames,
        "size_wh": [w, h],
        "observations": observations,
        "mean_track_length": observations / args.points,
        "culling": not args.every_point,
        "cells_s": round(cells_s, 2),
        "consistency_s": round(consistency_s, 2),
        "consistency_ns_per_point_frame": round(1e9 * consistency_s / (args.points * args.frames), 2),
        "write_colmap_s": round(write_s, 2),
        "model_bytes": size,
        "cpu": _cpu(),
    }
    print(json.dumps(row))


if __name__ == "__main__":
    main()
