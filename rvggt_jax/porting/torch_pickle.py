"""Reading a `torch.save` zip checkpoint without torch, and without running its code.

A torch checkpoint is a zip archive holding `<prefix>/data.pkl` (a pickle of the state
dict whose tensors reference storages by persistent id) and one raw little-endian file
per storage, `<prefix>/data/<key>`. Pickle can call any importable callable, so the
unpickler here admits only the handful of globals a plain state dict needs and refuses
everything else before it is resolved: a hostile file fails with an error, and no code
from it runs.
"""

import collections
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class UnsafeCheckpointError(pickle.UnpicklingError):
    """The pickle references a global outside the state-dict allow-list."""


_STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


@dataclass(frozen=True)
class _StorageType:
    name: str


@dataclass(frozen=True)
class _Storage:
    key: str
    dtype_name: str
    numel: int


@dataclass(frozen=True)
class TensorRef:
    """A tensor of the checkpoint, not yet read: where its bytes are and how to view them."""

    storage: _Storage
    offset: int
    shape: tuple
    stride: tuple

    @property
    def dtype_name(self) -> str:
        return self.storage.dtype_name.replace("Storage", "").lower()


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    return TensorRef(storage, int(storage_offset), tuple(int(s) for s in size), tuple(int(s) for s in stride))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
}
_ALLOWED.update({("torch", name): _StorageType(name) for name in _STORAGE_DTYPES})


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafeCheckpointError(
                f"refusing to load: the checkpoint's pickle references {module}.{name}, "
                "which a plain state dict never needs (a hostile or non-state-dict file)"
            ) from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise UnsafeCheckpointError(f"refusing to load: unexpected persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid
        return _Storage(str(key), stype.name, int(numel))


class TorchCheckpoint:
    """A torch zip checkpoint opened for lazy, per-tensor reading."""

    def __init__(self, path: str | Path):
        from rvggt_jax.reading import check_regular

        self.path = check_regular(path, "weights file")  # a FIFO or device: one line, never a wait
        try:
            self._zip = zipfile.ZipFile(self.path)
        except zipfile.BadZipFile as e:
            raise ValueError(f"{path}: not a readable torch zip checkpoint (truncated or damaged: {e})") from None
        pkls = [n for n in self._zip.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkls) != 1:
            raise ValueError(f"{path}: not a torch checkpoint (no single <name>/data.pkl inside)")
        self._prefix = pkls[0][: -len("data.pkl")]
        try:
            with self._zip.open(pkls[0]) as f:
                obj = _RestrictedUnpickler(f).load()
        except UnsafeCheckpointError:
            raise
        except Exception as e:  # noqa: BLE001 - garbage, empty or damaged pickle bytes
            detail = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ValueError(f"{path}: its data.pkl is not a readable pickle ({detail})") from None
        if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
            obj = obj["model"]  # a training checkpoint wrapping the state dict
        if not isinstance(obj, dict) or not all(isinstance(v, TensorRef) for v in obj.values()):
            raise ValueError(f"{path}: the pickle is not a flat state dict of tensors")
        self.tensors: dict[str, TensorRef] = dict(obj)

    def keys(self):
        return list(self.tensors)

    def shape(self, name) -> tuple:
        return self.tensors[name].shape

    def dtype_name(self, name) -> str:
        return self.tensors[name].dtype_name

    def stored(self, name) -> np.ndarray:
        """`get`: a zip member is read into memory whole anyway."""
        return self.get(name)

    def get(self, name) -> np.ndarray:
        """Reads one tensor as a contiguous NumPy array (bfloat16 widened to float32)."""
        ref = self.tensors[name]
        dt = _STORAGE_DTYPES[ref.storage.dtype_name]
        try:
            raw = self._zip.read(f"{self._prefix}data/{ref.storage.key}")
        except (zipfile.BadZipFile, KeyError, OSError) as e:  # a CRC error, a missing storage
            raise ValueError(f"{self.path}: cannot read the storage of {name!r} ({e})") from None
        buf = np.frombuffer(raw, dtype=dt)
        if buf.size < ref.storage.numel:
            raise ValueError(f"{self.path}: storage of {name!r} is truncated")
        if not ref.shape:
            arr = buf[ref.offset : ref.offset + 1].reshape(())
        else:
            need = ref.offset + 1 + sum((n - 1) * s for n, s in zip(ref.shape, ref.stride))
            if min(ref.shape) > 0 and need > buf.size:
                raise ValueError(f"{self.path}: tensor {name!r} runs past its storage")
            arr = np.lib.stride_tricks.as_strided(
                buf[ref.offset :], shape=ref.shape, strides=tuple(s * dt.itemsize for s in ref.stride)
            )
        arr = np.array(arr, copy=True)
        if ref.storage.dtype_name == "BFloat16Storage":
            arr = (arr.astype(np.uint32) << 16).view(np.float32)
        return arr
