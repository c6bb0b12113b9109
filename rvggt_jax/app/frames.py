"""Lazy frame sources (video file, image folder, glob) with the official preprocessing.

Frames are decoded one at a time, so the length of the input never costs memory, and
preprocessed as the official code does (`rvggt_jax.preprocess`).

Every file is read through `rvggt_jax.reading`: an image's bytes with `read_bytes`, a video
checked with `check_regular` before OpenCV opens it by name, so a FIFO or a device named as
the input, or sitting in an image folder under an image's name, is one line, never a hang.
"""

import glob as globlib
import io
import math
import os
import re
import stat
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

# FFmpeg inside OpenCV prints its own diagnostics on stderr (e.g. "moov atom not
# found"); we report unreadable videos ourselves in one line.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np
from PIL import Image  # noqa: E402

from rvggt_jax import reading
from rvggt_jax.app import UserError
from rvggt_jax.preprocess import TARGET_WIDTH, preprocess

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


# Larger images are refused before they are decoded (a 20000x20000 PNG would need
# 1.2 GB as RGB and is resized to 518 pixels wide anyway).
MAX_IMAGE_PIXELS = 100_000_000
MAX_IMAGE_BYTES = 1 << 31  # an image file's bytes (read whole, then decoded)


def _to_uint8_rgb(img: Image.Image) -> np.ndarray:
    """[H, W, 3] uint8 of any PIL mode: 16- and 32-bit integer images are scaled from
    their full range (PIL's own conversion would clip them to 255, reading white),
    float images are taken as [0, 1]; alpha is composited on white as the official
    loader does."""
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N"):
        gray = np.asarray(img, np.uint16).astype(np.float32) / 65535.0
    elif img.mode == "I":
        a = np.asarray(img, np.int64)
        gray = a.astype(np.float32) / (65535.0 if a.max(initial=0) > 255 else 255.0)
    elif img.mode == "F":
        gray = np.asarray(img, np.float32)
    else:
        if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
            img = img.convert("RGBA")
            bg = Image.new("RGBA", img.size, (255, 255, 255, 255))
            img = Image.alpha_composite(bg, img)
        return np.asarray(img.convert("RGB"))
    gray = np.clip(np.nan_to_num(gray), 0.0, 1.0)
    return np.repeat(np.round(gray * 255).astype(np.uint8)[..., None], 3, axis=-1)


def _read_image(path: Path) -> np.ndarray:
    data = reading.read_bytes(path, "image", MAX_IMAGE_BYTES)  # not a regular file (a FIFO): one line
    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.width * img.height > MAX_IMAGE_PIXELS:
                raise UserError(
                    f"image {path} is {img.width}x{img.height}, over the limit of {MAX_IMAGE_PIXELS:,} pixels"
                )
            return _to_uint8_rgb(img)
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise UserError(f"cannot read image {path}: {e}") from None


def _check_image_files(files: list[Path]) -> None:
    """Before any frame is read: an image name that is not a regular file (a FIFO, a device,
    a folder named x.png) is one line now, not a failure (or a wait) at its turn. One stat
    each; a file that cannot be stat'ed is left to its read, which says why."""
    for f in files:
        try:
            mode = os.stat(f).st_mode
        except OSError:
            continue
        if not stat.S_ISREG(mode):
            raise UserError(f"image {f} is {reading.kind_of(mode)}, not a regular file")


@dataclass
class Frame:
    index: int  # position in the sampled sequence (the frame number the model sees)
    source_index: int  # frame or file index in the input
    name: str
    image: np.ndarray  # float32 [H, W, 3] in [0, 1]
    input_hw: tuple[int, int] | None = None  # the frame's size in the input, before preprocessing
    arrived: float | None = None  # live sources: time.perf_counter() when the frame was received


class FrameSource(Protocol):
    """What a run asks of its input (`FileSource`, `ArraySource`, `LiveSource`).

    Attributes:
      kind: "images", "video", "array" or "live" (a live source's outputs go out as soon
        as they are done, never held back to overlap the next chunk).
      expected_frames: how many frames the sampling should yield (the progress line; a
        video's is its container's estimate), None if unknown.
      exact_frames: the count chunks and unbounded streams are fitted to, where the
        source offers one known before any frame is read (an image list); None for a
        video (its container's estimate), a live source (unknown) and an array (the
        demo's program stays the default chunk's).
      frames_decoded: where a video stopped decoding (None: not a video, or not yet).
      files: an image list's files, in order (None for other kinds): inputs a run must
        never write over.
    """

    kind: str
    frames_decoded: int | None
    files: list[Path] | None

    @property
    def expected_frames(self) -> int | None: ...

    @property
    def exact_frames(self) -> int | None: ...

    def sampling(self) -> dict:
        """What decides which frames it yields: a resumed state must see the same."""
        ...

    def camera_names(self, in_order: bool) -> list[tuple[str, int]]:
        """(name, input index) of the frames known intrinsics must cover, checked before
        any compute; `in_order`: the intrinsics are a list by frame position."""
        ...

    def live_counts(self) -> tuple[int, int] | None:
        """(received, dropped) of a live source so far, else None."""
        ...

    def close(self) -> None:
        """Lets go of a camera or a connection (a no-op for files)."""
        ...

    def __iter__(self) -> Iterator[Frame]: ...


class FileSource:
    """Iterates preprocessed frames of one input lazily.

    Args:
      spec: a video file, a folder of images, or a glob pattern.
      every: keep every k-th input frame.
      fps: for videos, sample at about this rate (overrides `every`).
      max_frames: stop after this many sampled frames.
      target_width: model input width (518 for the official model).
      strict: a video that stops decoding before its container's frame count is an error
        (by default a one-line warning; `frames_decoded` says how far it got).
    """

    def __init__(
        self,
        spec: str,
        every: int = 1,
        fps: float | None = None,
        max_frames: int | None = None,
        target_width: int = TARGET_WIDTH,
        strict: bool = False,
    ):
        self.strict, self.frames_decoded = strict, None
        if every < 1:
            raise UserError(f"--every must be >= 1, got {every}")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise UserError(f"--fps must be a number > 0, got {fps}")
        if max_frames is not None and max_frames < 1:
            raise UserError(f"--max-frames must be >= 1, got {max_frames}")
        self.spec, self.every, self.fps, self.max_frames, self.width = spec, every, fps, max_frames, target_width
        path = Path(spec)
        self.files: list[Path] | None = None
        self.video: Path | None = None
        if not path.exists() and any(ch in spec for ch in "*?["):  # an existing path wins over a glob
            self.files = sorted(Path(p) for p in globlib.glob(spec) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise UserError(f"no images match {spec!r}")
            _check_image_files(self.files)
        elif path.is_dir():
            self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise UserError(f"folder {path} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
            _check_image_files(self.files)
        elif path.exists():
            self.video = reading.check_regular(path, "input")  # a FIFO or device: one line, before OpenCV waits on it
            cap = cv2.VideoCapture(str(path))
            ok = cap.isOpened() and cap.read()[0]
            self.native_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
            self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            cap.release()
            if not ok:
                raise UserError(f"OpenCV cannot open {path} as a video")
        else:
            raise UserError(f"input {spec!r} does not exist")
        if fps is not None and self.video is None:
            raise UserError("--fps applies to a video input; for images use --every")
        self._size: tuple[int, int] | None = None
        self._warned = False

    @property
    def expected_frames(self) -> int | None:
        """How many frames the sampling should yield (for the progress line; a video's
        count is the container's estimate), None if unknown."""
        if self.files is not None:
            n = -(-len(self.files) // self.every)
        elif self.frame_count > 0:
            n = -(-self.frame_count // self.every)
            if self.fps and self.native_fps > 0:
                n = max(1, int(self.frame_count * min(1.0, self.fps / self.native_fps)))
        else:
            return None
        return min(n, self.max_frames) if self.max_frames else n

    @property
    def kind(self) -> str:
        return "video" if self.video else "images"

    @property
    def exact_frames(self) -> int | None:
        return self.expected_frames if self.files is not None else None

    def sampling(self) -> dict:
        return {"input": str(Path(self.spec).resolve()), "every": self.every, "fps": self.fps, "width": self.width}

    def camera_names(self, in_order: bool) -> list[tuple[str, int]]:
        if self.files is not None:
            return [(self.files[i].name, i) for i in range(0, len(self.files), self.every)][: self.max_frames]
        if not in_order or self.fps is not None or self.frame_count <= 0:
            return []  # by name, a video's frames are checked as they come; at a rate, its last is unknown
        count, most, every = self.frame_count, self.max_frames, self.every
        last = min(count - 1, (most - 1) * every if most else count - 1) // every * every
        return [(f"{self.video.stem}_{last:06d}", last)]  # a list by position must reach the last sampled frame

    def live_counts(self) -> None:
        return None

    def close(self) -> None:
        pass

    def _conform(self, image: np.ndarray, name: str) -> np.ndarray:
        """Frames must share one size: later frames of another size are resized, with a warning."""
        if self._size is None:
            self._size = image.shape[:2]
        elif image.shape[:2] != self._size:
            if not self._warned:
                print(
                    f"warning: {name} is {image.shape[1]}x{image.shape[0]}, not "
                    f"{self._size[1]}x{self._size[0]}; resizing frames of other sizes",
                    file=sys.stderr,
                )
                self._warned = True
            image = cv2.resize(image, (self._size[1], self._size[0]), interpolation=cv2.INTER_AREA)
        return image

    def _raw(self) -> Iterator[tuple[int, str, np.ndarray]]:
        if self.files is not None:
            for i, f in enumerate(self.files):
                if i % self.every == 0:
                    yield i, f.name, None  # decoded lazily below
            return
        cap = cv2.VideoCapture(str(reading.check_regular(self.video, "input")))
        step_s = 1.0 / self.fps if self.fps else None
        next_t, i = 0.0, 0
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    self._ended_at(i)
                    break
                take = (i % self.every == 0) if step_s is None else None
                if step_s is not None:
                    t = i / self.native_fps if self.native_fps > 0 else cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    take = t + 1e-9 >= next_t
                    if take:
                        next_t += step_s
                if take:
                    yield i, f"{self.video.stem}_{i:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()

    def _ended_at(self, decoded: int) -> None:
        """The video's frames ran out after `decoded`: short of its frame count is a loss
        the user hears of (a warning, or with `strict` an error), never silent."""
        self.frames_decoded = decoded
        if 0 < decoded < self.frame_count:
            message = f"{self.video} stopped decoding after {decoded} of its {self.frame_count} frames (damaged?)"
            if self.strict:
                raise UserError(message + "; --strict makes that an error")
            print(f"warning: {message}; going on with the {decoded}", file=sys.stderr)

    def __iter__(self) -> Iterator[Frame]:
        n = 0
        for src_i, name, rgb in self._raw():
            if self.max_frames is not None and n >= self.max_frames:
                return
            if rgb is None:
                rgb = _read_image(self.files[src_i])
            try:
                image = self._conform(preprocess(rgb, self.width), name)
            except ValueError as e:
                raise UserError(f"{name}: {e}") from None
            yield Frame(n, src_i, name, image, tuple(rgb.shape[:2]))
            n += 1


class ArraySource:
    """Frames already in memory (the demo): float32 [T, H, W, 3] in [0, 1]."""

    kind = "array"
    frames_decoded = None
    files = None
    exact_frames = None  # known, but a demo's program is the default chunk's (as every earlier run's)

    def __init__(self, frames: np.ndarray, name: str = "frame"):
        self.frames, self.name = frames, name

    @property
    def expected_frames(self) -> int:
        """Known in advance: the progress line shows a total and an ETA."""
        return len(self.frames)

    def sampling(self) -> dict:
        return {"input": self.name, "every": 1, "fps": None, "width": None}

    def camera_names(self, in_order: bool) -> list[tuple[str, int]]:
        return []

    def live_counts(self) -> None:
        return None

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[Frame]:
        for i, img in enumerate(self.frames):
            yield Frame(i, i, f"{self.name}_{i:06d}", img)


STALL_SECONDS = 5.0  # a live source that sends nothing this long after its first frame has stopped
LIVE_PREFIXES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://")


def camera_index(text: str) -> bool:
    """Whether `text` is a camera number: ASCII digits only (str.isdigit() also takes "²",
    which int() refuses)."""
    return re.fullmatch(r"[0-9]+", text) is not None


def is_live(spec: str) -> bool:
    """A camera: an index with no such path ("0"; "camera:0" always), a video device
    (/dev/video0), or a network stream URL. A path that exists is always a path (a folder
    named 2024, a file named 0)."""
    if spec.startswith("camera:") or spec.startswith(LIVE_PREFIXES):
        return True
    if Path(spec).exists() and not spec.startswith("/dev/video"):
        return False
    return camera_index(spec) or spec.startswith("/dev/video")


class LiveSource:
    """Frames of a camera or network stream (anything OpenCV opens) as they arrive.

    A reader thread keeps only the newest frame: each time the stream asks for a frame
    it gets the newest one, and frames that arrived while it was busy are dropped and
    counted (`dropped`, `received`), so the reconstruction follows the camera instead of
    falling behind it. Ends at `max_frames` frames, after `duration` seconds, when the
    source ends, or when the run is interrupted.
    """

    kind = "live"
    frames_decoded = None
    files = None
    exact_frames = None

    def __init__(
        self,
        spec: str,
        target_width: int = TARGET_WIDTH,
        max_frames: int | None = None,
        duration: float | None = None,
        open_timeout: float = 15.0,
    ):
        if max_frames is not None and max_frames < 1:
            raise UserError(f"--max-frames must be >= 1, got {max_frames}")
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise UserError(f"--duration must be a number of seconds > 0, got {duration}")
        self.spec, self.width, self.max_frames, self.duration = spec, target_width, max_frames, duration
        self.every, self.fps = 1, None
        self.received = self.dropped = 0
        index = spec.removeprefix("camera:")
        if spec.startswith("camera:") and not camera_index(index):
            raise UserError(f"a camera is camera:N with N a number, got {spec!r}")
        self._cap = cv2.VideoCapture(int(index) if camera_index(index) else spec)
        if not self._cap.isOpened():
            raise UserError(f"cannot open the live source {spec}")
        self._latest: tuple[float, np.ndarray] | None = None
        self._ended = False
        self._closed = threading.Event()
        self._cond = threading.Condition()
        self._open_timeout = open_timeout
        self._size: tuple[int, int] | None = None
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    @property
    def expected_frames(self) -> int | None:
        return self.max_frames

    def sampling(self) -> dict:
        return {"input": str(Path(self.spec).resolve()), "every": 1, "fps": None, "width": self.width}

    def camera_names(self, in_order: bool) -> list[tuple[str, int]]:
        return []  # frames not yet taken: each is checked as it comes

    def live_counts(self) -> tuple[int, int]:
        with self._cond:
            return self.received, self.dropped

    def _read(self) -> None:
        while not self._closed.is_set():
            ok, bgr = self._cap.read()
            with self._cond:
                if self._closed.is_set():  # arrived after the run stopped asking: not counted
                    break
                if not ok:
                    self._ended = True
                    self._cond.notify_all()
                    break
                self.received += 1
                if self._latest is not None:
                    self.dropped += 1  # never taken: the stream was busy
                self._latest = (time.perf_counter(), bgr)
                self._cond.notify_all()
        self._cap.release()

    def _newest(self, timeout: float) -> tuple[float, np.ndarray] | None:
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self._ended, timeout=timeout)
            item, self._latest = self._latest, None
            return item

    def __iter__(self) -> Iterator[Frame]:
        start = time.perf_counter()
        n = 0
        try:
            while self.max_frames is None or n < self.max_frames:
                if self.duration is not None and time.perf_counter() - start >= self.duration:
                    return
                item = self._newest(self._open_timeout if n == 0 else STALL_SECONDS)
                if item is None:
                    if n == 0 and not self._ended:
                        raise UserError(f"the live source {self.spec} sent no frame in {self._open_timeout:.0f} s")
                    if not self._ended:  # a stream that stalls ends the run, said so (not a quiet success)
                        wanted = f" of the {self.max_frames} asked for" if self.max_frames else ""
                        print(
                            f"warning: the live source {self.spec} sent no frame in {STALL_SECONDS:.0f} s: "
                            f"ending after {n} frame(s){wanted}",
                            file=sys.stderr,
                        )
                    return
                arrived, bgr = item
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                image = preprocess(rgb, self.width)
                if self._size is None:
                    self._size = image.shape[:2]
                elif image.shape[:2] != self._size:
                    image = cv2.resize(image, (self._size[1], self._size[0]), interpolation=cv2.INTER_AREA)
                yield Frame(n, n, f"live_{n:06d}", image, tuple(rgb.shape[:2]), arrived)
                n += 1
        finally:
            self.close()

    def close(self) -> None:
        """Stops the reader; a frame that arrived but was never taken counts as dropped,
        so `received - dropped` is exactly the frames this source yielded."""
        self._closed.set()
        self._thread.join(timeout=2.0)
        with self._cond:
            if self._latest is not None:
                self.dropped += 1
                self._latest = None
