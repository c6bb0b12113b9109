"""`rvggt view OUT_DIR`: an output folder in a viser web viewer.

Reads only what `rvggt reconstruct` writes: cameras.json (poses, intrinsics), depth/
(16-bit depth PNGs and confidence .npy per frame) and images/ (the frames at the
model's size) for the per-frame coloured points; points.ply where no depth maps were
written. The scene shown is the frames up to the frame slider's value, each frame's points
above its own confidence percentile of the slider (as the export's --conf), at most
`max_points` points in all (a seeded subset, spread evenly over the frames): viser slows
down past a few million points.

The viewer can also be fed while a video streams (`rvggt reconstruct --view`): `Scene`
accepts frames as they finish (`add_frame`), from the host side of the chunk driver. Each
frame is its own node of the scene, so a new frame (or a step of the slider) sends only
that frame's points: the cost of showing a frame does not grow with the frames before it.

Every file is read through `rvggt_jax.reading` (a FIFO, a device or a folder where a file
should be is refused without blocking; JSON is bounded in size and depth). A whole-file
problem of cameras.json is one error line; a frame record that fails `camera_record`, or a
frame file that cannot be read, costs that frame (one warning); a damaged loops.json or
revisit costs the revisit lines (one warning), never the viewer.
"""

import bisect
import dataclasses
import io
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rvggt_jax import output_layout as layout
from rvggt_jax import reading
from rvggt_jax.app import UserError
from rvggt_jax.app.exports import DEPTH_PNG_SCALE, colmap_image_name
from rvggt_jax.pose import unproject_depth
from rvggt_jax.reading import RecordError


@dataclasses.dataclass
class ViewFrame:
    """One frame's part of the scene.

    Attributes:
      points: float32 [n, 3] world points; colors: uint8 [n, 3]; conf: float32 [n].
      c2w: float64 [3, 4] camera-to-world; fov_y: vertical field of view (radians);
      aspect: width / height; thumbnail: uint8 [h, w, 3] (small) or None.
      number: its frame number in the stream (cameras.json's "frame"; -1 unknown).
    """

    points: np.ndarray
    colors: np.ndarray
    conf: np.ndarray
    c2w: np.ndarray
    fov_y: float
    aspect: float
    thumbnail: np.ndarray | None
    number: int = -1


def initial_view(
    frames: list["ViewFrame"], fov_y: float = np.deg2rad(75.0)
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Where a new browser's camera starts: looking at the cloud along the first finite
    camera's viewing direction, its up the camera's up (-y, OpenCV), far enough back that
    most of the cloud fits a `fov_y` view. Returns (position [3], look_at [3], up [3]),
    or None while no frame has both a finite camera and finite points."""
    first = next((f for f in frames if np.isfinite(f.c2w).all()), None)
    points = [f.points[np.isfinite(f.points).all(-1)] for f in frames]
    points = np.concatenate([p for p in points if len(p)] or [np.zeros((0, 3), np.float32)])
    if first is None or not len(points):
        return None
    points = points[:: max(1, len(points) // 20000)]  # a spread subset is enough for a median
    target = np.median(points, axis=0).astype(np.float64)
    radius = float(np.percentile(np.linalg.norm(points - target, axis=-1), 80))
    radius = radius if np.isfinite(radius) and radius > 0 else 1.0
    forward, up = first.c2w[:3, 2], -first.c2w[:3, 1]
    back = 1.5 * radius / np.tan(fov_y / 2)  # the 80% sphere fills two thirds of the view's height
    return target - forward * back + up * 0.3 * radius, target, up


def _thumbnail(image: np.ndarray, width: int = 96) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


MAX_FRAME_FILE_BYTES = 1 << 30  # a frame's image, depth PNG or confidence .npy: far below this at any size
MAX_SIDE = 1 << 20  # image_size_hw: pixels a side at most (a larger record is damaged)
MAX_PLY_BYTES = 1 << 33  # points.ply (--max-points 0 keeps every point)
MAX_WARNINGS = 20  # frames left out, each its own warning; past these one line counts the rest


def camera_record(record: Any, from_file: bool = True) -> dict:
    """THE schema of a cameras.json frame record (also the live viewer's frames): its
    cleaned fields, or RecordError naming the field that fails.

    frame: int >= 0, the frame number; name: the frame's name, a file name (no "/");
    image_size_hw: (h, w), ints >= 1; c2w: float64 [3, 4] (a 4x4's top rows); intrinsics:
    float64 [3, 3]. The matrices may hold null (the tool writes a non-finite value so, and
    reads it as NaN): such a camera is a frame without a finite camera, not damage. With
    `from_file=False` (a record the tool made in memory) frame and name may be left out
    (-1, None).
    """
    if not isinstance(record, dict):
        raise RecordError("the record is not an object")
    frame, name = -1, None
    if from_file or "frame" in record:
        frame = reading.integer(reading.field(record, "frame"), "frame", low=0, high=2**63 - 1)
    if from_file or "name" in record:
        name = reading.string(reading.field(record, "name"), "name")
        if name in ("", ".", "..") or "/" in name or "\0" in name:
            raise RecordError(f"name is not a file name ({name[:40]!r})")
    size = reading.field(record, "image_size_hw")
    if not isinstance(size, list | tuple) or len(size) != 2:
        raise RecordError("image_size_hw is not two integers [h, w]")
    h, w = (reading.integer(v, "image_size_hw", low=1, high=MAX_SIDE) for v in size)
    c2w = reading.matrix(reading.field(record, "c2w"), "c2w", ((3, 4), (4, 4)), finite=False)[:3]
    k = reading.matrix(reading.field(record, "intrinsics"), "intrinsics", ((3, 3),), finite=False)
    return {"frame": frame, "name": name, "image_size_hw": (h, w), "c2w": c2w, "intrinsics": k}


def loop_record(record: Any) -> tuple[int, int]:
    """THE schema of a loops.json revisit: (frame, matched), two frame numbers (ints >= 0),
    or RecordError naming the field that fails."""
    frame = reading.integer(reading.field(record, "frame"), "frame", low=0)
    return frame, reading.integer(reading.field(record, "matched"), "matched", low=0)


def _decode(data: bytes, flags: int) -> np.ndarray | None:
    import cv2

    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:  # an empty or hostile buffer
        return None


def _read_rgb(path: Path) -> np.ndarray | None:
    """A frame's image [H, W, 3] uint8; None where there is none or it does not decode (its
    points are grey); one that is there but not a regular file: UserError."""
    import cv2

    if not os.path.lexists(path):
        return None
    bgr = _decode(reading.read_bytes(path, "frame image", MAX_FRAME_FILE_BYTES), cv2.IMREAD_COLOR)
    return None if bgr is None else bgr[..., ::-1].copy()


def _read_depth(folder: Path, stem: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """A frame's depth [H, W] (metres) and confidence [H, W] float32 from depth/: (None,
    None) without a depth PNG (a run with --no-depth), conf None without a .npy; a file that
    is there but damaged or not a regular file: ValueError or UserError naming it."""
    import cv2

    depth_png = folder / f"{stem}.png"
    if not os.path.lexists(depth_png):
        return None, None
    raw = _decode(reading.read_bytes(depth_png, "depth map", MAX_FRAME_FILE_BYTES), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{depth_png} is not a 16-bit depth PNG")
    depth = raw.astype(np.float32) / DEPTH_PNG_SCALE
    conf_path = folder / f"{stem}_conf.npy"
    if not os.path.lexists(conf_path):
        return depth, None
    data = reading.read_bytes(conf_path, "confidence map", MAX_FRAME_FILE_BYTES)
    try:
        conf = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError, EOFError):
        raise ValueError(f"{conf_path} is not a readable .npy file") from None
    if not isinstance(conf, np.ndarray) or conf.dtype.kind not in "biuf":  # a .npz, a string array
        raise ValueError(f"{conf_path} is not a numeric .npy array")
    if conf.shape != depth.shape:
        raise ValueError(f"{conf_path} is {conf.shape}, its depth map {depth.shape}")
    return depth, conf.astype(np.float32)


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def frame_from_record(
    camera: dict, depth: np.ndarray | None, conf: np.ndarray | None, image: np.ndarray | None, budget: int, seed: int
) -> ViewFrame:
    """A `ViewFrame` from a cameras.json entry (checked by `camera_record`, with frame and
    name optional: a damaged one is a RecordError naming the field), its depth [H, W] and
    confidence [H, W] (None: no points) and its image [H, W, 3] uint8 (None: grey), keeping
    at most `budget` of its points (a seeded random subset of the finite ones). A camera
    that is not finite, or whose focal lengths are not > 0 (a model's prediction can be),
    gives no points."""
    camera = camera_record(camera, from_file=False)
    c2w, k = camera["c2w"], camera["intrinsics"]
    h, w = camera["image_size_hw"]
    fy = k[1, 1]
    fov_y = float(2 * np.arctan2(h / 2, fy)) if np.isfinite(fy) and fy > 0 else 1.0
    points = np.zeros((0, 3), np.float32)
    colors = np.zeros((0, 3), np.uint8)
    confs = np.zeros((0,), np.float32)
    focal_ok = k[0, 0] > 0 and k[1, 1] > 0
    if depth is not None and np.isfinite(c2w).all() and np.isfinite(k).all() and focal_ok:
        world = unproject_depth(depth, k, c2w).reshape(-1, 3)
        rgb = image.reshape(-1, 3) if image is not None and image.shape[:2] == depth.shape else None
        c = conf.reshape(-1) if conf is not None else np.ones(depth.size, np.float32)
        ok = np.flatnonzero((depth.reshape(-1) > 0) & np.isfinite(world).all(-1) & np.isfinite(c))
        if len(ok) > budget:
            ok = np.sort(np.random.default_rng(seed).choice(ok, budget, replace=False))
        points, confs = world[ok], c[ok].astype(np.float32)
        colors = rgb[ok] if rgb is not None else np.full((len(ok), 3), 160, np.uint8)
    thumb = _thumbnail(image) if image is not None else None
    return ViewFrame(points, colors, confs, c2w, fov_y, w / h, thumb, camera["frame"])


def load_loops(out_dir: Path, numbers: list[int]) -> list[tuple[int, int]]:
    """loops.json's revisits (each checked by `loop_record`) as pairs of indices into the
    frames numbered `numbers` (a pair whose matched frame is not in the folder, e.g. a
    map's, is left out); [] if there is no loops.json. Never an error (`reconstruct --view`
    calls it after its run): a damaged loops.json is one warning and no revisits, damaged
    revisits in it are one warning and left out. It is read as the run's own file (not an
    input: the run that wrote it may write it again)."""
    path = Path(out_dir) / layout.LOOPS
    if not os.path.lexists(path):
        return []
    try:
        loops = reading.field(reading.read_json(path, "revisits file", as_input=False), "loops")
        if not isinstance(loops, list):
            raise RecordError("loops is not a list")
    except UserError as e:  # not a regular file, too large or deep, not JSON: the message names the file
        _warn(f"no revisits shown: {e}")
        return []
    except RecordError as e:
        _warn(f"no revisits shown: {path} is damaged ({e})")
        return []
    at = {int(n): i for i, n in enumerate(numbers)}
    pairs, damaged = [], []
    for j, loop in enumerate(loops):
        try:
            frame, matched = loop_record(loop)
        except RecordError as e:
            damaged.append(f"loops[{j}]: {e}")
            continue
        if frame in at and matched in at:
            pairs.append((at[frame], at[matched]))
    if damaged:
        _warn(f"{len(damaged)} revisit(s) of {path} left out as damaged (first: {damaged[0]})")
    return pairs


def load_output(out_dir: Path, max_points: int) -> list[ViewFrame]:
    """The frames of an output folder (see the module docstring): a whole-file problem of
    cameras.json is a UserError (one line); a frame whose record fails `camera_record`, or
    whose depth PNG, confidence or image is there but damaged or not a regular file, is left
    out with a warning naming the file (and the field), the first MAX_WARNINGS of them one
    by one, the rest counted."""
    out_dir = Path(out_dir)
    cameras_json = out_dir / layout.CAMERAS
    if not os.path.lexists(cameras_json):
        raise UserError(f"{out_dir} is not an rvggt output folder (no cameras.json)")
    data = reading.read_json(cameras_json, "camera file")  # not regular, too large or deep, not JSON: one line
    cameras = data.get("frames") if isinstance(data, dict) else None
    if cameras is None:
        raise UserError(f"{cameras_json} is damaged: it is not an object with a frames list")
    if not isinstance(cameras, list):
        raise UserError(f"{cameras_json} is damaged: its frames are not a list")
    if not cameras:
        raise UserError(f"{cameras_json} lists no frames")
    budget = max(1, max_points // len(cameras))
    # The frames' images: images/ (colmap/images/ in a folder written before that layout, 2026-12)
    images = next(
        (out_dir / f for f in (layout.IMAGES, "colmap/images") if (out_dir / f).is_dir()), out_dir / layout.IMAGES
    )
    frames, left_out = [], 0
    for i, cam in enumerate(cameras):
        try:  # a damaged entry or file costs its frame (one warning), never the viewer
            cam = camera_record(cam)
            depth, conf = _read_depth(out_dir / layout.DEPTH, layout.depth_stem(cam["frame"]))
            image = _read_rgb(images / colmap_image_name(str(cam["name"])))
            frames.append(frame_from_record(cam, depth, conf, image, budget, seed=i))
        except RecordError as e:  # the record: its field
            left_out += 1
            if left_out <= MAX_WARNINGS:
                _warn(f"frame {i} of {cameras_json} not shown: {e}")
        except (UserError, ValueError) as e:  # one of its files, named in the message
            left_out += 1
            if left_out <= MAX_WARNINGS:
                _warn(f"frame {i} of {out_dir} not shown: {e}")
    if left_out > MAX_WARNINGS:
        _warn(f"{left_out - MAX_WARNINGS} more frames of {out_dir} not shown ({left_out} in all)")
    if not frames:
        raise UserError(f"{out_dir}/cameras.json is damaged: no frame of it can be shown")
    if not any(len(f.points) for f in frames):  # written with --no-depth: the exported cloud, on frame 0
        cloud = _read_ply(out_dir / layout.POINTS)
        if cloud is not None:
            xyz, rgb = cloud
            if len(xyz) > max_points:
                keep = np.random.default_rng(0).choice(len(xyz), max_points, replace=False)
                xyz, rgb = xyz[keep], rgb[keep]
            frames[0] = dataclasses.replace(frames[0], points=xyz, colors=rgb, conf=np.ones(len(xyz), np.float32))
    return frames


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """points.ply's finite points and their colours (grey where it has none); None without
    one, and for a damaged one (after one warning)."""
    if not os.path.lexists(path):
        return None
    import trimesh

    try:
        data = reading.read_bytes(path, "point cloud", MAX_PLY_BYTES)
    except UserError as e:
        _warn(f"the point cloud is not shown: {e}")
        return None
    try:
        cloud = trimesh.load(io.BytesIO(data), file_type="ply")
        xyz = np.asarray(cloud.vertices, np.float32).reshape(-1, 3)
        colors = getattr(cloud, "colors", None)
        rgb = np.asarray(colors)[:, :3].astype(np.uint8) if colors is not None and len(colors) == len(xyz) else None
    except Exception as e:  # noqa: BLE001 - whatever a damaged PLY makes trimesh raise: the cloud, not the viewer
        _warn(f"the point cloud is not shown: {path} is not a readable PLY ({type(e).__name__})")
        return None
    rgb = rgb if rgb is not None else np.full((len(xyz), 3), 160, np.uint8)
    finite = np.isfinite(xyz).all(-1)
    return xyz[finite], rgb[finite]


def _rotation_to_wxyz(r: np.ndarray) -> np.ndarray:
    from rvggt_jax.pose import rotation_to_quaternion_wxyz

    return np.asarray(rotation_to_quaternion_wxyz(r), np.float64)


class Scene:
    """A viser server showing frames, with the frame slider, play button, confidence
    percentile, point size and point budget controls.

    Args:
      frames: the frames to show at the start (more can come with `add_frame`).
      host, port: where the viewer listens.
      max_points: at most this many points drawn (the budget is shared by the frames).
    """

    def __init__(self, frames: list[ViewFrame], host: str = "127.0.0.1", port: int = 8080, max_points: int = 1_000_000):
        import viser

        _check_address(host, port)  # viser's server thread would die on it and leave us waiting
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.frames: list[ViewFrame] = []
        self.max_points = max_points
        self._lock = threading.RLock()  # slider callbacks redraw while a frame is being added
        gui = self.server.gui
        self.frame_slider = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self.play = gui.add_checkbox("play", initial_value=False)
        self.conf_slider = gui.add_slider("confidence percentile", min=0, max=99, step=1, initial_value=20)
        self.size_slider = gui.add_slider("point size", min=0.001, max=0.05, step=0.001, initial_value=0.01)
        self.show_cameras = gui.add_checkbox("cameras", initial_value=True)
        self.status = gui.add_markdown("")
        self._drawn_upto = -1  # the last frame drawn (the slider's value when the scene was drawn)
        self._shown: dict[int, int] = {}  # frame -> its points drawn now
        self._without_camera: list[int] = []  # the frames whose camera is not finite (not drawn), in order
        self._total_points = 0  # of every frame added
        self._drawn_points = 0  # drawn now (the sum of _shown)
        self._fraction = 1.0  # of each frame's points drawn: max_points' share, set by each full redraw
        self._lo = self._hi = None  # the extent of the finite camera centres
        self._aimed = False  # whether new browsers' starting view has been set from the scene
        self.frame_slider.on_update(lambda _: self._slider_moved())
        for control in (self.conf_slider, self.size_slider, self.show_cameras):
            control.on_update(lambda _: self.redraw())
        self._stop = threading.Event()
        self._player = threading.Thread(target=self._play_loop, daemon=True)
        self._player.start()
        for frame in frames:
            self.add_frame(frame, redraw=False)
        self._aim(self.frames)
        self.frame_slider.value = max(0, len(self.frames) - 1)
        if self.frames:
            self.redraw()  # sets the budget's fraction for what is there

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def show_loops(self, pairs: list[tuple[int, int]]) -> int:
        """Draws each revisit (frame index, matched frame index) as a line between the two
        cameras (both finite); returns how many were drawn."""
        with self._lock:
            ends = [
                (self.frames[a].c2w[:3, 3], self.frames[b].c2w[:3, 3]) for a, b in pairs if max(a, b) < len(self.frames)
            ]
            ends = [np.stack(e) for e in ends if np.isfinite(e[0]).all() and np.isfinite(e[1]).all()]
            if ends:
                self.server.scene.add_line_segments(
                    "/loops", points=np.stack(ends), colors=(200, 40, 200), thickness=3.0, thickness_units="screen"
                )
            else:
                self.server.scene.remove_by_name("/loops")
            return len(ends)

    def add_frame(self, frame: ViewFrame, redraw: bool = True) -> None:
        """Adds one finished frame; the slider follows it if it was at the last frame. A new
        frame draws only its own points and camera (the rest of the scene is left as it
        is), so a live run shows each frame at once however long it has run."""
        with self._lock:
            at_end = self.frame_slider.value >= len(self.frames) - 1
            self.frames.append(frame)
            self._track(frame)
            if redraw:  # live: the first frame with a camera and points sets the starting view
                self._aim([frame])
            self.frame_slider.max = max(1, len(self.frames) - 1)
            if not redraw:
                return
            if self._drawn_points + len(frame.points) * self._fraction > self.max_points:
                if at_end:
                    self.frame_slider.value = len(self.frames) - 1
                self.redraw()  # over the budget: every frame thinned anew (the total has grown by half)
                return
            if at_end:
                self.frame_slider.value = len(self.frames) - 1
                self._slider_moved()  # draws the new frame (a no-op if the slider's callback already did)
            self._draw_status()

    def _aim(self, frames: list[ViewFrame]) -> None:
        """New browsers start framed on the cloud (viser's default looks at the origin from
        3 m, where a room-sized cloud is a speck); set once, so a moving scene does not
        move the view under a user."""
        view = None if self._aimed else initial_view(frames)
        if view is not None:
            camera = self.server.initial_camera
            camera.position, camera.look_at, camera.up = view
            self._aimed = True

    def _track(self, frame: ViewFrame) -> None:
        """The running facts a draw needs in O(1): the points there are, the cameras' extent."""
        self._total_points += len(frame.points)
        if np.isfinite(frame.c2w).all():
            centre = frame.c2w[:3, 3]
            self._lo = centre if self._lo is None else np.minimum(self._lo, centre)
            self._hi = centre if self._hi is None else np.maximum(self._hi, centre)
        else:
            self._without_camera.append(len(self.frames) - 1)

    def _kept(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i's points above its confidence percentile, thinned by the budget's fraction
        (a seeded subset: the same points each time it is drawn at that fraction)."""
        f = self.frames[i]
        xyz, rgb = f.points, f.colors
        if len(f.conf) and self.conf_slider.value > 0:
            keep = f.conf >= np.percentile(f.conf, self.conf_slider.value)
            xyz, rgb = xyz[keep], rgb[keep]
        if self._fraction < 1.0 and len(xyz):
            n = max(1, int(len(xyz) * self._fraction))
            keep = np.sort(np.random.default_rng(i).choice(len(xyz), n, replace=False))
            xyz, rgb = xyz[keep], rgb[keep]
        return xyz, rgb

    def _draw_frame(self, i: int, current: bool) -> None:
        xyz, rgb = self._kept(i)
        self._drawn_points += len(xyz) - self._shown.get(i, 0)
        self._shown[i] = len(xyz)
        self.server.scene.add_point_cloud(
            f"/points/{i:06d}", points=xyz, colors=rgb, point_size=float(self.size_slider.value)
        )
        self._draw_camera(i, current)
        self._draw_segment(i)

    def _remove_frame(self, i: int) -> None:
        self._drawn_points -= self._shown.pop(i, 0)
        for node in ("points", "cameras", "trajectory"):
            self.server.scene.remove_by_name(f"/{node}/{i:06d}")

    def _draw_camera(self, i: int, current: bool) -> None:
        f, name = self.frames[i], f"/cameras/{i:06d}"
        if not self.show_cameras.value or not np.isfinite(f.c2w).all():
            self.server.scene.remove_by_name(name)
            return
        self.server.scene.add_camera_frustum(
            name,
            fov=f.fov_y,
            aspect=f.aspect,
            scale=self._camera_scale(),
            wxyz=_rotation_to_wxyz(f.c2w[:3, :3]),
            position=f.c2w[:3, 3],
            image=f.thumbnail,
            color=(220, 60, 40) if current else (90, 90, 200),
        )

    def _draw_segment(self, i: int) -> None:
        """The trajectory's segment into frame i, from the camera before it (both finite)."""
        name = f"/trajectory/{i:06d}"
        a, b = (self.frames[j].c2w[:3, 3] for j in (i - 1, i)) if i > 0 else (None, None)
        if a is None or not (np.isfinite(a).all() and np.isfinite(b).all()):
            self.server.scene.remove_by_name(name)
            return
        self.server.scene.add_line_segments(
            name, points=np.stack([a, b])[None], colors=(240, 160, 40), thickness=2.0, thickness_units="screen"
        )

    def _draw_status(self) -> None:
        t = min(int(self.frame_slider.value), len(self.frames) - 1)
        shown = self._drawn_points  # the frames drawn are exactly those up to the slider
        hidden = bisect.bisect_right(self._without_camera, t)
        undrawn = f" | {hidden} without a finite camera, not drawn" if hidden else ""
        budget = f"{shown:,} points shown (budget {self.max_points:,})"
        self.status.content = f"frames 0-{t} of {len(self.frames)}{undrawn} | {budget}"

    def _slider_moved(self) -> None:
        """Draws or removes only the frames between the old and the new slider value."""
        with self._lock:
            if not self.frames:
                return
            t, before = min(int(self.frame_slider.value), len(self.frames) - 1), self._drawn_upto
            if t == before:
                return
            for i in range(before + 1, t + 1):  # forward: the frames now shown
                self._draw_frame(i, current=i == t)
            for i in range(t + 1, before + 1):  # back: the frames now hidden
                self._remove_frame(i)
            if 0 <= before < t:
                self._draw_camera(before, current=False)
            if t < before:
                self._draw_camera(t, current=True)
            self._drawn_upto = t
            self._draw_status()

    def redraw(self) -> None:
        """The whole scene again (a control changed, or the budget ran out): every frame up
        to the slider, each frame's share of `max_points` set anew, two thirds of it filled
        (the rest takes new frames live until the total has grown by half)."""
        with self._lock:
            total = self._total_points
            self._fraction = 1.0 if total <= self.max_points else (2 / 3) * self.max_points / total
            t = min(int(self.frame_slider.value), len(self.frames) - 1)
            for i in range(len(self.frames)):
                if i <= t:
                    self._draw_frame(i, current=i == t)
                else:
                    self._remove_frame(i)
            self._drawn_upto = t
            self._draw_status()

    def _camera_scale(self) -> float:
        if self._lo is None:
            return 0.05
        extent = float(np.linalg.norm(self._hi - self._lo))
        return max(0.01, min(0.2, 0.05 * extent)) if np.isfinite(extent) and extent > 0 else 0.05

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            time.sleep(0.2)
            if self.play.value and self.frames:
                self.frame_slider.value = (int(self.frame_slider.value) + 1) % len(self.frames)

    def close(self) -> None:
        self._stop.set()
        self.server.stop()


def _check_address(host: str, port: int) -> None:
    """One line for a port outside 0-65535 or a host this machine cannot listen on (a
    taken port is fine: viser moves to the next free one)."""
    import socket

    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise UserError(f"port {port} is outside 0-65535")
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
        family, _, _, _, address = infos[0]
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((address[0], 0))
    except OSError as e:
        raise UserError(f"cannot listen on {host}: {e.strerror or e}") from None


def serve(out_dir: Path, host: str, port: int, max_points: int) -> Scene:
    """Loads `out_dir` and starts the viewer on it (returns at once; the server runs in
    its own threads)."""
    frames = load_output(out_dir, max_points)
    scene = Scene(frames, host=host, port=port, max_points=max_points)
    scene.show_loops(load_loops(out_dir, [f.number for f in frames]))
    return scene
