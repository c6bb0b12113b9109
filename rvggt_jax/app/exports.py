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


def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One point per occupied voxel: (the mean position float32 [K, 3] and colour uint8 [K, 3]
    of its points, and first int64 [K]: the index into xyz [N, 3] of its first point, whose
    source observation the merged point keeps in the COLMAP model). voxel <= 0: every point
    as is (first = arange(N))."""
    every = (xyz, rgb, np.arange(len(xyz)))
    if voxel <= 0 or len(xyz) == 0:
        return every
    cells = np.floor((xyz - xyz.min(axis=0)) / voxel)
    if not np.all(cells < 2**40):  # finer than float32 resolves (or inf): downsampling would be noise
        print(
            f"warning: --voxel {voxel:g} is too fine for this cloud's extent; points not downsampled", file=sys.stderr
        )
        return every
    keys = cells.astype(np.int64)
    _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    mean_xyz = np.zeros((len(counts), 3))
    mean_rgb = np.zeros((len(counts), 3))
    np.add.at(mean_xyz, inverse, xyz)
    np.add.at(mean_rgb, inverse, rgb)
    merged_xyz = (mean_xyz / counts[:, None]).astype(np.float32)
    return merged_xyz, np.round(mean_rgb / counts[:, None]).astype(np.uint8), first.astype(np.int64)


# A spooled point: its position and colour, and where it came from: its frame's index in the
# stream (`NO_FRAME`: not known) and pixel (u, v) there (OpenCV: column, row). 23 bytes.
POINT_RECORD = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3), ("frame", "<u4"), ("u", "<u2"), ("v", "<u2")])
NO_FRAME = 0xFFFFFFFF
# Depth is spooled as float16: its relative rounding (2**-11, 0.05 %) is a fortieth of the
# tracks' depth tolerance (`scene_tracks.DEPTH_TOLERANCE`, 2 %), at half float32's disk (a
# 518x392 frame: 406 KB). A depth float16 cannot hold as a normal number (non-finite, below
# 2**-14 or above 65504) is stored as NaN: no observation, never a wrong one.
DEPTH_DTYPE = np.dtype("<f2")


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


def _spooled_depth(depth: np.ndarray) -> np.ndarray:
    """depth float [H, W] as `DEPTH_DTYPE`, NaN where float16 cannot hold it as a normal number."""
    info = np.finfo(np.float16)
    ok = np.isfinite(depth) & (depth >= info.tiny) & (depth <= info.max)
    return np.where(ok, depth, np.nan).astype(DEPTH_DTYPE)


class PointSpool:
    """Accumulates coloured points on disk chunk by chunk, so the whole video's points
    are never in memory; `sample` reads back at most a given number of them. Beside them,
    every frame's depth map (`add_depth`, `depth`), which the COLMAP tracks are checked
    against at export: one frame in memory at a time."""

    def __init__(self, folder: Path):
        # Anonymous files (unlinked at once on POSIX) on the output's disk: a killed
        # run leaves nothing behind for a rerun to trip on.
        self._file = tempfile.TemporaryFile(dir=folder, prefix=".points.", suffix=".spool")
        self._depths = tempfile.TemporaryFile(dir=folder, prefix=".depths.", suffix=".spool")
        self.count = 0
        self.frames = 0  # depth maps spooled
        self.depth_hw: tuple[int, int] | None = None

    def add(self, xyz: np.ndarray, rgb: np.ndarray, frame: int = NO_FRAME, pixels: np.ndarray | None = None) -> None:
        """xyz float32 [N, 3], rgb uint8 [N, 3]; frame: their frame's index in the stream
        (the index `add_depth` gave its depth map), pixels int [N, 2]: each point's (u, v)
        there (None: not known, and then no frame either)."""
        rec = np.zeros(len(xyz), dtype=POINT_RECORD)
        rec["xyz"], rec["rgb"] = xyz, rgb
        rec["frame"] = NO_FRAME
        if pixels is not None and frame != NO_FRAME:
            pixels = np.asarray(pixels)
            if len(pixels) and not (0 <= pixels.min() and pixels.max() < 2**16):
                raise ValueError("a point's pixel is outside 0..65535")
            rec["frame"], rec["u"], rec["v"] = frame, pixels[:, 0], pixels[:, 1]
        self._file.write(rec.tobytes())
        self._file.flush()
        self.count += len(xyz)

    def add_depth(self, depth: np.ndarray) -> int:
        """Spools a frame's depth float [H, W] (every frame the same size); returns the
        frame's index (0, 1, ...), which its points are then added with."""
        hw = tuple(depth.shape)
        if self.depth_hw is None:
            self.depth_hw = hw
        elif hw != self.depth_hw:
            raise ValueError(f"depth map of {hw}, the spool's are {self.depth_hw}")
        self._depths.seek(self.frames * self._depth_bytes)
        self._depths.write(_spooled_depth(depth).tobytes())
        self._depths.flush()
        self.frames += 1
        return self.frames - 1

    @property
    def _depth_bytes(self) -> int:
        return int(np.prod(self.depth_hw or (0,))) * DEPTH_DTYPE.itemsize

    def depth(self, frame: int) -> np.ndarray | None:
        """Frame `frame`'s depth float32 [H, W] (NaN where none), read from the spool; None
        for a frame it has not (no depth was spooled)."""
        if not 0 <= frame < self.frames:
            return None
        data = os.pread(self._depths.fileno(), self._depth_bytes, frame * self._depth_bytes)
        return np.frombuffer(data, DEPTH_DTYPE).reshape(self.depth_hw).astype(np.float32)

    def sample_records(self, max_points: int, seed: int = 0, block: int = 1 << 20) -> np.ndarray:
        """`POINT_RECORD` [M], M = min(count, max_points): every point, or a uniform random
        subset without replacement (seeded), in spool order. Memory is O(max_points +
        block) whatever the count: the indices are drawn without a permutation of all
        points and the spool is read a block at a time. max_points 0 = every point."""
        self._file.flush()
        n = self.count
        if max_points and n > max_points:
            keep = _random_subset(n, max_points, np.random.default_rng(seed))
        else:
            keep = None
        parts = []
        fd = self._file.fileno()
        for start in range(0, n, block):
            size = min(block, n - start) * POINT_RECORD.itemsize
            rec = np.frombuffer(os.pread(fd, size, start * POINT_RECORD.itemsize), dtype=POINT_RECORD)
            if keep is not None:
                lo, hi = np.searchsorted(keep, [start, start + len(rec)])
                rec = rec[keep[lo:hi] - start]
            parts.append(rec)
        return np.concatenate(parts) if parts else np.zeros((0,), POINT_RECORD)

    def sample(self, max_points: int, seed: int = 0, block: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
        """(xyz float32 [M, 3], rgb uint8 [M, 3]) of `sample_records`."""
        rec = self.sample_records(max_points, seed, block)
        return rec["xyz"], rec["rgb"]

    def truncate(self, count: int, frames: int | None = None) -> None:
        """Keeps the first `count` points only, and the first `frames` depth maps (None:
        all): an abort's cut chunk leaves neither its points nor its depth behind."""
        self._file.flush()
        self._file.truncate(count * POINT_RECORD.itemsize)
        self._file.seek(0, os.SEEK_END)
        self.count = count
        if frames is not None and frames < self.frames:
            self._depths.truncate(frames * self._depth_bytes)
            self.frames = frames

    def close(self) -> None:
        self._file.close()
        self._depths.close()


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


# Kept as they are in an export name: printable characters (non-ASCII UTF-8 too: é, 日本)
# but these, which split a COLMAP images.txt field (space), make a folder ("/", a backslash) or
# start an escape ("%"). Python's str.isprintable() is False for every other whitespace
# (tab, newline, U+00A0, U+3000, ...), which Python-side readers split text lines at.
_NAME_ESCAPED = frozenset(" %/\\")


def _name_bytes(name: str) -> bytes:
    """The file name's raw bytes: os.fsencode turns the surrogate escapes Python gives an
    undecodable name back into its bytes (any other lone surrogate is encoded as is)."""
    try:
        return os.fsencode(name)
    except UnicodeEncodeError:
        return name.encode("utf-8", "surrogatepass")


def escaped_name(name: str) -> str:
    """`name` as valid UTF-8 that is one field of COLMAP's text format: every byte of a
    character outside the safe set (controls, whitespace, "%", "/", "\\"), and every byte
    that is not UTF-8, as %XX (upper-case hex). "%" itself is escaped, so the mapping is
    injective: unquoting the result gives the name's bytes back."""
    out = []
    for ch in _name_bytes(name).decode("utf-8", "surrogateescape"):
        if "\udc80" <= ch <= "\udcff":  # a byte that is not UTF-8, surrogate-escaped by decode
            out.append(f"%{ord(ch) - 0xDC00:02X}")
        elif ch.isprintable() and ch not in _NAME_ESCAPED:
            out.append(ch)
        else:
            out.append("".join(f"%{b:02X}" for b in ch.encode("utf-8", "surrogatepass")))
    return "".join(out)


def colmap_image_name(frame_name: str) -> str:
    """The one name of a frame's image in every export (images/, images.bin, images.txt,
    transforms.json): the frame name with its image suffix replaced by .png (never
    "x.png.png"; video frames get ".png" appended), `escaped_name` (valid UTF-8, no
    whitespace or control characters: safe in COLMAP's text format and as a file name)."""
    path = Path(frame_name)
    stem = path.stem if path.suffix.lower() in IMAGE_SUFFIXES else frame_name
    return f"{escaped_name(stem)}.png"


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
    pixel, depth, colour = (v * w + u)[inside], z[front][inside], rgb[front][inside]
    # Each pixel written once, with its nearest point (the first of equals): NumPy leaves an
    # assignment to a repeated index undefined, so no far-first overwrite is relied on.
    nearest_depth = np.full(h * w, np.inf)
    np.minimum.at(nearest_depth, pixel, depth)
    nearest = np.full(h * w, len(pixel))
    front_most = np.flatnonzero(depth == nearest_depth[pixel])
    np.minimum.at(nearest, pixel[front_most], front_most)
    drawn = np.flatnonzero(nearest < len(pixel))
    img.reshape(-1, 3)[drawn] = colour[nearest[drawn]][:, ::-1]
    centres = c2w[:, :3, 3] - eye
    for c in centres[np.isfinite(centres).all(1) & (centres[:, 2] > 1e-6)]:
        cv2.circle(img, (int(f * c[0] / c[2] + w / 2), int(f * c[1] / c[2] + h / 2)), 3, (40, 40, 220), -1)
    return cv2.imencode(".png", img)[1].tobytes()
