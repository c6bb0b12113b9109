"""Minimal safetensors reading and streaming writing (the format is 8 bytes of header
length, a JSON header, then raw little-endian tensor bytes).

Written here rather than depending on the `safetensors` package because the writer
must stream: the header is known from the target shapes before any tensor exists, so
a 4.7 GB conversion never holds more than one tensor in memory.
"""

import json
import os
import struct
from collections.abc import Callable, Iterable
from pathlib import Path

import ml_dtypes  # installed with jax (its bfloat16): a vectorised, exact bfloat16 <-> float32 cast
import numpy as np

from rvggt_jax.errors import UserError

_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_BF16 = "BF16"
_NAMES = {v: k for k, v in _DTYPES.items()} | {np.dtype(ml_dtypes.bfloat16): _BF16}
MAX_HEADER = 100 * 1024 * 1024


class SafetensorsError(ValueError):
    pass


def _little_endian(dtype) -> np.dtype:
    dtype = np.dtype(dtype)
    return dtype if dtype.itemsize == 1 or dtype == ml_dtypes.bfloat16 else dtype.newbyteorder("<")


class SafetensorsFile:
    """Lazy reader: tensors are memory-mapped on access, one at a time."""

    def __init__(self, path: str | Path):
        from rvggt_jax.reading import open_file, parse_json

        with open_file(path, "weights file") as f:  # a FIFO or device: one line, never a wait
            self.path = Path(path)
            size = os.fstat(f.fileno()).st_size
            head = f.read(8)
            if len(head) != 8:
                raise SafetensorsError(f"{path}: too short to be a safetensors file")
            (n,) = struct.unpack("<Q", head)
            if n > MAX_HEADER or 8 + n > size:
                raise SafetensorsError(f"{path}: not a safetensors file (bad header length)")
            try:
                header = parse_json(f.read(n), f"{path}'s header")  # bounded nesting
            except UserError as e:
                raise SafetensorsError(f"{path}: not a safetensors file ({e})") from None
        if not isinstance(header, dict):
            raise SafetensorsError(f"{path}: not a safetensors file (header is not a dict)")
        metadata = header.pop("__metadata__", None) or {}
        if not (isinstance(metadata, dict) and all(isinstance(v, str) for v in metadata.values())):
            raise SafetensorsError(f"{path}: corrupt header (__metadata__ must map names to strings)")
        self.metadata = metadata
        self._entries = header
        self._data_start = 8 + n
        self._size = size
        is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
        for name, e in header.items():
            ok = (
                isinstance(e, dict)
                and {"dtype", "shape", "data_offsets"} <= set(e)
                and isinstance(e["dtype"], str)
                and isinstance(e["shape"], list)
                and all(is_int(d) and d >= 0 for d in e["shape"])
                and isinstance(e["data_offsets"], list)
                and len(e["data_offsets"]) == 2
                and all(is_int(o) for o in e["data_offsets"])
            )
            if ok:
                a, b = e["data_offsets"]
                ok = 0 <= a <= b and self._data_start + b <= size
            if not ok:
                raise SafetensorsError(f"{path}: corrupt entry for {name!r}")

    def keys(self):
        return list(self._entries)

    def shape(self, name) -> tuple:
        return tuple(self._entries[name]["shape"])

    def dtype_name(self, name) -> str:
        return self._entries[name]["dtype"]

    def get(self, name) -> np.ndarray:
        """One tensor as a NumPy array (bfloat16 widened to float32, exactly)."""
        arr = self.stored(name)
        return arr.astype(np.float32) if arr.dtype == ml_dtypes.bfloat16 else arr

    def stored(self, name) -> np.ndarray:
        """One tensor in its stored dtype (bfloat16 as `ml_dtypes.bfloat16`): a read-only
        view of the file, for a caller that converts while it copies."""
        e = self._entries[name]
        a, b = e["data_offsets"]
        shape = tuple(e["shape"])
        kind = e["dtype"]
        dt = np.dtype("<u2") if kind == _BF16 else _DTYPES.get(kind)
        if dt is None:
            raise SafetensorsError(f"{self.path}: unsupported dtype {kind} for {name!r}")
        count = int(np.prod(shape)) if shape else 1
        if (b - a) != count * dt.itemsize:
            raise SafetensorsError(f"{self.path}: size mismatch for {name!r}")
        arr = (
            np.memmap(self.path, dtype=dt, mode="r", offset=self._data_start + a, shape=(count,))
            if count
            else np.zeros((0,), dt)
        )
        arr = np.asarray(arr).reshape(shape)
        return arr.view(ml_dtypes.bfloat16) if kind == _BF16 else arr


def write_streaming(
    path: str | Path,
    entries: Iterable[tuple[str, tuple, np.dtype, Callable[[], np.ndarray]]],
    metadata: dict[str, str] | None = None,
    progress: Callable[[str], None] | None = None,
):
    """Writes tensors produced one at a time, atomically (temp file + rename).

    Args:
      path: output file.
      entries: (name, shape, dtype, make) with make() -> np.ndarray of that shape/dtype,
        called once, in order, after the header is written.
      metadata: string -> string metadata stored in the header.
      progress: optional callback called with each name after it is written.
    """
    entries = list(entries)
    header, offset = {}, 0
    for name, shape, dtype, _ in entries:
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize if shape else np.dtype(dtype).itemsize
        header[name] = {
            "dtype": _NAMES[_little_endian(dtype)],
            "shape": list(shape),
            "data_offsets": [offset, offset + nbytes],
        }
        offset += nbytes
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    from rvggt_jax.files import atomic_open  # the one writer of the tool's files (it checks the destination)

    with atomic_open(path) as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for name, shape, dtype, make in entries:
            arr = np.ascontiguousarray(make(), dtype=_little_endian(dtype))
            if arr.shape != tuple(shape):
                raise SafetensorsError(f"{name}: produced shape {arr.shape}, header says {tuple(shape)}")
            arr.tofile(f)
            del arr
            if progress:
                progress(name)
