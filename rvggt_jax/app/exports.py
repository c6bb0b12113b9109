"""Output files of `rvggt reconstruct`. Every file is written atomically (a temporary
name, then a rename), so an interrupted run never leaves a corrupt file."""

import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rvggt_jax.pose import rotation_to_quaternion_wxyz

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

DEPTH_PNG_SCALE = 1000.0  # depth PNG value = round(depth * 1000), clipped to 65535


def ply_bytes(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    """Binary little-endian PLY of points xyz float32 [N, 3] with colours rgb uint8 [N, 3]."""
    n = len(xyz)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode()
    rec = np.empty(n, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    rec["xyz"], rec["rgb"] = xyz, rgb
    return header + rec.tobytes()


def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel (the mean position and colour of its points)."""
    if voxel <= 0 or len(xyz) == 0:
        return xyz, rgb
    cells = np.floor((xyz - xyz.min(axis=0)) / voxel)
    if not np.all(cells < 2**40):  # finer than float32 resolves (or inf): downsampling would be noise
        print(
            f"warning: --voxel {voxel:g} is too fine for this cloud's extent; points not downsampled", file=sys.stderr
        )
        return xyz, rgb
    keys = cells.astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    mean_xyz = np.zeros((len(counts), 3))
    mean_rgb = np.zeros((len(counts), 3))
    np.add.at(mean_xyz, inverse, xyz)
    np.add.at(mean_rgb, inverse, rgb)
    return (mean_xyz / counts[:, None]).astype(np.float32), np.round(mean_rgb / counts[:, None]).astype(np.uint8)


POINT_RECORD = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])


def _random_subset(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted int64 [k]: a uniform random k-subset of range(n), in O(k) memory for k << n
    (distinct draws with replacement, then a random k of them: every subset is equally
    likely by symmetry); a permutation when n <= 2k, where O(n) is O(k) too."""
    if n <= 2 * k:
        return np.sort(rng.permutation(n)[:k])
    idx = np.zeros((0,), np.int64)
    while len(idx) < k:
        idx = np.unique(np.concatenate([idx, rng.integers(0, n, size=k + k // 8 + 16)]))
    return np.sort(rng.choice(idx, k, replace=False))


class PointSpool:
    """Accumulates coloured points on disk chunk by chunk, so the whole video's points
    are never in memory; `sample` reads back at most a given number of them."""

    def __init__(self, folder: Path):
        # An anonymous file (unlinked at once on POSIX) on the output's disk: a killed
        # run leaves nothing behind for a rerun to trip on.
        self._file = tempfile.TemporaryFile(dir=folder, prefix=".points.", suffix=".spool")
        self.count = 0

    def add(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """xyz float32 [N, 3], rgb uint8 [N, 3]."""
        rec = np.empty(len(xyz), dtype=POINT_RECORD)
        rec["xyz"], rec["rgb"] = xyz, rgb
        self._file.write(rec.tobytes())
        self._file.flush()
        self.count += len(xyz)

    def sample(self, max_points: int, seed: int = 0, block: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
        """(xyz float32 [M, 3], rgb uint8 [M, 3]) with M = min(count, max_points): every
        point, or a uniform random subset without replacement (seeded). Memory is
        O(max_points + block) whatever the count: the indices are drawn without a
        permutation of all points and the spool is read a block at a time.
        max_points 0 = every point."""
        self._file.flush()
        n = self.count
        if max_points and n > max_points:
            keep = _random_subset(n, max_points, np.random.default_rng(seed))
        else:
            keep = None
        parts = []
        f = self._file
        f.seek(0)
        for start in range(0, n, block):
            rec = np.frombuffer(f.read(min(block, n - start) * POINT_RECORD.itemsize), dtype=POINT_RECORD)
            if keep is not None:
                lo, hi = np.searchsorted(keep, [start, start + len(rec)])
                rec = rec[keep[lo:hi] - start]
            parts.append(rec)
        f.seek(0, os.SEEK_END)
        rec = np.concatenate(parts) if parts else np.zeros((0,), POINT_RECORD)
        return rec["xyz"], rec["rgb"]

    def truncate(self, count: int) -> None:
        """Keeps the first `count` points only."""
        self._file.flush()
        self._file.truncate(count * POINT_RECORD.itemsize)
        self._file.seek(0, os.SEEK_END)
        self.count = count

    def close(self) -> None:
        self._file.close()


def rgb_png_bytes(image: np.ndarray) -> bytes:
    """PNG of a float [H, W, 3] image in [0, 1]."""
    import cv2

    ok, buf = cv2.imencode(".png", np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)[..., ::-1])
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def depth_png_bytes(depth: np.ndarray) -> bytes:
    import cv2

    value = np.clip(np.round(depth * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", value)
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def tum_lines(frame_numbers: Sequence[int], c2w: np.ndarray) -> str:
    """TUM trajectory: `timestamp tx ty tz qx qy qz qw` of camera-to-world poses [N, 3, 4],
    the timestamp being each pose's frame number in the stream."""
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world; timestamp = frame number)"]
    for i, m in zip(frame_numbers, c2w):
        w, x, y, z = rotation_to_quaternion_wxyz(m[:3, :3])
        t = m[:3, 3]
        lines.append(f"{i} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {x:.9g} {y:.9g} {z:.9g} {w:.9g}")
    return "\n".join(lines) + "\n"


def colmap_image_name(frame_name: str) -> str:
    """The file name of a frame's image in colmap/images/: the frame name with its image
    suffix replaced by .png (never "x.png.png"); video frames get ".png" appended."""
    path = Path(frame_name)
    stem = path.stem if path.suffix.lower() in IMAGE_SUFFIXES else frame_name
    return f"{stem}.png"


FRUSTUM_FACES = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])  # the apex and the base's sides
FRUSTUM_COLOUR = (230, 60, 40)


def frustum_mesh(
    c2w: np.ndarray, k: np.ndarray, image_hw: tuple[int, int], scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """A camera pyramid (apex at the centre, base at depth `scale`) as vertices/faces."""
    h, w = image_hw
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    rays = np.stack([(corners[:, 0] - k[0, 2]) / k[0, 0], (corners[:, 1] - k[1, 2]) / k[1, 1], np.ones(4)], 1)
    cam_pts = np.concatenate([np.zeros((1, 3)), rays * scale])
    world = cam_pts @ c2w[:3, :3].T + c2w[:3, 3]
    return world, FRUSTUM_FACES


def glb_bytes(
    xyz: np.ndarray, rgb: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray, image_hw: tuple[int, int]
) -> bytes:
    """The scene as .glb: the points (float [P, 3], uint8 RGB [P, 3]) and a red pyramid per
    camera (c2w [T, 4, 4], intrinsics [T, 3, 3]; node camera_NNNNNN, T its index) whose
    size is 5 % of the cloud's extent. Points and cameras with non-finite values are left out."""
    from rvggt_jax.app import UserError, gltf

    xyz, rgb = gltf.finite_points(xyz, rgb)  # what the file holds
    extent = float(np.ptp(xyz, axis=0).max()) if len(xyz) else 1.0
    # A camera with a non-finite value is left out here (an infinite focal would draw a flat,
    # finite pyramid); a zero focal gives an infinite one, which scene_glb leaves out.
    with np.errstate(divide="ignore", invalid="ignore"):
        cameras = [
            (f"camera_{i:06d}", frustum_mesh(m, k, image_hw, 0.05 * max(extent, 1e-3))[0])
            for i, (m, k) in enumerate(zip(c2w, intrinsics))
            if np.isfinite(m).all() and np.isfinite(k).all()
        ]
    try:
        return gltf.scene_glb(xyz, rgb, cameras, FRUSTUM_FACES, FRUSTUM_COLOUR)
    except ValueError as e:  # too large for the format
        raise UserError(f"scene.glb: {e}; lower --max-points") from None


def preview_png_bytes(
    xyz: np.ndarray,
    rgb: np.ndarray,
    c2w: np.ndarray,
    k: np.ndarray,
    image_hw: tuple[int, int],
    size: tuple[int, int] = (480, 640),
) -> bytes:
    """A quick look at the result: the points seen from behind the first camera,
    drawn with a z-buffer, with the camera centres as red dots."""
    import cv2

    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    ok = np.isfinite(xyz).all(1)
    xyz, rgb = xyz[ok], rgb[ok]
    if len(xyz) == 0:
        return cv2.imencode(".png", img)[1].tobytes()
    extent = float(np.percentile(np.linalg.norm(xyz - np.median(xyz, 0), axis=1), 90)) or 1.0
    # World = frame-0 camera; view along +z from 2 extents behind the cloud's median.
    eye = np.median(xyz, 0) - np.array([0.0, 0.0, 2.0 * extent])
    cam = xyz - eye
    z = cam[:, 2]
    front = z > 1e-6
    f = 0.9 * w
    u = (f * cam[front, 0] / z[front] + w / 2).astype(int)
    v = (f * cam[front, 1] / z[front] + h / 2).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    order = np.argsort(-z[front][inside])  # far first, near overwrite
    img[v[inside][order], u[inside][order]] = rgb[front][inside][order][:, ::-1]
    centres = c2w[:, :3, 3] - eye
    for c in centres[np.isfinite(centres).all(1) & (centres[:, 2] > 1e-6)]:
        cv2.circle(img, (int(f * c[0] / c[2] + w / 2), int(f * c[1] / c[2] + h / 2)), 3, (40, 40, 220), -1)
    return cv2.imencode(".png", img)[1].tobytes()
