"""What attention "auto" stands for, by measurement, resolved once before any trace.

On the CPU, "auto" times every CPU backend that can run ("cpu-flash", "blocked", "xla")
on the stream's real shapes (one global layer: the history attention over the budget's
frames plus a frame block's self-attention; compilation apart) and keeps the fastest.
The choice is cached per machine fingerprint (CPU model, vector ISA, threads, jaxlib,
the kernel build) and shape class in `$RVGGT_CACHE_DIR/attention_choice.json`, so a
machine measures a shape class once. Accelerators get "xla" until
`experiments/gpu_checks.py` has measured the others there. `Choice.record()` is what
run.json keeps.
"""

import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import statistics
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from rvggt_jax import reading
from rvggt_jax.errors import UserError
from rvggt_jax.kernels import cpu_flash
from rvggt_jax.kv_layout import KVLayout
from rvggt_jax.nn.block import AttentionInputs
from rvggt_jax.nn.history_attention import History, attend_frame, attend_history, resolve_backend

CPU_CANDIDATES = ("cpu-flash", "blocked", "xla")
# "xla" materialises the history logits [H, P, N * P]; past this it is not timed (it
# loses by far there, BENCHMARKS.md, and would take the machine's memory to measure).
XLA_LOGITS_LIMIT_BYTES = 1 << 30
REPS = 3
CHOICE_FILE = "attention_choice.json"


@dataclasses.dataclass(frozen=True)
class AttentionShape:
    """One global layer's attention problem: the class a choice is made and cached for.

    Attributes:
      heads, head_dim: H and Dh of the global blocks.
      tokens: P tokens a frame.
      history: frames attended besides the frame itself in steady state (the budget, or
        every slot for policy "full").
      dtype: the matmul dtype, "float32" or "bfloat16".
      cache_dtype: how the K/V cache is stored ("" = in `dtype`; "int8" with scales).
    """

    heads: int
    head_dim: int
    tokens: int
    history: int
    dtype: str
    cache_dtype: str = ""

    @property
    def kv_dtype(self) -> str:
        return self.cache_dtype or self.dtype

    def key(self) -> str:
        cache = f"-cache-{self.cache_dtype}" if self.cache_dtype and self.cache_dtype != self.dtype else ""
        return f"H{self.heads}-Dh{self.head_dim}-P{self.tokens}-N{self.history}-{self.dtype}{cache}"


@dataclasses.dataclass(frozen=True)
class Choice:
    """Which backend runs, and why.

    Attributes:
      backend: the resolved name (never "auto").
      how: "explicit" (asked for by name), "measured" (timed now), "cached" (timed
        earlier on this machine, read back), "platform" (no measurement on this
        platform yet) or "saved" (the backend a resumed state or map was streamed with).
      timings_ms: candidate -> median ms of one layer (history + frame attention).
      skipped: candidate -> why it was not timed.
      machine: the fingerprint the choice is cached under.
      shape: the shape class.
    """

    backend: str
    how: str
    timings_ms: dict[str, float] = dataclasses.field(default_factory=dict)
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)
    machine: dict = dataclasses.field(default_factory=dict)
    shape: AttentionShape | None = None

    def describe(self) -> str:
        """'measured: cpu-flash 12.1 ms, blocked 30.2 ms a layer' and the like."""
        if not self.timings_ms:
            return self.how
        fastest_first = sorted(self.timings_ms.items(), key=lambda kv: kv[1])
        return f"{self.how}: " + ", ".join(f"{name} {ms:.1f} ms" for name, ms in fastest_first) + " a layer"

    def record(self) -> dict:
        """The JSON-ready record (run.json's "attention_choice")."""
        return {
            "backend": self.backend,
            "how": self.how,
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
            "skipped": dict(self.skipped),
            "machine": dict(self.machine),
            "shape": dataclasses.asdict(self.shape) if self.shape else None,
        }


def machine_fingerprint() -> dict:
    """What a measured choice depends on besides the shapes."""
    info, flags = cpu_flash.cpu_info(), cpu_flash.cpu_features()
    isa = [f for f in ("avx512f", "avx2", "fma", "asimd", "sve") if f in flags]
    threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        build = cpu_flash.plan()
        kernel = f"{build.march}:{build.key[:16]}"
    except cpu_flash.BuildError:
        kernel = "none"
    return {
        "cpu": info.get("model name") or platform.processor() or platform.machine(),
        "isa": "+".join(isa) or platform.machine(),
        "threads": threads,
        "jaxlib": jaxlib.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "kernel": kernel,
    }


def _fingerprint_key(machine: dict) -> str:
    return hashlib.sha256(json.dumps(machine, sort_keys=True).encode()).hexdigest()[:16]


def _inputs(shape: AttentionShape, seed: int = 0):
    """Random [P, H, Dh] projections and a cache of exactly `history` slots, all valid."""
    P, H, Dh, N = shape.tokens, shape.heads, shape.head_dim, shape.history
    rng = np.random.default_rng(seed)
    normal = lambda *s: jnp.asarray(rng.standard_normal(s, np.float32))  # noqa: E731
    q, k, v = normal(P, H, Dh), normal(P, H, Dh), normal(P, H, Dh)
    qkv = AttentionInputs(q=q, k=k, v=v, q_normed=q, k_raw=k)
    layout = KVLayout(layers=1, heads=H, head_dim=Dh, slots=max(N, 1), tokens=P)
    k, v = layout.empty(shape.kv_dtype)
    k_scale, v_scale = layout.empty_scales(shape.kv_dtype)
    if k_scale is None:
        k, v = normal(*layout.k_shape).astype(k.dtype), normal(*layout.v_shape).astype(v.dtype)
    else:  # int8: random codes, unit scales (the kernel's work does not depend on the values)
        k = jnp.asarray(rng.integers(-127, 128, layout.k_shape, np.int8))
        v = jnp.asarray(rng.integers(-127, 128, layout.v_shape, np.int8))
        k_scale, v_scale = k_scale + np.float32(1 / 127), v_scale + np.float32(1 / 127)
    history = History(
        k=k, v=v, slots=jnp.arange(N, dtype=jnp.int32), valid=jnp.ones((N,), bool), k_scale=k_scale, v_scale=v_scale
    )
    return qkv, history


def time_backend(backend: str, shape: AttentionShape, reps: int = REPS, give_up_ms: float = float("inf")) -> float:
    """Median wall ms of one layer's history attention plus a frame block's attention
    with `backend` on `shape` (compiled first; stops early past `give_up_ms`)."""
    qkv, history = _inputs(shape)
    dtype = jnp.dtype(shape.dtype)

    @jax.jit
    def layer(qkv, history):
        return attend_history(qkv, history, 0, dtype, backend) + attend_frame(qkv, dtype, backend)

    layer(qkv, history).block_until_ready()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        layer(qkv, history).block_until_ready()
        times.append((time.perf_counter() - start) * 1e3)
        if times[-1] > give_up_ms:
            break
    return statistics.median(times)


Timer = Callable[[str, AttentionShape], float]

_lock = threading.Lock()
_known: dict[tuple, Choice] = {}


def choose(name: str, shape: AttentionShape, platform_name: str | None = None, timer: Timer | None = None) -> Choice:
    """The backend `name` stands for on `platform_name` (default JAX's) for `shape`.

    An explicit name is checked (and "cpu-flash" built), never replaced. "auto" on the
    CPU is measured (`timer(backend, shape) -> ms`, default `time_backend`), or read from
    this machine's cache of earlier measurements; a given `timer` bypasses the disk
    cache (tests inject timings). Once per process and shape class.
    """
    platform_name = platform_name or jax.default_backend()
    key = (name, platform_name, shape, timer)
    with _lock:
        if key not in _known:
            if isinstance(jnp.zeros(()), jax.core.Tracer):  # inside a trace every new array is staged
                raise ValueError(
                    f"attention {name!r} for {shape.key()} must be resolved before tracing (it may build "
                    "the kernel or time the backends): call rvggt_jax.stream.resolve_options outside jit"
                )
            _known[key] = _choose(name, shape, platform_name, timer)
        return _known[key]


def _choose(name, shape, platform_name, timer) -> Choice:
    if name != "auto":
        backend = resolve_backend(name, platform_name, shape.dtype)
        if backend == "cpu-flash":
            cpu_flash.prepare()
        return Choice(backend=backend, how="explicit", shape=shape)
    if platform_name != "cpu":
        return Choice(backend="xla", how="platform", shape=shape)
    machine = machine_fingerprint()
    skipped = {}
    why_not = cpu_flash.available()
    if why_not:
        warnings.warn(f"{why_not}: attention 'auto' chooses among the other CPU backends", stacklevel=3)
        skipped["cpu-flash"] = why_not
    logits = 4 * shape.heads * shape.tokens * shape.tokens * shape.history
    if logits > XLA_LOGITS_LIMIT_BYTES:
        skipped["xla"] = f"its history logits would take {logits / 2**30:.1f} GiB"
    candidates = [c for c in CPU_CANDIDATES if c not in skipped]
    if timer is not None:
        timings = {candidate: timer(candidate, shape) for candidate in candidates}
        return Choice(min(timings, key=timings.get), "measured", timings, skipped, machine, shape)
    cached = _read_cache(machine).get(shape.key())
    if not _valid_entry(cached, candidates):
        with _measuring_lock():  # processes started together measure once and agree
            cached = _read_cache(machine).get(shape.key())  # another may have measured meanwhile
            if not _valid_entry(cached, candidates):
                timings: dict[str, float] = {}
                for candidate in candidates:  # a candidate past twice the best so far cannot win: stop timing it
                    give_up = 2 * min(timings.values(), default=np.inf)
                    timings[candidate] = time_backend(candidate, shape, give_up_ms=give_up)
                backend = min(timings, key=timings.get)
                _write_cache(machine, shape, {"backend": backend, "timings_ms": timings})
                return Choice(backend, "measured", timings, skipped, machine, shape)
    return Choice(cached["backend"], "cached", cached["timings_ms"], skipped, machine, shape)


@contextlib.contextmanager
def _measuring_lock():
    """An exclusive lock on the machine's choice file, held while one process measures
    and writes: another process of the same machine and shape waits and reads that
    choice back (two measurements on a busy machine can disagree, and backends agree
    only to rounding), and no process's entry is lost to another's write. Without a
    lock (no fcntl, an unwritable cache) each process measures alone, as before."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    from rvggt_jax.files import unguarded

    path = _cache_path().with_name(CHOICE_FILE + ".lock")
    try:
        with unguarded():  # the machine's cache, not a run's output
            cpu_flash.private_folder(path.parent)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    except (OSError, cpu_flash.BuildError):  # an unwritable or untrusted cache folder: no lock
        fd = None
    try:
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:  # a filesystem without locks (some NFS): measure alone
                pass
        yield
    finally:
        if fd is not None:
            os.close(fd)  # closing releases the lock


def _valid_entry(entry, candidates) -> bool:
    """An entry as `_write_cache` writes it, naming a backend that can run now."""
    if not isinstance(entry, dict) or entry.get("backend") not in candidates:
        return False
    timings = entry.get("timings_ms")
    return isinstance(timings, dict) and all(
        isinstance(k, str) and isinstance(v, int | float) and not isinstance(v, bool) for k, v in timings.items()
    )


def _cache_path() -> Path:
    return cpu_flash.cache_root() / CHOICE_FILE


def _read_cache(machine: dict) -> dict:
    """This machine's earlier choices by shape key ({} if none or not trusted)."""
    path = _cache_path()
    try:
        cpu_flash.check_trusted(path, cpu_flash.cache_root())
        data = reading.read_json(path, "the attention cache", max_bytes=16 * 2**20, as_input=False)
        mine = data.get(_fingerprint_key(machine)) if isinstance(data, dict) else None
        return mine if isinstance(mine, dict) else {}
    except (cpu_flash.BuildError, OSError, ValueError, UserError):
        return {}


def _write_cache(machine: dict, shape: AttentionShape, entry: dict) -> None:
    """Adds one choice to the cache file (atomically; a failure only costs a re-measure)."""
    from rvggt_jax.files import atomic_write, unguarded

    path = _cache_path()
    try:
        cpu_flash.private_folder(path.parent)
        try:
            data = reading.read_json(path, "the attention cache", max_bytes=16 * 2**20, as_input=False)
            data = data if isinstance(data, dict) else {}
        except (OSError, ValueError, UserError):
            data = {}
        mine = data.get(_fingerprint_key(machine))
        data[_fingerprint_key(machine)] = {**(mine if isinstance(mine, dict) else {}), shape.key(): entry}
        with unguarded():  # the machine's cache, not a run's output
            atomic_write(path, json.dumps(data, indent=1, sort_keys=True), mode=0o600)
    except (OSError, cpu_flash.BuildError):
        pass
