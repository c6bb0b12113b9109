"""The scene as the 3D tools read it: a COLMAP model and a nerfstudio `transforms.json`.

Layout (each reader opens it as is, without options):

    images/NAME.png                  the model's input frames (written while streaming)
    sparse/0/cameras.bin             PINHOLE cameras: one shared by every image when one camera
                                     was given (--intrinsics, or a file with one), else one per image
    sparse/0/images.bin              each image's pose (world-to-camera), camera and points2D
    sparse/0/points3D.bin            the exported points, each with its track (`scene_tracks`)
    colmap/sparse/0/*                the same three files (hard links; copies where the disk has none)
    transforms.json                  nerfstudio: per frame file_path images/NAME, OpenGL c2w,
                                     fl_x ... h; applied_transform the identity

    COLMAP (colmap gui / bundle_adjuster ...)  --image_path OUT/images --input_path OUT/sparse/0
    gsplat Parser(data_dir=OUT)                OUT/images + OUT/sparse/0
    nerfstudio ColmapDataParser (data=OUT)     OUT/images + OUT/colmap/sparse/0 (its defaults)
    nerfstudio NerfstudioDataParser (OUT)      OUT/transforms.json; its identity applied_transform
                                               stops it assuming its old COLMAP axis swap

NAME is `exports.colmap_image_name` (valid UTF-8, no whitespace). `text=True` writes the
same model as COLMAP's .txt files. Principal points and points2D are written in COLMAP's
(and nerfstudio's) convention, a pixel's centre at +0.5; the tool's K (cameras.json)
keeps OpenCV's, centres at integers. A camera with a non-finite pose or a focal length
that is not finite and positive (random weights make them) is left out of both, with its
observations, with a warning: no tool can read it.
"""

import dataclasses
import json
import os
import shutil
import struct
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from rvggt_jax import files, reading
from rvggt_jax import output_layout as layout
from rvggt_jax.app.scene_tracks import Observations, TrackSpool
from rvggt_jax.files import atomic_open, atomic_write, make_dirs
from rvggt_jax.pose import rotation_to_quaternion_wxyz

IMAGES = layout.IMAGES
SPARSE = layout.SPARSE  # COLMAP's and gsplat's
NERFSTUDIO_SPARSE = layout.NERFSTUDIO_SPARSE  # nerfstudio's (ns-process-data's layout), the same files
PINHOLE = 1  # COLMAP's model id
# nerfstudio's "no axis change since the COLMAP model" (3x4): without it, a transforms.json
# beside colmap/sparse/0 is read as converted by its old ns-process-data, with an axis swap.
APPLIED_TRANSFORM = np.eye(4)[:3].tolist()
# COLMAP (x right, y down, z forward) to nerfstudio / OpenGL (x right, y up, z back) camera axes.
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class View:
    """One image of the model: its file name in images/, w2c float [3, 4], K float [3, 3]
    (model pixels) and size (H, W)."""

    name: str
    w2c: np.ndarray
    k: np.ndarray
    hw: tuple[int, int]

    @property
    def usable(self) -> bool:
        fx, fy, cx, cy = self.k[0, 0], self.k[1, 1], self.k[0, 2], self.k[1, 2]
        return bool(np.isfinite(self.w2c).all() and np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0)

    @property
    def model_w2c(self) -> np.ndarray:
        """float64 [3, 4]: the pose as the model holds it (the rotation of its written unit
        quaternion, not w2c's float32 matrix): what COLMAP projects with, so the tracks too."""
        return np.concatenate([quaternion_rotation(_pose(self)[0]), np.asarray(self.w2c[:3, 3:], np.float64)], 1)

    @property
    def pinhole(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in COLMAP's and nerfstudio's convention: a pixel's centre at +0.5
        (K has OpenCV's, centres at integers: cx + 0.5)."""
        return float(self.k[0, 0]), float(self.k[1, 1]), float(self.k[0, 2]) + 0.5, float(self.k[1, 2]) + 0.5


def quaternion_rotation(q: np.ndarray) -> np.ndarray:
    """float64 [3, 3] of a unit quaternion q [4] (w, x, y, z), as COLMAP turns one into a rotation."""
    w, x, y, z = np.asarray(q, np.float64)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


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


@dataclasses.dataclass(frozen=True)
class Model:
    """What `write_colmap` wrote: files (relative to the output folder), the number of
    cameras and of observations (points2D, the tracks' length summed)."""

    files: list[str]
    cameras: int
    observations: int


def write_colmap(
    out_dir: Path,
    views: list[View],
    xyz: np.ndarray,
    rgb: np.ndarray,
    observe: Callable[[int, np.ndarray], Observations] | None = None,
    text: bool = False,
    one_camera: bool = False,
) -> Model:
    """The COLMAP model of `views` and the points xyz float32 [n, 3] with colours uint8
    [n, 3] into out_dir/sparse/0/ and (the same files) out_dir/colmap/sparse/0/.

    observe(i, w2c): view i's observations of the points (`scene_tracks.image_observations`)
    with its pose as written (`View.model_w2c`), called once per usable view, in order
    (None: no tracks). one_camera: every view has the one given camera, so they share one
    COLMAP camera (id 1; where their K or size still differ, one each)."""
    folder = out_dir / SPARSE
    make_dirs(folder)
    kept = _usable(views)
    camera_of = _camera_ids(kept, one_camera)
    cameras = {camera_of[i]: view for i, view in kept}
    names = ["cameras.txt", "images.txt", "points3D.txt"] if text else ["cameras.bin", "images.bin", "points3D.bin"]
    with TrackSpool(out_dir, len(xyz)) as tracks:
        if observe is not None:
            for i, view in kept:  # one frame's depth at a time
                tracks.add(i, observe(i - 1, view.model_w2c))
        if text:
            _write_cameras_text(folder / names[0], cameras)
            _write_images_text(folder / names[1], kept, camera_of, tracks)
            _write_points_text(folder / names[2], xyz, rgb, tracks)
        else:
            _write_cameras_binary(folder / names[0], cameras)
            _write_images_binary(folder / names[1], kept, camera_of, tracks)
            _write_points_binary(folder / names[2], xyz, rgb, tracks)
        total = tracks.total
    make_dirs(out_dir / NERFSTUDIO_SPARSE)
    for name in names:
        _link_or_copy(folder / name, out_dir / NERFSTUDIO_SPARSE / name)
    written = [f"{where}/{n}" for where in (SPARSE, NERFSTUDIO_SPARSE) for n in names]
    return Model(written, len(cameras), total)


def _camera_ids(kept: list[tuple[int, View]], one_camera: bool) -> dict[int, int]:
    """image id -> camera id: 1 for every image where they share one camera (`one_camera`
    and every K and size the same: a given camera still maps to frames of different input
    sizes differently), else each image its own (its id)."""
    same = kept and all(np.array_equal(v.k, kept[0][1].k) and v.hw == kept[0][1].hw for _, v in kept)
    return {i: 1 if one_camera and same else i for i, _ in kept}


def _link_or_copy(src: Path, dst: Path) -> None:
    """dst becomes the same file as src: a hard link (no second copy on disk), or a copy
    where the filesystem has none; through the write guard, atomically (a new temporary
    name, then a rename), never following a link."""
    tmp = files.new_temporary(dst)
    try:
        tmp.unlink()
        os.link(src, tmp, follow_symlinks=False)  # fails where the name was taken meanwhile
    except OSError:
        tmp.unlink(missing_ok=True)
        with reading.open_file(src, "the model file", as_input=False) as source, atomic_open(dst) as f:
            shutil.copyfileobj(source, f, 1 << 20)
        return
    files.commit(tmp, dst)


def _pose(view: View) -> tuple[np.ndarray, np.ndarray]:
    return rotation_to_quaternion_wxyz(view.w2c[:3, :3]), view.w2c[:3, 3]


# --- binary -------------------------------------------------------------------------------

POINT2D = np.dtype([("xy", "<f8", 2), ("point3D_id", "<i8")])  # images.bin's, 24 bytes
# points3D.bin's fixed part: point3D_id, xyz, rgb, error, track length (51 bytes, packed),
# followed by the track's `scene_tracks.TRACK_ELEMENT`s
POINT3D = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track", "<u8")])
_BLOCK_BYTES = 1 << 22  # points3D is formatted a few MB at a time: never one object per point


def _write_cameras_binary(path: Path, cameras: dict[int, View]) -> None:
    records = [struct.pack("<Q", len(cameras))]
    for camera_id, view in cameras.items():
        h, w = view.hw
        records.append(struct.pack("<iiQQ4d", camera_id, PINHOLE, w, h, *view.pinhole))
    atomic_write(path, b"".join(records))


def _write_images_binary(path: Path, kept: list[tuple[int, View]], camera_of: dict[int, int], tracks) -> None:
    with atomic_open(path) as f:
        f.write(struct.pack("<Q", len(kept)))
        for i, view in kept:
            q, t = _pose(view)
            f.write(struct.pack("<i4d3di", i, *q, *t, camera_of[i]) + view.name.encode() + b"\0")
            point, xy = tracks.image(i)
            points = np.empty(len(point), POINT2D)
            points["xy"], points["point3D_id"] = xy, point + 1
            f.write(struct.pack("<Q", len(points)) + points.tobytes())


def _blocks(sizes: np.ndarray, limit: int) -> Iterator[tuple[int, int]]:
    """(start, stop) ranges of consecutive items whose sizes int [n] sum to about `limit`
    (at least one item each)."""
    ends = np.cumsum(sizes)
    start = 0
    while start < len(sizes):
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + limit, side="right")))
        yield start, stop
        start = stop


def points3d_bytes(head: np.ndarray, elements: np.ndarray) -> bytes:
    """points3D.bin's records of `POINT3D` head [n], each followed by its track: the next
    head["track"] of elements (`TRACK_ELEMENT` [sum of the tracks]). Vectorised: each
    byte's place is computed (the records are not aligned), so call it a block at a time."""
    n, hs, es = len(head), POINT3D.itemsize, elements.itemsize
    counts = head["track"].astype(np.int64)
    before = np.concatenate([[0], np.cumsum(counts)[:-1]])  # elements ahead of each point
    out = np.empty(hs * n + es * len(elements), np.uint8)
    head_at = hs * np.arange(n) + es * before
    out[(head_at[:, None] + np.arange(hs)).ravel()] = head.view(np.uint8)
    owner = np.repeat(np.arange(n), counts)
    element_at = hs * (owner + 1) + es * np.arange(len(elements))  # after its own head
    out[(element_at[:, None] + np.arange(es)).ravel()] = elements.view(np.uint8).ravel()
    return out.tobytes()


def _point_heads(xyz: np.ndarray, rgb: np.ndarray, error: np.ndarray, counts: np.ndarray, start: int) -> np.ndarray:
    head = np.zeros(len(xyz), POINT3D)
    head["id"] = np.arange(start + 1, start + 1 + len(xyz))
    head["xyz"], head["rgb"], head["error"], head["track"] = xyz, rgb, error, counts
    return head


def _write_points_binary(path: Path, xyz: np.ndarray, rgb: np.ndarray, tracks: TrackSpool) -> None:
    elements, offsets, error = tracks.elements(), tracks.offsets(), tracks.mean_error()
    with atomic_open(path) as f:
        f.write(struct.pack("<Q", len(xyz)))
        for a, b in _blocks(POINT3D.itemsize + 8 * tracks.counts, _BLOCK_BYTES):
            head = _point_heads(xyz[a:b], rgb[a:b], error[a:b], tracks.counts[a:b], a)
            f.write(points3d_bytes(head, np.asarray(elements[offsets[a] : offsets[b]])))


# --- text ---------------------------------------------------------------------------------


def _write_cameras_text(path: Path, cameras: dict[int, View]) -> None:
    lines = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[fx, fy, cx, cy]"]
    for camera_id, view in cameras.items():
        h, w = view.hw
        lines.append(f"{camera_id} PINHOLE {w} {h} " + " ".join(f"{p:.17g}" for p in view.pinhole))
    atomic_write(path, "\n".join(lines) + "\n")


def _write_images_text(path: Path, kept: list[tuple[int, View]], camera_of: dict[int, int], tracks) -> None:
    with atomic_open(path) as f:
        f.write(b"# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i, view in kept:
            q, t = _pose(view)
            line = f"{i} " + " ".join(f"{v:.17g}" for v in (*q, *t)) + f" {camera_of[i]} {view.name}\n"
            point, xy = tracks.image(i)
            x, y = xy.T.tolist()
            points = " ".join(f"{a!r} {b!r} {p}" for a, b, p in zip(x, y, (point + 1).tolist()))
            f.write((line + points + "\n").encode())


def _write_points_text(path: Path, xyz: np.ndarray, rgb: np.ndarray, tracks: TrackSpool) -> None:
    elements, offsets, error = tracks.elements(), tracks.offsets(), tracks.mean_error()
    with atomic_open(path) as f:
        f.write(b"# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for a, b in _blocks(np.full(len(xyz), 64) + 16 * tracks.counts, _BLOCK_BYTES):
            pairs = np.asarray(elements[offsets[a] : offsets[b]])
            flat = np.column_stack([pairs["image_id"], pairs["point2D_idx"]]).ravel().tolist()
            lines = []
            for j, (p, c, e) in enumerate(zip(xyz[a:b].tolist(), rgb[a:b].tolist(), error[a:b].tolist())):
                lo, hi = 2 * (offsets[a + j] - offsets[a]), 2 * (offsets[a + j + 1] - offsets[a])
                track = " ".join(map(str, flat[lo:hi]))
                lines.append(f"{a + j + 1} {p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]} {e!r} {track}\n")
            f.write("".join(lines).encode())


def transforms_json(views: list[View], ply_path: str = layout.POINTS, image_folder: str = IMAGES) -> str:
    """nerfstudio's transforms.json (for a folder holding it, `image_folder` and the
    points): per usable frame its image, its camera-to-world in nerfstudio's OpenGL axes
    and its pinhole intrinsics; the identity `applied_transform` (the poses are the
    COLMAP model's, no axis change)."""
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
    meta = {"camera_model": "PINHOLE", "ply_file_path": ply_path, "applied_transform": APPLIED_TRANSFORM}
    return json.dumps({**meta, "frames": frames}, indent=1)
