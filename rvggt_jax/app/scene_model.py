"""The scene as the 3D tools read it: a COLMAP model and a nerfstudio `transforms.json`.

Layout (COLMAP's own, which gsplat and nerfstudio open as is):

    colmap/images/NAME.png               the model's input frames (written while streaming)
    colmap/sparse/0/cameras.bin          one PINHOLE camera per image
    colmap/sparse/0/images.bin           each image's pose (world-to-camera) and camera
    colmap/sparse/0/points3D.bin         the exported point cloud (no tracks)
    transforms.json                      nerfstudio: per frame file_path, OpenGL c2w, fl_x ... h

`text=True` writes the same model as COLMAP's .txt files. Principal points are written in
COLMAP's (and nerfstudio's) convention, a pixel's centre at +0.5; the tool's K (cameras.json)
keeps OpenCV's, centres at integers. A camera with a non-finite
pose or a focal length that is not finite and positive (random weights make them) is
left out of both, with a warning: no tool can read it.
"""

import dataclasses
import json
import struct
import sys
from pathlib import Path

import numpy as np

from rvggt_jax.files import atomic_open, atomic_write, make_dirs
from rvggt_jax.pose import rotation_to_quaternion_wxyz

SPARSE = "colmap/sparse/0"
PINHOLE = 1  # COLMAP's model id
# COLMAP (x right, y down, z forward) to nerfstudio / OpenGL (x right, y up, z back) camera axes.
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class View:
    """One image of the model: its file name in colmap/images/, w2c float [3, 4],
    K float [3, 3] (model pixels) and size (H, W)."""

    name: str
    w2c: np.ndarray
    k: np.ndarray
    hw: tuple[int, int]

    @property
    def usable(self) -> bool:
        fx, fy, cx, cy = self.k[0, 0], self.k[1, 1], self.k[0, 2], self.k[1, 2]
        return bool(np.isfinite(self.w2c).all() and np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0)

    @property
    def pinhole(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in COLMAP's and nerfstudio's convention: a pixel's centre at +0.5
        (K has OpenCV's, centres at integers: cx + 0.5)."""
        return float(self.k[0, 0]), float(self.k[1, 1]), float(self.k[0, 2]) + 0.5, float(self.k[1, 2]) + 0.5


def _usable(views: list[View]) -> list[tuple[int, View]]:
    """(COLMAP id, view) of every usable view (ids 1-based, by frame order); warns once
    about the rest."""
    kept = [(i + 1, v) for i, v in enumerate(views) if v.usable]
    left_out = [v.name for v in views if not v.usable]
    if left_out:
        print(
            f"warning: scene model: left out {len(left_out)} camera(s) with non-finite or non-positive values "
            f"(first: {left_out[0]})",
            file=sys.stderr,
        )
    return kept


def write_colmap(out_dir: Path, views: list[View], xyz: np.ndarray, rgb: np.ndarray, text: bool = False) -> list[str]:
    """The COLMAP model of `views` and the points xyz [n, 3] with colours uint8 [n, 3]
    into out_dir/colmap/sparse/0/; returns the files written (relative to out_dir)."""
    folder = out_dir / SPARSE
    make_dirs(folder)
    kept = _usable(views)
    if text:
        _write_text(folder, kept, xyz, rgb)
        names = ["cameras.txt", "images.txt", "points3D.txt"]
    else:
        _write_binary(folder, kept, xyz, rgb)
        names = ["cameras.bin", "images.bin", "points3D.bin"]
    return [f"{SPARSE}/{n}" for n in names]


def _pose(view: View) -> tuple[np.ndarray, np.ndarray]:
    return rotation_to_quaternion_wxyz(view.w2c[:3, :3]), view.w2c[:3, 3]


def _write_binary(folder: Path, kept: list[tuple[int, View]], xyz: np.ndarray, rgb: np.ndarray) -> None:
    cams = [struct.pack("<Q", len(kept))]
    imgs = [struct.pack("<Q", len(kept))]
    for i, view in kept:
        h, w = view.hw
        cams.append(struct.pack("<iiQQ4d", i, PINHOLE, w, h, *view.pinhole))
        q, t = _pose(view)
        name = view.name.encode() + b"\0"
        imgs.append(struct.pack("<i4d3di", i, *q, *t, i) + name + struct.pack("<Q", 0))  # no 2D points
    atomic_write(folder / "cameras.bin", b"".join(cams))
    atomic_write(folder / "images.bin", b"".join(imgs))
    # point3D_id, xyz, rgb, error, track length 0: packed, 51 bytes a point
    record = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track", "<u8")])
    with atomic_open(folder / "points3D.bin") as f:
        f.write(struct.pack("<Q", len(xyz)))
        for start in range(0, len(xyz), 1 << 16):  # a block at a time: never one object per point
            block = np.zeros(min(1 << 16, len(xyz) - start), record)
            block["id"] = np.arange(start + 1, start + 1 + len(block))
            block["xyz"] = xyz[start : start + len(block)]
            block["rgb"] = rgb[start : start + len(block)]
            f.write(block.tobytes())


def _write_text(folder: Path, kept: list[tuple[int, View]], xyz: np.ndarray, rgb: np.ndarray) -> None:
    cams = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[fx, fy, cx, cy]"]
    imgs = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# (second line per image: no 2D points)"]
    for i, view in kept:
        h, w = view.hw
        cams.append(f"{i} PINHOLE {w} {h} " + " ".join(f"{p:.17g}" for p in view.pinhole))
        q, t = _pose(view)
        imgs.append(f"{i} " + " ".join(f"{v:.17g}" for v in (*q, *t)) + f" {i} {view.name}")
        imgs.append("")
    atomic_write(folder / "cameras.txt", "\n".join(cams) + "\n")
    atomic_write(folder / "images.txt", "\n".join(imgs) + "\n")
    with atomic_open(folder / "points3D.txt") as f:
        f.write(b"# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n")
        for start in range(0, len(xyz), 1 << 16):  # formatted a block at a time, never one string per point
            stop = start + len(xyz[start : start + (1 << 16)])
            block = np.column_stack(
                [np.arange(start + 1, stop + 1), xyz[start:stop].astype(np.float64), rgb[start:stop]]
            )
            np.savetxt(f, block, fmt="%d %.9g %.9g %.9g %d %d %d 0")


def transforms_json(views: list[View], ply_path: str = "points.ply", image_folder: str = "colmap/images") -> str:
    """nerfstudio's transforms.json (for a folder holding it, `image_folder` and the
    points): per usable frame its image, its camera-to-world in nerfstudio's OpenGL axes
    and its pinhole intrinsics."""
    frames = []
    for view in (v for v in views if v.usable):  # the COLMAP model's warning covers the rest
        c2w = np.eye(4)
        rot = view.w2c[:3, :3]
        c2w[:3, :3] = rot.T
        c2w[:3, 3] = -rot.T @ view.w2c[:3, 3]
        fx, fy, cx, cy = view.pinhole
        h, w = view.hw
        frames.append(
            {
                "file_path": f"{image_folder}/{view.name}",
                "transform_matrix": (c2w @ OPENCV_TO_OPENGL).tolist(),
                "fl_x": fx,
                "fl_y": fy,
                "cx": cx,
                "cy": cy,
                "w": int(w),
                "h": int(h),
            }
        )
    return json.dumps({"camera_model": "PINHOLE", "ply_file_path": ply_path, "frames": frames}, indent=1)
