"""COLMAP observations (tracks) of the exported points, from every frame's depth map.

A point is observed in the frame it was unprojected from, at its pixel there (its source
observation: `exports.PointSpool` records the frame and pixel), and in every other frame
it projects into consistently with that frame's own depth: in bounds (the pixel its
projection falls in), in front of the camera, and

    |z_projected - depth_t(pixel)| <= DEPTH_TOLERANCE * depth_t(pixel).

Every observation is a pixel sample: the centre of the pixel whose depth sees the point
(for the source, the pixel it came from), so its reprojection error is what it is: the
point head's offset from its camera ray at the source, the sub-pixel place of the
projection elsewhere. (Written at the exact projection instead, those observations would
carry no error at all, and a bundle adjustment could only move the source's error into
them: the squared sum it minimises falls, the mean error it reports rises.) A point observed
only once gets no track (`MIN_TRACK_LENGTH`: COLMAP's bundle adjustment refuses one).
Frames are visited one at a time (one depth map in memory); the observations are
spooled to an anonymous file on the output's disk and turned into each point's track at
the end (`TrackSpool`), so memory is O(points) plus one frame, whatever the number of
observations.

Cost: each frame against the exported points of the cells of a coarse grid it can see
(`TrackPoints.candidates`: frustum and depth range, conservative), a few float32 passes
each (`image_observations`), plus O(observations) to spool, transpose and write them: at
worst O(points x frames), where every frame sees the whole cloud. Measured
(`python -m experiments.bench_tracks`, AMD EPYC family 25 model 1 (Zen 3) guest, 2 cores,
another job on the second; BENCHMARKS.md): 1M points x 200 frames at 518x392, a quarter of the points in each frame (50M
observations): 7.0 s for the checks with the cells, 11.7 s visiting every point
(`--every-point`); 20.6 s for the whole binary model (1.66 GB).

Pixel conventions: the tool's pixels are OpenCV's (a pixel's centre at integer
coordinates); the observations are written in COLMAP's (the centre of pixel (u, v) at
(u + 0.5, v + 0.5)), as `scene_model.View.pinhole` writes the principal point.
"""

import dataclasses
import os
import tempfile
from pathlib import Path

import numpy as np

# 2 %: COLMAP's own depth-map fusion accepts a 1 % relative depth difference between views
# (StereoFusion max_depth_error 0.01) for multi-view-stereo depth; a feed-forward network's
# depth is less consistent from frame to frame, so twice that. It still tells an occluder
# from the surface behind it down to 2 % of the depth (10 cm at 5 m). The projection lies
# up to 0.71 px from the centre of the pixel it is compared at, where a surface at angle a
# from head-on changes depth by 0.71 tan(a) / f: within 2 % up to 86 degrees at f = 500 px
# (518-px frames), 60 degrees at f = 60 px (70-px test frames). float16 depth: 0.05 %.
DEPTH_TOLERANCE = 0.02

_IN_FRONT = np.finfo(np.float64).eps  # COLMAP counts a point at z < eps as behind the camera


@dataclasses.dataclass(frozen=True)
class Observations:
    """The observations one image holds.

    Attributes:
      point: int64 [n] the observed points (indices into the exported points), ascending.
      xy: float64 [n, 2] where, in COLMAP's pixels (a pixel's centre at +0.5).
      error: float64 [n] each one's reprojection error in pixels.
    """

    point: np.ndarray
    xy: np.ndarray
    error: np.ndarray

    @staticmethod
    def none() -> "Observations":
        return Observations(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))


def _cell_keys(xyz: np.ndarray, n: int) -> np.ndarray:
    """int64 [N]: each point's cell in an n x n x n grid over the finite points of xyz
    float [N, 3] (n**3 for a point with a non-finite coordinate)."""
    xyz = np.asarray(xyz, np.float64)
    finite = np.isfinite(xyz).all(1)
    key = np.full(len(xyz), n**3, np.int64)
    if finite.any():
        low, high = xyz[finite].min(0), xyz[finite].max(0)
        size = np.where(high > low, (high - low) / n, 1.0)
        cell = np.clip(np.floor((xyz[finite] - low) / size), 0, n - 1).astype(np.int64)
        key[finite] = (cell[:, 0] * n + cell[:, 1]) * n + cell[:, 2]
    return key


def cell_order(xyz: np.ndarray) -> np.ndarray:
    """int64 [N]: an order of the points xyz float [N, 3] cell by cell (`TrackPoints`' grid):
    points numbered in it are visited in long contiguous runs by each frame's pass."""
    return np.argsort(_cell_keys(xyz, TrackPoints.CELLS_PER_AXIS), kind="stable")


@dataclasses.dataclass(frozen=True)
class TrackPoints:
    """The exported points as the tracks need them, with a coarse grid of cells over them
    so a frame's pass visits only the points of the cells it can see (`candidates`).

    Attributes:
      columns: float32 [3, N] their world positions, contiguous by axis (x, then y, then z:
        a frame's pass reads them fast).
      source_frame: int [N] the frame each was unprojected from (its index in the stream;
        `exports.NO_FRAME` where not known).
      source_pixel: int [N, 2] its pixel (u, v) there.
      cell_of: int32 [N] each point's cell; cell_centre: float64 [C, 3] and cell_radius:
        float64 [C] a sphere holding each cell's points (C <= CELLS_PER_AXIS ** 3; -inf:
        the cell of points with a non-finite coordinate, which no frame sees).
      by_source: int64 [N] the point indices sorted by source frame; sorted_source: their
        source frames, ascending (a frame's own points by two binary searches).
    """

    columns: np.ndarray
    source_frame: np.ndarray
    source_pixel: np.ndarray
    cell_of: np.ndarray
    cell_centre: np.ndarray
    cell_radius: np.ndarray
    by_source: np.ndarray
    sorted_source: np.ndarray

    CELLS_PER_AXIS = 32  # 32,768 cells at most: their test per frame costs far less than one pass

    @staticmethod
    def of(xyz: np.ndarray, source_frame: np.ndarray, source_pixel: np.ndarray) -> "TrackPoints":
        """From xyz float [N, 3] (fastest in `cell_order`), source_frame int [N], source_pixel int [N, 2]."""
        n = TrackPoints.CELLS_PER_AXIS
        xyz64 = np.asarray(xyz, np.float64)
        keys, cell_of = np.unique(_cell_keys(xyz64, n), return_inverse=True)
        cell_of = cell_of.ravel().astype(np.int32)
        counts = np.bincount(cell_of, minlength=len(keys))
        finite = np.where(np.isfinite(xyz64).all(1)[:, None], xyz64, 0.0)
        centre = (
            np.stack([np.bincount(cell_of, finite[:, i], len(keys)) for i in range(3)], 1)
            / np.maximum(counts, 1)[:, None]
        )
        radius = np.zeros(len(keys))
        np.maximum.at(radius, cell_of, np.linalg.norm(finite - centre[cell_of], axis=1))
        radius = np.where(keys == n**3, -np.inf, radius * (1 + 1e-9) + 1e-9)  # a margin over rounding
        source_frame = np.asarray(source_frame)
        by_source = np.argsort(source_frame, kind="stable")
        return TrackPoints(
            np.ascontiguousarray(np.asarray(xyz, np.float32).T),
            source_frame,
            np.asarray(source_pixel),
            cell_of,
            centre,
            radius,
            by_source,
            source_frame[by_source],
        )

    def __len__(self) -> int:
        return self.columns.shape[1]

    def sources_of(self, frame: int) -> np.ndarray:
        """int64 [m]: the points unprojected from `frame`."""
        lo, hi = np.searchsorted(self.sorted_source, [frame, frame + 1])
        return self.by_source[lo:hi]

    def candidates(
        self, frame: int, w2c: np.ndarray, k: np.ndarray, depth: np.ndarray | None, tolerance: float
    ) -> np.ndarray:
        """int64 [m], ascending: every point that could be observed in `frame` (camera
        w2c [3, 4], k [3, 3], depth float [H, W] or None): its own points, and those of the
        cells whose sphere meets the view's frustum within its depth range, widened by the
        tolerance (conservative: a point outside every such cell fails `consistent`)."""
        mask = np.zeros(len(self), bool)
        mask[self.sources_of(frame)] = True
        valid = depth[np.isfinite(depth) & (depth > 0)] if depth is not None else np.zeros(0)
        fx, fy, cx, cy = (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        if not len(valid):
            return np.flatnonzero(mask)  # no depth to be consistent with: its own points only
        if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
            return np.arange(len(self))  # no frustum to cull by
        h, w = depth.shape
        near, far = float(valid.min()) * (1 - tolerance), float(valid.max()) * (1 + tolerance)
        c = self.cell_centre @ np.asarray(w2c[:3, :3], np.float64).T + np.asarray(w2c[:3, 3], np.float64)
        r = self.cell_radius
        seen = (c[:, 2] + r >= near) & (c[:, 2] - r <= far)
        # The four side planes through the centre: u in [-0.5, W - 0.5], v in [-0.5, H - 0.5].
        for normal in ((fx, 0, cx + 0.5), (-fx, 0, w - 0.5 - cx), (0, fy, cy + 0.5), (0, -fy, h - 0.5 - cy)):
            unit = np.asarray(normal, np.float64) / np.linalg.norm(normal)
            seen &= c @ unit >= -r
        mask |= seen[self.cell_of]
        return np.flatnonzero(mask)


def project_columns(columns: np.ndarray, w2c: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z) [N] in OpenCV pixels and camera depth, in the dtype of points columns
    float [3, N] (float32 for the consistency pass, float64 for what is written), in the
    camera w2c [3, 4], k [3, 3]: a pass per term (a [N, 3] @ [3, 3] product is several
    times slower). A point at z <= 0 gets a meaningless (or non-finite) u, v: callers check z."""
    dtype = columns.dtype.type
    rot, t = np.asarray(w2c[:3, :3], dtype), np.asarray(w2c[:3, 3], dtype)
    x, y, z = columns

    def axis(i: int) -> np.ndarray:
        out = x * rot[i, 0]
        out += y * rot[i, 1]
        out += z * rot[i, 2]
        out += t[i]
        return out

    cz = axis(2)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = dtype(1) / cz
        u, v = axis(0), axis(1)
        u *= inv
        u *= dtype(k[0, 0])
        u += dtype(k[0, 2])
        v *= inv
        v *= dtype(k[1, 1])
        v += dtype(k[1, 2])
    return u, v, cz


def project(xyz: np.ndarray, w2c: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv float64 [N, 2] in OpenCV pixels, z float64 [N]) of world points xyz float [N, 3]
    in the camera w2c [3, 4], k [3, 3] (`project_columns` in float64)."""
    u, v, z = project_columns(np.asarray(xyz, np.float64).T, w2c, k)
    return np.stack([u, v], 1), z


def consistent(
    u: np.ndarray, v: np.ndarray, z: np.ndarray, depth: np.ndarray, tolerance: float = DEPTH_TOLERANCE
) -> np.ndarray:
    """bool [N]: each projection (u, v) float [N] (OpenCV pixels) at depth z float [N]
    falls in a pixel of depth float [H, W] (u in [-0.5, W - 0.5), likewise v: the pixel
    whose footprint holds it) whose depth d is finite and positive, with
    |z - d| <= tolerance * d (so in front too)."""
    h, w = depth.shape
    with np.errstate(invalid="ignore"):  # NaN compares False: out
        inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5) & (z > 0)
    at = np.flatnonzero(inside)
    col = np.floor(u[at] + 0.5).astype(np.intp)
    row = np.floor(v[at] + 0.5).astype(np.intp)
    d = depth.ravel()[np.minimum(row, h - 1) * w + np.minimum(col, w - 1)]  # min: a float32 u just under W - 0.5
    with np.errstate(invalid="ignore"):
        ok = (d > 0) & (np.abs(z[at] - d) <= tolerance * d)
    out = np.zeros(len(z), bool)
    out[at[ok]] = True
    return out


def image_observations(
    points: TrackPoints,
    frame: int,
    w2c: np.ndarray,
    k: np.ndarray,
    depth: np.ndarray | None,
    tolerance: float = DEPTH_TOLERANCE,
    block: int = 1 << 18,
) -> Observations:
    """The observations of `points` in frame `frame` (camera w2c [3, 4], k [3, 3], depth
    float [H, W], or None: no consistency observations): the points it is the source of,
    at their pixel, where they lie in front of it, and the others it sees consistently
    (`consistent`), at the pixel their projection falls in; each with its reprojection
    error. Only the points of the cells the frame can see are visited (`TrackPoints.
    candidates`); for those, a few float32 passes find the consistent ones, then float64
    decides what is written; O(block) temporaries beyond the result."""
    parts = []
    chosen = points.candidates(frame, w2c, k, depth, tolerance)  # the cells it can see, and its own points
    for start in range(0, len(chosen), block):
        index = chosen[start : start + block]
        columns = points.columns[:, index]
        source = points.source_frame[index] == frame
        if depth is not None:
            u, v, z = project_columns(columns, w2c, k)
            candidate = source | consistent(u, v, z, depth, tolerance)
        else:
            candidate = source
        at = np.flatnonzero(candidate)
        u, v, z = project_columns(columns[:, at].astype(np.float64), w2c, k)  # what is written
        own = source[at]
        with np.errstate(invalid="ignore"):
            ok = own & (z > _IN_FRONT) & np.isfinite(u) & np.isfinite(v)  # a source behind its camera: none
        if depth is not None:  # decided again in float64 (the float32 pass only chose candidates)
            ok |= ~own & consistent(u, v, z, depth, tolerance)
        at, u, v, own = at[ok], u[ok], v[ok], own[ok]
        pu, pv = np.floor(u + 0.5), np.floor(v + 0.5)  # the pixel the projection falls in
        pu[own], pv[own] = points.source_pixel[index[at[own]]].T  # the source: the pixel it came from
        xy = np.stack([pu + 0.5, pv + 0.5], 1)  # to COLMAP's pixel centres
        parts.append((index[at], xy, np.hypot(u - pu, v - pv)))
    if not parts:
        return Observations.none()
    point, xy, error = (np.concatenate(p) for p in zip(*parts))
    return Observations(point.astype(np.int64), xy, error)


TRACK_ELEMENT = np.dtype([("image_id", "<i4"), ("point2D_idx", "<i4")])  # COLMAP's, as points3D.bin stores it
_SPOOLED = np.dtype([("point", "<i4"), ("xy", "<f8", 2)])  # an observation on disk, 20 bytes
# COLMAP's bundle adjustment refuses a point observed once (a CHECK failure: one ray fixes
# nothing), and its triangulation never makes one: such a point keeps its place in
# points3D (the same cloud as points.ply) with an empty track, and its one observation goes.
MIN_TRACK_LENGTH = 2


class TrackSpool:
    """The observations of n points, added image by image (`add`), spooled to an anonymous
    file on the output's disk (20 bytes an observation); then each image's points2D
    (`image`) and each point's track (`elements`: COLMAP's (image_id, point2D_idx) pairs,
    grouped by point, by image within a point; 8 bytes an observation, built once). A
    point seen fewer than MIN_TRACK_LENGTH times is in neither. Memory is O(n) plus one
    image's observations."""

    def __init__(self, folder: Path, n_points: int):
        self._folder = folder
        self._spool = tempfile.TemporaryFile(dir=folder, prefix=".observations.", suffix=".spool")
        self._file = None  # the tracks, once built
        self._tracks = None
        self._images: dict[int, tuple[int, int]] = {}  # image_id -> (first spooled observation, count)
        self._spooled = 0
        self._counts = np.zeros(n_points, np.int64)  # observations found (before MIN_TRACK_LENGTH)
        self._error_sum = np.zeros(n_points)

    def add(self, image_id: int, observations: Observations) -> None:
        """An image's observations (each point at most once)."""
        record = np.empty(len(observations.point), _SPOOLED)
        record["point"], record["xy"] = observations.point, observations.xy
        self._spool.write(record.tobytes())
        self._images[image_id] = (self._spooled, len(record))
        self._spooled += len(record)
        self._counts[observations.point] += 1
        self._error_sum[observations.point] += observations.error

    @property
    def counts(self) -> np.ndarray:
        """int64 [n]: each point's track length (0 below MIN_TRACK_LENGTH)."""
        return np.where(self._counts >= MIN_TRACK_LENGTH, self._counts, 0)

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def mean_error(self) -> np.ndarray:
        """float64 [n]: each point's mean reprojection error over its track in pixels; -1
        (COLMAP's "no error") for a point with no track."""
        counts = self.counts
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts > 0, self._error_sum / counts, -1.0)

    def offsets(self) -> np.ndarray:
        """int64 [n + 1]: point i's track is elements()[offsets[i]:offsets[i + 1]]."""
        return np.concatenate([[0], np.cumsum(self.counts)])

    def image(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(point int64 [m], xy float64 [m, 2]): the image's points2D, read from the spool:
        its observations of the points with a track, in the order added."""
        first, count = self._images.get(image_id, (0, 0))
        self._spool.flush()
        data = os.pread(self._spool.fileno(), count * _SPOOLED.itemsize, first * _SPOOLED.itemsize)
        record = np.frombuffer(data, _SPOOLED)
        record = record[self._counts[record["point"]] >= MIN_TRACK_LENGTH]
        return record["point"].astype(np.int64), record["xy"]

    def elements(self) -> np.ndarray:
        """`TRACK_ELEMENT` [total] (a read-only map of a file, built once): the tracks of
        every point in order. O(total) time, one image's observations in memory."""
        if self._tracks is None:
            self._tracks = self._build()
        return self._tracks

    def _build(self) -> np.ndarray:
        size = max(self.total, 1)  # a map cannot be empty
        self._file = tempfile.TemporaryFile(dir=self._folder, prefix=".tracks.", suffix=".spool")
        self._file.truncate(size * TRACK_ELEMENT.itemsize)
        out = np.memmap(self._file, TRACK_ELEMENT, mode="r+", shape=(size,))
        fill = self.offsets()[:-1].copy()  # where each point's next element goes
        for image_id in sorted(self._images):
            point, _ = self.image(image_id)
            slots = fill[point]
            out["image_id"][slots] = image_id
            out["point2D_idx"][slots] = np.arange(len(point))
            fill[point] += 1
        out.flush()
        del out
        return np.memmap(self._file, TRACK_ELEMENT, mode="r", shape=(size,))[: self.total]

    def close(self) -> None:
        self._spool.close()
        self._tracks = None
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> "TrackSpool":
        return self

    def __exit__(self, *_) -> None:
        self.close()
