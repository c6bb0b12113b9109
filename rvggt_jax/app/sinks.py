"""Where each finished frame goes while the video streams: one interface, a list of sinks.

The stream loop (`app.stream_loop`) turns every finished chunk into `FinishedFrame`s
(cameras converted once, for the whole chunk: `chunk_cameras`) and hands each to every
sink in turn: the point spool, the depth maps, the COLMAP images, the live viewer, the
Rerun recording. A sink that writes files names them in the run's `Written` manifest,
which run.json lists (so a later `--overwrite` knows them as this run's).
"""

import dataclasses
from pathlib import Path
from typing import Protocol

import jax.numpy as jnp
import numpy as np

from rvggt_jax import output_layout as layout
from rvggt_jax.app import exports
from rvggt_jax.app.known_cameras import KnownIntrinsics
from rvggt_jax.files import atomic_write, make_dirs, npy_bytes
from rvggt_jax.pose import camera_to_world, extrinsics, intrinsics, intrinsics_after_preprocess, unproject_depth
from rvggt_jax.stream import FrameOutputs


@dataclasses.dataclass(frozen=True)
class Cameras:
    """Cameras of n frames (OpenCV axes; world = frame 0's camera).

    Attributes:
      w2c: float32 [n, 3, 4] world-to-camera [R | t].
      c2w: float32 [n, 3, 4] camera-to-world.
      k: [n, 3, 3] the pinhole intrinsics in model pixels: predicted (float32), or given
        (float64, mapped exactly).
    """

    w2c: np.ndarray
    c2w: np.ndarray
    k: np.ndarray

    @staticmethod
    def concatenate(parts: list["Cameras"]) -> "Cameras":
        return Cameras(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Cameras)))


def chunk_cameras(pose_enc: np.ndarray, frames, given: KnownIntrinsics | None = None) -> Cameras:
    """The cameras of a chunk's frames and their poses pose_enc [n, 9], converted once for
    all n frames: the predicted intrinsics, or each frame's `given` (fx, fy, cx, cy) in
    input pixels mapped through its preprocessing (its input size to the model's)."""
    hw = tuple(frames[0].image.shape[:2])
    pose = jnp.asarray(pose_enc)
    w2c = extrinsics(pose)
    if given is None:
        k = np.asarray(intrinsics(pose, hw))
    else:
        k = np.stack(
            [intrinsics_after_preprocess(given.for_frame(f), f.input_hw or hw, hw) for f in frames]
        )  # float64, exact
    return Cameras(w2c=np.asarray(w2c), c2w=np.asarray(camera_to_world(w2c)), k=k)


@dataclasses.dataclass(frozen=True)
class FinishedFrame:
    """One frame as the sinks see it.

    Attributes:
      number: its frame number in the stream (a resumed run's continue the saved state's).
      source: the source's `frames.Frame` (its image float32 [H, W, 3] in [0, 1], name, ...).
      depth: float32 [H, W]; depth_conf: float32 [H, W].
      w2c, c2w: float32 [3, 4]; k: float32 [3, 3] its intrinsics (model pixels).
      points: float32 [M, 3] the frame's kept world points; colors: uint8 [M, 3].
      pixels: int32 [M, 2] each kept point's pixel (u, v) in the frame (`kept_points`);
        None: not known (the COLMAP tracks then lack the points' source observations).
    """

    number: int
    source: object
    depth: np.ndarray
    depth_conf: np.ndarray
    w2c: np.ndarray
    c2w: np.ndarray
    k: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class PointChoice:
    """How a frame's exported points are made (`OutputSettings`' fields of the same names)."""

    points: str = "pointmap"
    conf_percentile: float = 50.0


def kept_points(
    outputs: FrameOutputs, j: int, frame, cameras: Cameras, choice: PointChoice
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame j's kept world points float32 [M, 3], colours uint8 [M, 3] and pixels int32
    [M, 2] (u, v: the column and row each point comes from): the point head's map
    ("pointmap") or the depth unprojected ("depth") with the frame's camera (its
    intrinsics the given ones where given: `chunk_cameras`), the finite ones above the
    frame's confidence percentile."""
    if choice.points == "pointmap":
        world, conf = outputs["world_points"][j], outputs["world_points_conf"][j]
    else:
        world = unproject_depth(outputs["depth"][j, ..., 0], cameras.k[j], cameras.c2w[j])
        conf = outputs["depth_conf"][j]
    ok = np.isfinite(conf) & np.isfinite(world).all(-1)
    if choice.conf_percentile > 0 and ok.any():
        ok &= conf >= np.percentile(conf[ok], choice.conf_percentile)
    rows, cols = np.nonzero(ok)  # row-major, the order of world[ok]
    pixels = np.stack([cols, rows], axis=1).astype(np.int32)
    return world[ok].astype(np.float32), np.round(frame.image[ok] * 255).astype(np.uint8), pixels


class Written:
    """Writes the run's files by their names relative to --out (run.json's list of them is
    the run's `output_folder.Manifest`, which records every file as it is committed)."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir

    def write(self, relative: str, data: bytes | str) -> None:
        atomic_write(self.out_dir / relative, data)


class Sink(Protocol):
    """Where each finished frame goes. A sink that keeps what it was given for the end of
    the run also has `keep_first(n)`: forget all but the first n frames (an abort cut the
    chunk in flight, whose frames are not exported)."""

    def add(self, frame: FinishedFrame) -> None: ...


class PointSink:
    """Spools each frame's depth map and its points, with each point's frame and pixel
    (`exports.PointSpool`), for the capped cloud and the COLMAP tracks."""

    def __init__(self, spool: exports.PointSpool):
        self.spool = spool
        self._after: list[int] = []  # the spool's count after each frame

    def add(self, frame: FinishedFrame) -> None:
        index = self.spool.add_depth(frame.depth)  # the frame's index in the stream (its depth's)
        self.spool.add(frame.points, frame.colors, index, frame.pixels)
        self._after.append(self.spool.count)

    def keep_first(self, n: int) -> None:
        self.spool.truncate(self._after[n - 1] if n else 0, frames=n)
        del self._after[n:]


class _FolderSink:
    """A sink writing files into its FOLDER of --out (made when the sink is)."""

    FOLDER = ""

    def __init__(self, written: Written):
        self.written = written
        make_dirs(written.out_dir / self.FOLDER)


class DepthSink(_FolderSink):
    """depth/NNNNNN.png (16-bit, `exports.DEPTH_PNG_SCALE`) and NNNNNN_conf.npy per frame."""

    FOLDER = layout.DEPTH

    def add(self, frame: FinishedFrame) -> None:
        self.written.write(layout.depth_png(frame.number), exports.depth_png_bytes(frame.depth))
        self.written.write(layout.depth_conf(frame.number), npy_bytes(frame.depth_conf))


class ColmapImageSink(_FolderSink):
    """images/: each model input frame, which the COLMAP cameras and transforms.json describe."""

    FOLDER = layout.IMAGES

    def add(self, frame: FinishedFrame) -> None:
        name = exports.colmap_image_name(frame.source.name)
        self.written.write(f"{self.FOLDER}/{name}", exports.rgb_png_bytes(frame.source.image))


class ViewerSink:
    """The live viewer (`viewer.Scene`): each frame's depth unprojected with its camera
    (the given intrinsics where given), coloured by the frame (the reading `rvggt view` makes of the files)."""

    def __init__(self, scene):
        from rvggt_jax.app.viewer import frame_from_record

        self.scene, self._from_record = scene, frame_from_record
        self.budget = max(1, scene.max_points // 256)  # a long live run keeps the viewer's budget for many frames

    def add(self, frame: FinishedFrame) -> None:
        hw = frame.source.image.shape[:2]
        camera = {
            "c2w": frame.c2w.tolist(),
            "intrinsics": frame.k.tolist(),
            "image_size_hw": list(hw),
            "frame": frame.number,
        }
        image = np.round(frame.source.image * 255).astype(np.uint8)
        self.scene.add_frame(self._from_record(camera, frame.depth, frame.depth_conf, image, self.budget, frame.number))


class RerunSink:
    """A Rerun recording (`rerun_log.RerunLog`) of every frame."""

    def __init__(self, recording):
        self.recording = recording

    def add(self, frame: FinishedFrame) -> None:
        rgb = np.clip(frame.colors, 0, 255).astype(np.uint8)
        self.recording.frame(
            frame.number, frame.source.image, frame.depth, frame.depth_conf, frame.c2w, frame.k, frame.points, rgb
        )
