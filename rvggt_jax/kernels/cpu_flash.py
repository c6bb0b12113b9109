"""The "cpu-flash" history-attention backend: `cpu_flash.cc` (an XLA FFI custom call over
the kernel in `cpu_flash_kernel.h`), compiled with the machine's C++ compiler and cached.

What is built, when: `prepare()` compiles the kernel for one `-march` target (default
"native", or `$RVGGT_CPU_FLASH_MARCH`, e.g. "haswell" for the AVX2 build) the first time
it is asked for, with a timeout, then loads and registers it with XLA under a lock.
`rvggt_jax.stream.resolve_options` calls it when the stream's options are resolved,
before anything is traced; `history_attention` only looks the prepared build up, so no
trace ever runs a compiler. A failed build is remembered with its reason (one line).

Where it is kept: `$RVGGT_CACHE_DIR/kernels/<key>/cpu_flash.so` (default cache folder
`~/.cache/rvggt_jax`), key = hash of both sources, the exact flags, the compiler's
`--version` output, the jaxlib version and the target (for "native", this CPU's feature
flags). Folders are made 0700; a library is loaded only if it and every folder from the
cache root down are owned by this user and writable by no one else (a shared or
world-writable cache would be code execution), else the build is refused in one line.
Concurrent first uses (several processes) wait on a lock on the build's folder, so one
compiles (to a temporary name, renamed into place) and the rest load it.
`rvggt build-kernels` builds ahead of time.
"""

import contextlib
import ctypes
import dataclasses
import hashlib
import os
import platform
import re
import shlex
import shutil
import signal
import stat
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlib

from rvggt_jax.kv_layout import KVLayout

HERE = Path(__file__).parent
SOURCES = (HERE / "cpu_flash.cc", HERE / "cpu_flash_kernel.h")
MARCH_ENV = "RVGGT_CPU_FLASH_MARCH"
BUILD_TIMEOUT_S = 300.0
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC")


class BuildError(RuntimeError):
    """The kernel could not be compiled, trusted or loaded here (one line: why)."""


@dataclasses.dataclass(frozen=True)
class Build:
    """One build of the kernel.

    Attributes:
      march: the -march target ("native", "haswell", ...).
      command: the compiler command without its output path.
      path: where the library is (or will be) kept.
      target: the FFI target name it is registered under (carries the ISA and the key,
        so a compiled program names the build it calls).
      isa: the vector ISA the loaded library was built for ("avx512", "avx2", "neon",
        "generic"); "" until loaded.
    """

    march: str
    command: tuple[str, ...]
    path: Path
    key: str
    isa: str = ""

    @property
    def target(self) -> str:
        # The path is part of the name: the same build loaded from two cache folders is two
        # libraries, and XLA keeps one handler a name.
        where = hashlib.sha256(str(self.path).encode()).hexdigest()[:6]
        return f"rvggt_history_attention_{self.isa or 'unloaded'}_{self.key[:12]}_{where}"


def default_march() -> str:
    """The -march target of the default build ("native", or `$RVGGT_CPU_FLASH_MARCH`)."""
    march = os.environ.get(MARCH_ENV) or "native"
    if not re.fullmatch(r"[A-Za-z0-9_.+-]+", march):
        raise BuildError(f"{MARCH_ENV}={march!r} is not a -march target name")
    return march


def cache_root() -> Path:
    return Path(os.environ.get("RVGGT_CACHE_DIR") or Path.home() / ".cache" / "rvggt_jax")


def _compiler() -> list[str]:
    """The compiler command: `$CXX` (it may carry arguments, as `ccache g++`) or the first
    of g++, c++, clang++ found."""
    words = shlex.split(os.environ.get("CXX", "")) or [
        next((c for c in ("g++", "c++", "clang++") if shutil.which(c)), "")
    ]
    path = shutil.which(words[0]) if words[0] else None
    if not path:
        raise BuildError("attention 'cpu-flash' needs a C++ compiler (g++ or clang++, or set CXX); none found")
    return [path, *words[1:]]


def _run(command: list[str], what: str) -> subprocess.CompletedProcess:
    """Runs `command` with the build timeout; on timeout its whole process group (the
    compiler driver and its cc1plus / ld children) is killed."""
    try:
        proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
    except OSError as error:
        raise BuildError(f"attention 'cpu-flash': {what} could not run ({error.strerror})") from None
    try:
        out, err = proc.communicate(timeout=BUILD_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise BuildError(f"attention 'cpu-flash': {what} took over {BUILD_TIMEOUT_S:.0f} s; gave up") from None
    return subprocess.CompletedProcess(command, proc.returncode, out, err)


def _compiler_version(compiler: list[str]) -> str:
    done = _run([*compiler, "--version"], f"{Path(compiler[0]).name} --version")
    return done.stdout + done.stderr


def cpu_info() -> dict[str, str]:
    """This machine's /proc/cpuinfo fields of its first CPU ({} where there is none)."""
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip():
                info.setdefault(name.strip(), value.strip())
    except OSError:
        pass
    return info


def cpu_features() -> set[str]:
    """The CPU's feature flags (x86 "flags", ARM "Features")."""
    info = cpu_info()
    return set((info.get("flags") or info.get("Features") or "").split())


# Predefined macros of a -march target -> the /proc/cpuinfo flag the CPU needs for it.
TARGET_FEATURES = {
    "__SSE4_2__": "sse4_2",
    "__AVX__": "avx",
    "__AVX2__": "avx2",
    "__FMA__": "fma",
    "__F16C__": "f16c",
    "__BMI2__": "bmi2",
    "__MOVBE__": "movbe",
    "__AVX512F__": "avx512f",
    "__AVX512BW__": "avx512bw",
    "__AVX512DQ__": "avx512dq",
    "__AVX512VL__": "avx512vl",
    "__AVX512CD__": "avx512cd",
}


def missing_features(compiler: list[str], march: str) -> list[str]:
    """The x86 features `-march=march` code uses that this CPU lacks ([] elsewhere, and for
    "native"): such a build would die of an illegal instruction at its first call."""
    if march == "native" or platform.machine() not in ("x86_64", "AMD64", "i686"):
        return []
    done = _run([*compiler, f"-march={march}", "-dM", "-E", "-x", "c++", os.devnull], f"-march={march} check")
    if done.returncode:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise BuildError(f"attention 'cpu-flash' failed to compile ({Path(compiler[0]).name}, -march={march}): {last}")
    macros = {line.split()[1] for line in done.stdout.splitlines() if line.startswith("#define ")}
    have = cpu_features()
    return [flag for macro, flag in TARGET_FEATURES.items() if macro in macros and flag not in have]


def plan(march: str | None = None, compiler: str | None = None) -> Build:
    """The build of the kernel for `march` with `compiler` (default `$CXX` or the first
    of g++, c++, clang++): its command and where it is cached. Runs `--version` only."""
    march = march or default_march()
    if compiler:
        found = shutil.which(compiler)
        if not found:
            raise BuildError(f"attention 'cpu-flash': the compiler {compiler} is not installed")
        words = [found]
    else:
        words = _compiler()
    command = (*words, *FLAGS, f"-march={march}", "-I", str(HERE), "-I", jax.ffi.include_dir(), str(SOURCES[0]))
    key = hashlib.sha256()
    try:
        parts = [*(source.read_bytes() for source in SOURCES)]
    except OSError as error:
        raise BuildError(f"attention 'cpu-flash': its sources are unreadable ({error.strerror})") from None
    parts += [" ".join(command[len(words) :]).encode(), _compiler_version(words).encode()]
    parts += [jaxlib.__version__.encode(), march.encode(), platform.machine().encode()]
    if march == "native":  # what native means differs between machines
        parts.append(" ".join(sorted(cpu_features())).encode())
    for part in parts:
        key.update(part)
        key.update(b"\0")
    digest = key.hexdigest()
    root = cache_root().absolute()
    return Build(march=march, command=command, path=root / "kernels" / digest[:16] / "cpu_flash.so", key=digest)


KERNEL = ("attention 'cpu-flash'", "a kernel")  # (who refuses, what it would load): the errors' words


def private_folder(path: Path, who: tuple[str, str] = KERNEL) -> None:
    """Makes `path` (and missing parents) 0700; a `path` that is there but no folder (a
    file, a FIFO) is refused."""
    if os.path.lexists(path) and not path.is_dir():
        raise BuildError(f"{who[0]}: {path} is not a folder")
    missing = []
    for p in (path, *path.parents):
        if p.exists():
            break
        missing.append(p)
    for p in reversed(missing):
        try:
            p.mkdir(mode=0o700)
        except FileExistsError:
            pass
        except OSError as error:
            raise BuildError(f"{who[0]}: cannot make the cache folder {p} ({error.strerror})") from None


def check_trusted(path: Path, root: Path, who: tuple[str, str] = KERNEL) -> None:
    """Raises BuildError unless `path` lies under `root`, it and every folder from `root`
    down to it are this user's, are no symbolic links and are writable by no one else,
    and no folder above `root` could let another user swap it (each one is this user's
    or root's, and one others may write has the sticky bit, as /tmp). `who`: (the one
    refusing, what it would load from there), for the error's words."""
    name, loads = who
    uid = os.getuid()
    path, root = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    if root != path and root not in path.parents:
        raise BuildError(f"{name}: {path} is outside the cache folder {root}")
    chain = [path, *[p for p in path.parents if p == root or root in p.parents]]

    def status(p):
        try:
            return os.lstat(p)
        except OSError as error:
            raise BuildError(f"{name}: cannot check {p} ({error.strerror})") from None

    for p in chain:
        info = status(p)
        if stat.S_ISLNK(info.st_mode):
            raise BuildError(f"{name}: {p} is a symbolic link; refusing to load {loads} through it")
        if info.st_uid != uid:
            raise BuildError(f"{name}: {p} belongs to another user; refusing to load {loads} from it")
        if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise BuildError(
                f"{name}: {p} is writable by others; refusing to load {loads} from it "
                "(set RVGGT_CACHE_DIR to a private folder)"
            )
    for p in root.parents:
        info = os.stat(p)  # an ancestor may be a link (/home -> /usr/home); its target is what counts
        shared = info.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not info.st_mode & stat.S_ISVTX
        if info.st_uid not in (0, uid) or shared:
            raise BuildError(
                f"{name}: {p}, above the cache folder, could let another user replace it; "
                "set RVGGT_CACHE_DIR to a private folder"
            )


def build(march: str | None = None, compiler: str | None = None) -> Build:
    """Compiles the kernel unless its build is cached; the build (not loaded). Refused
    when this CPU cannot run the target's code."""
    b = plan(march, compiler)
    lacking = missing_features(list(b.command[: b.command.index(FLAGS[0])]), b.march)
    if lacking:
        raise BuildError(f"attention 'cpu-flash': -march={b.march} needs {', '.join(lacking)}, which this CPU lacks")
    root = cache_root().absolute()
    try:
        private_folder(b.path.parent)
        check_trusted(b.path.parent, root)
        with _building(b.path.parent):
            if not b.path.exists():
                _compile(b)
        check_trusted(b.path, root)
    except OSError as error:
        raise BuildError(f"attention 'cpu-flash': cannot write its cache ({error.strerror or error})") from None
    return b


@contextlib.contextmanager
def _building(folder: Path):
    """An exclusive lock on the build's own folder while one process compiles: processes
    starting at once (a multi-process run's first use) wait and load that one build
    instead of each compiling it. The folder itself is locked, so no lock file is left.
    Without locks (no fcntl, a filesystem without them) each process compiles alone; the
    rename into place keeps the library whole either way."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _compile(b: Build) -> None:
    """Compiles `b` to a temporary name in its folder, then renames it into place."""
    fd, partial_name = tempfile.mkstemp(dir=b.path.parent, suffix=".so")
    os.close(fd)
    partial = Path(partial_name)
    try:
        done = _run([*b.command, "-o", str(partial)], f"compiling with {Path(b.command[0]).name}")
        if done.returncode:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise BuildError(f"attention 'cpu-flash' failed to compile ({Path(b.command[0]).name}): {last}")
        os.chmod(partial, 0o700)
        partial.replace(b.path)
    finally:
        partial.unlink(missing_ok=True)


_lock = threading.Lock()
_prepared: dict[tuple[str, str | None], Build | BuildError] = {}


def prepare(march: str | None = None, compiler: str | None = None) -> Build:
    """Builds (if needed), checks, loads and registers the kernel for `march`, once per
    process; a failure is remembered and raised again (BuildError, one line)."""
    march = march or default_march()
    with _lock:
        known = _prepared.get((march, compiler))
        if known is None:
            try:
                known = _load(build(march, compiler))
            except BuildError as error:
                known = error
            _prepared[(march, compiler)] = known
    if isinstance(known, BuildError):
        raise known
    return known


def _load(b: Build) -> Build:
    check_trusted(b.path, cache_root())
    try:
        library = ctypes.cdll.LoadLibrary(str(b.path))
        isa = library.RvggtKernelIsa
    except (OSError, AttributeError) as error:
        raise BuildError(f"attention 'cpu-flash' could not be loaded: {error}") from None
    isa.restype = ctypes.c_char_p
    loaded = dataclasses.replace(b, isa=isa().decode())
    try:
        jax.ffi.register_ffi_target(loaded.target, jax.ffi.pycapsule(library.RvggtHistoryAttention), platform="cpu")
    except Exception as error:  # noqa: BLE001 - XLA's registry raises its own types
        raise BuildError(f"attention 'cpu-flash' could not be registered with XLA: {error}") from None
    return loaded


def available(march: str | None = None) -> str | None:
    """None when the kernel is usable here, else why not (one line)."""
    try:
        prepare(march)
    except BuildError as error:
        return str(error)
    return None


def prepared(march: str | None = None) -> Build:
    """The build `prepare` made for `march` in this process (no compiler runs here)."""
    known = _prepared.get((march or default_march(), None))
    if known is None:
        raise RuntimeError(
            "attention 'cpu-flash' was not prepared: resolve the stream options first "
            "(rvggt_jax.stream.resolve_options), which builds the kernel outside any trace"
        )
    if isinstance(known, BuildError):
        raise known
    return known


class Cache(NamedTuple):
    """The cached keys and values the kernel reads (`kv_layout`'s layout).

    k: [L, H, Dh, C, P] the cached keys, float32, bfloat16 or int8.
    v: [L, H, C, P, Dh] the cached values, same dtype.
    k_scale, v_scale: float32 [L, H, C, P] an int8 cache's scales: the kernel
      dequantises each selected token as it reads it; None for a float cache.
    """

    k: jax.Array
    v: jax.Array
    k_scale: jax.Array | None = None
    v_scale: jax.Array | None = None


def history_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    cache: Cache,
    slots: jax.Array,
    count: jax.Array,
    layer: int | jax.Array,
    march: str | None = None,
) -> jax.Array:
    """[P, H, Dh] float32: the queries' softmax attention over their own keys and the
    first `count` entries of `slots`, every value in float32.

    Args:
      q, k, v: [P, H, Dh] the frame's queries (unscaled), keys and values.
      cache: the cached keys and values (`Cache`).
      slots: int32 [N] cache slots; the first `count` are attended.
      count: int32 [] valid entries of `slots`.
      layer: int32 [] which layer of the caches.
      march: which prepared build to call (default: `default_march()`).
    """
    k_cache, v_cache, k_scale, v_scale = cache
    layout = KVLayout.of(k_cache)
    if v_cache.shape != layout.v_shape or q.shape != (layout.tokens, layout.heads, layout.head_dim):
        raise ValueError(f"cpu-flash: q {q.shape} and caches {k_cache.shape}, {v_cache.shape} are not kv_layout's")
    if (k_scale is None) != (v_scale is None) or (k_scale is not None and k_scale.shape != layout.scale_shape):
        raise ValueError(f"cpu-flash: int8 scales must both be {layout.scale_shape}")
    no_scale = jnp.zeros((0,), jnp.float32)
    target = prepared(march).target
    f32 = jnp.float32
    count_layer = jnp.stack([jnp.asarray(count, jnp.int32), jnp.asarray(layer, jnp.int32)])
    call = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct(q.shape, f32), vmap_method="sequential")
    k_scale, v_scale = (no_scale, no_scale) if k_scale is None else (k_scale, v_scale)
    own = (q.astype(f32), k.astype(f32), v.astype(f32))
    return call(*own, k_cache, v_cache, k_scale, v_scale, slots.astype(jnp.int32), count_layer)


def self_attention(q: jax.Array, k: jax.Array, v: jax.Array, march: str | None = None) -> jax.Array:
    """[P, H, Dh] float32: the queries' softmax attention over their own keys only (the
    frame blocks); q, k, v [P, H, Dh]. The same kernel with an empty cache."""
    P, H, Dh = q.shape
    empty_k, empty_v = KVLayout(layers=1, heads=H, head_dim=Dh, slots=0, tokens=P).empty(jnp.float32)
    return history_attention(q, k, v, Cache(empty_k, empty_v), jnp.zeros((0,), jnp.int32), jnp.int32(0), 0, march=march)
