"""The "cpu-flash" history-attention backend: `cpu_flash.cc`, an XLA FFI custom call,
compiled on first use with the machine's C++ compiler and cached.

The build is cached under `$RVGGT_CACHE_DIR` (default `~/.cache/rvggt_jax`) in a folder
named by a hash of the source, the jaxlib version, the compiler and this CPU's feature
flags (the library is built with -march=native), so a changed source, jax or machine
gets a fresh build and concurrent first uses (several processes) do not clash: each
compiles to a temporary name and renames it into place.
"""

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib

TARGET = "rvggt_history_attention"
SOURCE = Path(__file__).with_name("cpu_flash.cc")


class BuildError(RuntimeError):
    """The kernel could not be compiled or loaded here (one line: why)."""


def _compiler() -> str:
    name = os.environ.get("CXX") or next((c for c in ("g++", "c++", "clang++") if shutil.which(c)), None)
    if not name or not shutil.which(name):
        raise BuildError("attention 'cpu-flash' needs a C++ compiler (g++ or clang++, or set CXX); none found")
    return name


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def library_path() -> Path:
    """Where this machine's build of the kernel lives (it may not exist yet)."""
    compiler = _compiler()
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), jaxlib.__version__.encode(), compiler.encode(), _cpu_flags().encode()):
        key.update(part)
        key.update(b"\0")
    root = Path(os.environ.get("RVGGT_CACHE_DIR") or Path.home() / ".cache" / "rvggt_jax")
    return root / "kernels" / key.hexdigest()[:16] / "cpu_flash.so"


def build() -> Path:
    """Compile the kernel unless this machine's build exists; its path."""
    path = library_path()
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".so", delete=False) as tmp:
        partial = Path(tmp.name)
    command = [_compiler(), "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC"]
    command += ["-I", jax.ffi.include_dir(), str(SOURCE), "-o", str(partial)]
    try:
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise BuildError(f"attention 'cpu-flash' failed to compile ({command[0]}): {last}")
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)
    return path


@functools.cache
def register() -> None:
    """Build (if needed), load and register the kernel with XLA's CPU backend, once."""
    try:
        library = ctypes.cdll.LoadLibrary(str(build()))
    except OSError as error:
        raise BuildError(f"attention 'cpu-flash' could not be loaded: {error}") from None
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.RvggtHistoryAttention), platform="cpu")


def available() -> str | None:
    """None when the kernel is usable here, else why not (one line)."""
    try:
        register()
    except BuildError as error:
        return str(error)
    return None


def history_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    k_cache: jax.Array,
    v_cache: jax.Array,
    slots: jax.Array,
    count: jax.Array,
    layer: int | jax.Array,
) -> jax.Array:
    """[P, H, Dh] float32: the queries' softmax attention over their own keys and the
    first `count` entries of `slots`, every value in float32.

    Args:
      q, k, v: [P, H, Dh] the frame's queries (unscaled), keys and values.
      k_cache: [L, H, Dh, C, P] the cached keys, float32 or bfloat16.
      v_cache: [L, H, C, P, Dh] the cached values, same dtype.
      slots: int32 [N] cache slots; the first `count` are attended.
      count: int32 [] valid entries of `slots`.
      layer: int32 [] which layer of the caches.
    """
    register()
    f32 = jnp.float32
    count_layer = jnp.stack([jnp.asarray(count, jnp.int32), jnp.asarray(layer, jnp.int32)])
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(q.shape, f32), vmap_method="sequential")
    return call(q.astype(f32), k.astype(f32), v.astype(f32), k_cache, v_cache, slots.astype(jnp.int32), count_layer)


def self_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """[P, H, Dh] float32: the queries' softmax attention over their own keys only (the
    frame blocks); q, k, v [P, H, Dh]. The same kernel with an empty cache."""
    P, H, Dh = q.shape
    empty_k = jnp.zeros((1, H, Dh, 0, P), jnp.float32)
    empty_v = jnp.zeros((1, H, 0, P, Dh), jnp.float32)
    return history_attention(q, k, v, empty_k, empty_v, jnp.zeros((0,), jnp.int32), jnp.int32(0), 0)
