"""Small random models and inputs shared by tests, benchmarks and the demo."""

import contextlib
import dataclasses
from pathlib import Path

import jax
import numpy as np

from rvggt_jax.config import ModelConfig, StreamOptions
from rvggt_jax.params import init_params
from rvggt_jax.presets import PRESETS
from rvggt_jax.retrieval import RetrievalConfig

# The suite's canonical small stream: the small model at 28x28 with 4 slots, a budget
# of 3 (anchor 1 + top_k 2), bounded, 4 frames a compiled call. Tests that use exactly
# these share their compiled programs (through the persistent compilation cache, across
# modules and processes), so the suite compiles a handful of programs, not one a test.
SMALL_HW = (28, 28)
SMALL_CAPACITY = 4
SMALL_CHUNK = 4


def small_options(**changes) -> StreamOptions:
    """The canonical small stream's options (`changes` replace fields)."""
    return dataclasses.replace(StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), bounded=True), **changes)


def small_config() -> ModelConfig:
    """A random-weight model small enough for many CPU test runs (preset "small")."""
    return PRESETS["small"][0]


def small_model(seed: int = 0) -> tuple[ModelConfig, dict]:
    """(config, random params) of the "small" preset."""
    cfg = small_config()
    return cfg, init_params(cfg, jax.random.PRNGKey(seed))


def random_frames(t: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """[t, h, w, 3] float32 uniform noise in [0, 1]."""
    return np.random.default_rng(seed).uniform(0, 1, (t, h, w, 3)).astype(np.float32)


def write_images(folder: Path, n: int, size: tuple[int, int] = (70, 56), seed: int = 0) -> Path:
    """n PNG frames of size (W, H): overlapping crops of one random texture, 4 px apart."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (size[1], size[0] + 4 * n, 3), dtype=np.uint8)
    for i in range(n):
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), base[:, 4 * i : 4 * i + size[0]])
    return folder


class _NormalPool:
    """Standard-normal values for many large tensors at memory speed: one draw of a prime
    length, read cyclically from a moving offset (rows of no tensor repeat each other)."""

    def __init__(self, seed: int, size: int = 1_000_003):
        self.values, self.offset = np.random.default_rng(seed).standard_normal(size, dtype=np.float32), 0

    def fill(self, out: np.ndarray) -> None:
        """Fills the flat float32 `out` with the next len(out) values."""
        n, size, at, done = out.size, self.values.size, self.offset, 0
        while done < n:
            run = min(n - done, size - at)
            out[done : done + run] = self.values[at : at + run]
            done, at = done + run, (at + run) % size
        self.offset = (self.offset + 7919 + n) % size


def official_random_tensor(name: str, shape: tuple[int, ...], normal: _NormalPool, out: np.ndarray) -> np.ndarray:
    """float32 random values for one tensor of an official StreamVGGT state dict, by its
    key, written into the flat float32 `out` (at least the tensor's size; the filled
    view is returned): norms' weights 1, layer scales 0.5, fan-in scaled weights, small
    biases, unit-scale tokens (the scales of `init_params`, so every path moves the outputs)."""
    values = out[: int(np.prod(shape))]
    leaf = name.rsplit(".", 1)[-1]
    if leaf == "weight" and len(shape) == 1:
        values[:] = 1.0
    elif leaf == "gamma":
        values[:] = 0.5
    else:
        normal.fill(values)
        if leaf in ("bias", "in_proj_bias"):
            np.multiply(values, np.float32(0.02), out=values)
        elif leaf in ("weight", "in_proj_weight"):
            np.divide(values, np.float32(np.sqrt(np.prod(shape[1:]))), out=values)
        else:
            np.multiply(values, np.float32(0.5), out=values)
    return values.reshape(shape)


def write_official_checkpoint(path: Path, shapes: dict[str, tuple[int, ...]], seed: int = 0, dtype=None) -> Path:
    """A randomly initialised checkpoint in the official key layout (`shapes`: official key
    -> shape, e.g. the fixtures' full-size manifest) as a `.safetensors` file, written one
    tensor at a time from two buffers the size of the largest tensor (fresh arrays per
    tensor cost more in page faults than the values). bfloat16 by default: it halves the
    full 1.2B model's file (2.5 GB), and unlike float16 it converts at memory speed."""
    import ml_dtypes

    from rvggt_jax.safetensors_io import write_streaming

    dtype = np.dtype(ml_dtypes.bfloat16 if dtype is None else dtype)
    largest = max((int(np.prod(shape)) for shape in shapes.values()), default=0)
    scratch, stored = np.empty(largest, np.float32), np.empty(largest, dtype)
    normal = _NormalPool(seed)

    def make(name, shape):
        values = official_random_tensor(name, shape, normal, scratch)
        out = stored[: values.size].reshape(shape)
        np.copyto(out, values, casting="same_kind")
        return out

    entries = [(name, tuple(shape), dtype, lambda n=name, s=tuple(shape): make(n, s)) for name, shape in shapes.items()]
    write_streaming(path, entries)
    return path


class MJPEGServer:
    """A loopback MJPEG camera (multipart/x-mixed-replace over HTTP on 127.0.0.1) for the
    live tests and benchmarks: `frames` (JPEG bytes) in a loop at `fps`, every connection
    counted (`connections`) and each frame's send time kept (`sent`: perf_counter seconds).

    `limit`: after that many frames the camera stalls (the connection stays open, silent).
    Use as a context manager; `url` is the stream's address."""

    def __init__(self, frames: list[bytes], fps: float = 30.0, limit: int | None = None):
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.frames, self.fps, self.limit, self.connections, self.sent = frames, fps, limit, 0, []
        self._stop = threading.Event()
        camera = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - the http.server API
                camera.connections += 1
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                camera._send(self.wfile)

            def log_message(self, *args):
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}/stream.mjpg"

    def _send(self, out) -> None:
        import time

        start, i = time.perf_counter(), 0
        try:
            while not self._stop.is_set():
                if self.limit is not None and i >= self.limit:
                    self._stop.wait()  # stalled: open and silent until the server stops
                    break
                jpg = self.frames[i % len(self.frames)]
                out.write(b"-" * 2 + b"frame\r\nContent-Type: image/jpeg\r\n")  # the multipart boundary
                out.write(f"Content-Length: {len(jpg)}\r\n\r\n".encode() + jpg + b"\r\n")
                out.flush()
                self.sent.append(time.perf_counter())
                i += 1
                time.sleep(max(0.0, start + i / self.fps - time.perf_counter()))  # on the camera's clock, no drift
        except (BrokenPipeError, ConnectionResetError):
            pass

    def __enter__(self) -> "MJPEGServer":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._server.shutdown()
        self._server.server_close()


def texture_jpegs(n: int = 30, size: tuple[int, int] = (140, 80), seed: int = 0) -> list[bytes]:
    """n JPEG frames (W, H = size) panning over one random texture, 8 px a frame."""
    import cv2

    w, h = size
    texture = (np.random.default_rng(seed).random((h, w + 8 * n, 3)) * 255).astype(np.uint8)
    return [cv2.imencode(".jpg", texture[:, 8 * i : 8 * i + w])[1].tobytes() for i in range(n)]


@contextlib.contextmanager
def float64_network():
    """Inside: every float32 the package names is float64 (`jnp.float32`, module constants
    such as `layers.F32`, and float32 default arguments), so a network built and run
    inside, with jax_enable_x64 on, computes in float64 throughout (its precomputed
    float32 tables, RoPE's and the DPT resize's, become constants of a float64 program).
    For finite-difference checks of gradients; never in production."""
    import inspect
    import sys

    import jax.numpy as jnp

    if not jax.config.jax_enable_x64:
        raise RuntimeError("float64_network needs jax_enable_x64 (jax.enable_x64(True))")
    f32, f64 = jnp.float32, jnp.float64
    patched = []

    def swap(obj, attr, value):
        patched.append((obj, attr, getattr(obj, attr)))
        setattr(obj, attr, value)

    swap(jnp, "float32", f64)
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith("rvggt_jax"):
            continue
        for attr, value in list(vars(module).items()):
            if value is f32:
                swap(module, attr, f64)
            elif inspect.isfunction(value) and value.__module__ == name:
                if value.__defaults__ and any(d is f32 for d in value.__defaults__):
                    swap(value, "__defaults__", tuple(f64 if d is f32 else d for d in value.__defaults__))
                if value.__kwdefaults__ and any(d is f32 for d in value.__kwdefaults__.values()):
                    swap(value, "__kwdefaults__", {k: f64 if d is f32 else d for k, d in value.__kwdefaults__.items()})
    try:
        yield
    finally:
        for obj, attr, old in reversed(patched):
            setattr(obj, attr, old)
