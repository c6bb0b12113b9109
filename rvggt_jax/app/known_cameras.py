"""Intrinsics the user knows: `--intrinsics fx,fy,cx,cy` (one camera) or `--intrinsics-file`
(a COLMAP `cameras.txt` / `cameras.bin`, or JSON), in input pixels, resolved per frame.

Which frame gets which camera:
- one camera in the file (or the flag): every frame;
- a COLMAP file with several cameras: by image name, through the `images.txt` / `images.bin`
  beside it (the model folder COLMAP writes);
- JSON `{"frames": [{"file_path" or "name": ..., "fx" ...}]}`: by file name (nerfstudio's
  `transforms.json` reads as is: `fl_x, fl_y, cx, cy, w, h` at the top or per frame);
  a JSON list: per input frame, in order.

Principal points: `--intrinsics` and JSON's `fx, fy, cx, cy` are in OpenCV's convention (a
pixel's centre at integer coordinates, as `cv2.calibrateCamera` gives them); COLMAP files and
nerfstudio-style JSON (`fl_x`, `fl_y` or a `camera_model`) in theirs, a pixel's centre at
+0.5, and are converted (cx - 0.5) as they are read.

A camera that records its image size (COLMAP always, JSON with `w`, `h`) is scaled to a
frame of another size with the same aspect ratio (calibrated at 1920x1080, a 960x540
video); another aspect ratio is an error. Lens distortion cannot be honoured on frames
that are not undistorted: it is ignored with a warning, fisheye models are refused.

Every file is read through `rvggt_jax.reading` (a FIFO, device or folder is one line, never
a hang; JSON is bounded in size and depth), the images file beside a COLMAP cameras file
too, so both are inputs of the run that no output may replace.
"""

import dataclasses
import math
import os
import struct
import sys
from pathlib import Path

from rvggt_jax import reading
from rvggt_jax.app import UserError

MAX_CAMERAS_BYTES = reading.MAX_JSON_BYTES  # a cameras.txt/.bin or JSON file
MAX_IMAGES_BYTES = 1 << 34  # an images.txt/.bin holds every image's 2D points: it can be large

Pinhole = tuple[float, float, float, float]  # fx, fy, cx, cy in input pixels

# COLMAP camera models: id -> (name, number of parameters, how fx, fy, cx, cy are read).
_F_CX_CY = lambda p: (p[0], p[0], p[1], p[2])  # noqa: E731 - a table of readers
_FX_FY_CX_CY = lambda p: (p[0], p[1], p[2], p[3])  # noqa: E731
COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3, _F_CX_CY),
    1: ("PINHOLE", 4, _FX_FY_CX_CY),
    2: ("SIMPLE_RADIAL", 4, _F_CX_CY),
    3: ("RADIAL", 5, _F_CX_CY),
    4: ("OPENCV", 8, _FX_FY_CX_CY),
    5: ("OPENCV_FISHEYE", 8, _FX_FY_CX_CY),
    6: ("FULL_OPENCV", 12, _FX_FY_CX_CY),
    7: ("FOV", 5, _FX_FY_CX_CY),
    8: ("SIMPLE_RADIAL_FISHEYE", 4, _F_CX_CY),
    9: ("RADIAL_FISHEYE", 5, _F_CX_CY),
    10: ("THIN_PRISM_FISHEYE", 12, _FX_FY_CX_CY),
}
_BY_NAME = {name: model_id for model_id, (name, _, _) in COLMAP_MODELS.items()}
_PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}
_REFUSED_MODELS = {"OPENCV_FISHEYE", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE"}


@dataclasses.dataclass(frozen=True)
class Camera:
    """One known camera: pinhole (fx, fy, cx, cy) in pixels of an image of size_hw (None: unknown)."""

    pinhole: Pinhole
    size_hw: tuple[int, int] | None = None

    def at(self, input_hw: tuple[int, int], where: str) -> Pinhole:
        """Its intrinsics for a frame of input_hw pixels (scaled when only the resolution differs)."""
        if self.size_hw is None or tuple(self.size_hw) == tuple(input_hw):
            return self.pinhole
        (h, w), (ch, cw) = input_hw, self.size_hw
        try:
            ratio = cw / ch
        except OverflowError:  # a JSON size of hundreds of digits
            raise UserError(f"{where}: the camera's size {cw}x{ch} is no image size") from None
        if abs(w / h - ratio) > 0.005 * ratio:
            raise UserError(
                f"{where}: the camera is {cw}x{ch} but the frames are {w}x{h}, another aspect ratio "
                "(intrinsics can be scaled to another resolution, not to a crop)"
            )
        sx, sy = w / cw, h / ch
        fx, fy, cx, cy = self.pinhole
        return _checked((fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5), f"{where}, scaled to {w}x{h}")


@dataclasses.dataclass(frozen=True)
class KnownIntrinsics:
    """The given cameras and which frame takes which.

    Attributes:
      origin: what gave them ("--intrinsics" or the file's path), for messages and run.json.
      every_frame: the one camera of every frame, or None.
      by_name: input file name -> camera.
      in_order: the camera of each input frame, by its index in the input.
    """

    origin: str
    every_frame: Camera | None = None
    by_name: dict[str, Camera] = dataclasses.field(default_factory=dict)
    in_order: tuple[Camera, ...] = ()

    def camera(self, name: str, source_index: int) -> Camera:
        """The camera of the input frame `name` (its index in the input: source_index); one
        the file does not cover is an error (a guess would be a silent wrong camera)."""
        camera = self.every_frame or self.by_name.get(name) or self.by_name.get(Path(name).stem)
        if camera is None and source_index < len(self.in_order):
            camera = self.in_order[source_index]
        if camera is None:
            raise UserError(f"{self.origin} has no camera for frame {name}")
        return camera

    def for_frame(self, frame) -> Pinhole:
        """(fx, fy, cx, cy) of a `frames.Frame` in its input pixels."""
        hw = frame.input_hw or tuple(frame.image.shape[:2])
        return self.camera(frame.name, frame.source_index).at(hw, f"{self.origin} (frame {frame.name})")

    def record(self):
        """run.json's `intrinsics_given`: the four values of one camera from the flag, else
        the file and how it maps cameras to frames."""
        if self.origin == "--intrinsics":
            return list(self.every_frame.pinhole)
        mapping = "every frame" if self.every_frame else "by name" if self.by_name else "in order"
        cameras = 1 if self.every_frame else len(set(self.by_name.values()) or self.in_order)
        return {"file": self.origin, "frames": mapping, "cameras": cameras}


def _checked(values, where: str) -> Pinhole:
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except (TypeError, ValueError):
        raise UserError(f"{where}: intrinsics must be four numbers fx, fy, cx, cy") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise UserError(f"{where}: intrinsics must be finite with fx and fy > 0, got {fx},{fy},{cx},{cy}")
    return fx, fy, cx, cy


def from_flag(text: str) -> KnownIntrinsics:
    """`--intrinsics fx,fy,cx,cy`: one camera for every frame."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise UserError(f"--intrinsics must be fx,fy,cx,cy (finite, fx and fy > 0), got {text!r}")
    try:
        return KnownIntrinsics("--intrinsics", every_frame=Camera(_checked(values, "--intrinsics")))
    except UserError:
        raise UserError(f"--intrinsics must be fx,fy,cx,cy (finite, fx and fy > 0), got {text!r}") from None


def read_file(path: str | Path) -> KnownIntrinsics:
    """`--intrinsics-file`: COLMAP cameras.txt / cameras.bin, or JSON (see the module doc)."""
    path = Path(path)
    reading.check_regular(path, "--intrinsics-file")  # missing, a folder, a FIFO: one line, never a hang
    try:
        if path.suffix.lower() == ".json":
            return _from_json(path)
        if path.suffix.lower() in (".txt", ".bin"):
            return _from_colmap(path)
    except UserError:
        raise
    except (OSError, ValueError, OverflowError, RecursionError, struct.error, IndexError) as e:
        raise UserError(f"--intrinsics-file {path}: unreadable ({type(e).__name__}: {e})") from None
    raise UserError(f"--intrinsics-file {path}: expected a COLMAP cameras.txt / cameras.bin or a .json file")


# --- JSON ---------------------------------------------------------------------------------


def _json_camera(entry: dict, where: str, inherited: dict | None = None, nerfstudio: bool = False) -> Camera:
    values = {**(inherited or {}), **{k: v for k, v in entry.items() if k in _JSON_KEYS}}
    names = [
        next((k for k in keys if k in values), None) for keys in (("fx", "fl_x"), ("fy", "fl_y"), ("cx",), ("cy",))
    ]
    if None in names:
        raise UserError(f"{where}: needs fx (or fl_x), fy (or fl_y), cx and cy")
    numbers = [values[n] for n in names]
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in numbers):
        raise UserError(f"{where}: {', '.join(names)} must be numbers, got {numbers}")
    fx, fy, cx, cy = _checked(numbers, where)
    corner = names[0] == "fl_x" or names[1] == "fl_y" or nerfstudio  # nerfstudio's: pixel centres at +0.5
    pinhole = (fx, fy, cx - 0.5, cy - 0.5) if corner else (fx, fy, cx, cy)
    size = None
    if "w" in values and "h" in values:
        size = (values["h"], values["w"])
        whole = all(isinstance(v, int) and not isinstance(v, bool) for v in size)
        if not whole or min(size) < 1:
            raise UserError(f"{where}: w and h must be the image size in whole pixels, got {values['w']}x{values['h']}")
    return Camera(pinhole, size)


_JSON_KEYS = {"fx", "fl_x", "fy", "fl_y", "cx", "cy", "w", "h"}
_JSON_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")  # nerfstudio's names


def _from_json(path: Path) -> KnownIntrinsics:
    where = f"--intrinsics-file {path}"
    data = reading.read_json(path, "--intrinsics-file", MAX_CAMERAS_BYTES)  # not JSON, too deep: one line
    if isinstance(data, list):
        if not data or not all(isinstance(e, dict) for e in data):
            raise UserError(f"{where}: a list must hold one {{fx, fy, cx, cy}} object per frame")
        cameras = tuple(_json_camera(e, f"{where}[{i}]") for i, e in enumerate(data))
        return KnownIntrinsics(str(path), in_order=cameras)
    if not isinstance(data, dict):
        raise UserError(f"{where}: expected an object or a list of objects")
    nerfstudio = "camera_model" in data
    model = data.get("camera_model", "PINHOLE")
    if not isinstance(model, str):
        raise UserError(f"{where}: camera_model must be a name such as PINHOLE, got {model!r}")
    if "frames" in data and not (isinstance(data["frames"], list) and all(isinstance(f, dict) for f in data["frames"])):
        raise UserError(f'{where}: "frames" must be a list of objects')
    if model in _REFUSED_MODELS:
        raise UserError(f"{where}: a {model} camera is not a pinhole; undistort the frames first")
    distorted = [
        k for k in _JSON_DISTORTION if any(e.get(k) for e in [data, *(data.get("frames") or [])] if isinstance(e, dict))
    ]
    if distorted:
        print(
            f"warning: {where}: its distortion ({', '.join(distorted)}) is ignored (the frames are used as they are; "
            "undistort them first for exact geometry)",
            file=sys.stderr,
        )
    shared = {k: v for k, v in data.items() if k in _JSON_KEYS}
    frames = data.get("frames")
    if frames is None:
        return KnownIntrinsics(str(path), every_frame=_json_camera(data, where, nerfstudio=nerfstudio))
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise UserError(f'{where}: "frames" must be a list of objects')
    by_name = {}
    for i, f in enumerate(frames):
        name = f.get("file_path") or f.get("name")
        if not isinstance(name, str):
            raise UserError(f"{where}: frames[{i}] has no file_path or name")
        camera = _json_camera(f, f"{where} frames[{i}]", shared, nerfstudio=nerfstudio)
        _map_name(by_name, name, camera, where)
    return KnownIntrinsics(str(path), by_name=by_name)


def _map_name(by_name: dict[str, Camera], name: str, camera: Camera, where: str) -> None:
    """Frames are matched by file name (and stem): two entries of one name with different
    cameras (cam0/0001.jpg, cam1/0001.jpg) would make the match a guess, so they are refused."""
    for key in dict.fromkeys((Path(name).name, Path(name).stem)):
        if by_name.get(key, camera) != camera:
            raise UserError(
                f"{where}: two images named {key} with different cameras; frames are matched by file name, "
                "so give each camera's frames their own run"
            )
        by_name[key] = camera


# --- COLMAP -------------------------------------------------------------------------------


def _colmap_camera(model: str, width: int, height: int, params: list[float], where: str) -> Camera:
    if model not in _BY_NAME:
        raise UserError(f"{where}: unknown COLMAP camera model {model}")
    if model in _REFUSED_MODELS:
        raise UserError(
            f"{where}: a {model} camera is not a pinhole; undistort the frames first (colmap image_undistorter)"
        )
    if width < 1 or height < 1:
        raise UserError(f"{where}: a camera of {width}x{height} pixels")
    _, count, read = COLMAP_MODELS[_BY_NAME[model]]
    if len(params) != count:
        raise UserError(f"{where}: a {model} camera has {count} parameters, got {len(params)}")
    if model not in _PINHOLE_MODELS and any(params[3 if read is _F_CX_CY else 4 :]):
        print(
            f"warning: {where}: the {model} camera's distortion is ignored (the frames are used as they are; "
            "undistort them first for exact geometry)",
            file=sys.stderr,
        )
    fx, fy, cx, cy = _checked(read(params), where)
    return Camera((fx, fy, cx - 0.5, cy - 0.5), (height, width))  # COLMAP's pixel centres are at +0.5


def _colmap_cameras_text(path: Path) -> dict[int, Camera]:
    cameras = {}
    text = reading.read_text(path, "--intrinsics-file", MAX_CAMERAS_BYTES)
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        try:
            camera_id, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(p) for p in parts[4:]]
        except (ValueError, IndexError):
            raise UserError(f"--intrinsics-file {path}:{n}: not a COLMAP camera line") from None
        cameras[camera_id] = _colmap_camera(model, width, height, params, f"--intrinsics-file {path}:{n}")
    return cameras


def _colmap_cameras_binary(path: Path) -> dict[int, Camera]:
    data, cameras = reading.read_bytes(path, "--intrinsics-file", MAX_CAMERAS_BYTES), {}
    (count,), at = struct.unpack_from("<Q", data, 0), 8
    for _ in range(count):
        camera_id, model_id, width, height = struct.unpack_from("<iiQQ", data, at)
        at += 24
        if model_id not in COLMAP_MODELS:
            raise UserError(f"--intrinsics-file {path}: unknown COLMAP camera model id {model_id}")
        name, n_params, _ = COLMAP_MODELS[model_id]
        params = list(struct.unpack_from(f"<{n_params}d", data, at))
        at += 8 * n_params
        cameras[camera_id] = _colmap_camera(name, width, height, params, f"--intrinsics-file {path}")
    if at != len(data):
        raise UserError(f"--intrinsics-file {path}: not a COLMAP cameras.bin ({len(data) - at} bytes left over)")
    return cameras


def _colmap_image_cameras(folder: Path, binary: bool) -> dict[str, int] | None:
    """image name -> camera id from the images file beside the cameras file (None: none there;
    one that is there but not a regular file: UserError). Read as an input of the run."""
    text, bin_ = folder / "images.txt", folder / "images.bin"
    what = "--intrinsics-file's images file"
    if binary and os.path.lexists(bin_):
        data, names = reading.read_bytes(bin_, what, MAX_IMAGES_BYTES), {}
        (count,), at = struct.unpack_from("<Q", data, 0), 8
        for _ in range(count):
            camera_id = struct.unpack_from("<i", data, at + 4 + 56)[0]
            at += 4 + 56 + 4
            end = data.index(b"\0", at)
            name = data[at:end].decode()
            (points,) = struct.unpack_from("<Q", data, end + 1)
            at = end + 1 + 8 + 24 * points
            names[name] = camera_id
        if at != len(data):
            raise UserError(f"--intrinsics-file: {bin_} is not a COLMAP images.bin ({len(data) - at} bytes off)")
        return names
    if os.path.lexists(text):
        lines = [
            line for line in reading.read_text(text, what, MAX_IMAGES_BYTES).splitlines() if not line.startswith("#")
        ]
        names, at = {}, 0
        while at < len(lines):  # each image: its pose line, then its 2D points line (empty if none)
            if not lines[at].strip():
                at += 1
                continue
            parts = lines[at].split(maxsplit=9)
            names[parts[9]] = int(parts[8])
            at += 2
        return names
    return None


def _from_colmap(path: Path) -> KnownIntrinsics:
    binary = path.suffix.lower() == ".bin"
    cameras = _colmap_cameras_binary(path) if binary else _colmap_cameras_text(path)
    if not cameras:
        raise UserError(f"--intrinsics-file {path}: holds no camera")
    if len(cameras) == 1:
        return KnownIntrinsics(str(path), every_frame=next(iter(cameras.values())))
    images = _colmap_image_cameras(path.parent, binary)
    if images is None:
        raise UserError(
            f"--intrinsics-file {path}: {len(cameras)} cameras, and no images.{'bin' if binary else 'txt'} beside it "
            "to say which frame takes which"
        )
    by_name = {}
    for name, camera_id in images.items():
        if camera_id not in cameras:
            raise UserError(f"--intrinsics-file {path}: image {name} names camera {camera_id}, not in the file")
        _map_name(by_name, name, cameras[camera_id], f"--intrinsics-file {path}")
    return KnownIntrinsics(str(path), by_name=by_name)
