"""Memory readings for progress lines, run records and benchmarks."""

import resource
from pathlib import Path


def host_rss_mib() -> float:
    """Current resident set size of this process in MiB (Linux /proc; peak RSS elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return peak_host_rss_mib()


def peak_host_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_limit_bytes() -> int | None:
    """The memory this process may use for a stream: the first device's limit where the
    backend reports it (GPU, TPU), else, on the CPU backend, the smallest of the host's
    physical memory, the container's cgroup limit and the address-space rlimit (None if
    none is known)."""
    import os

    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    limits = []
    try:
        limits.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        pass
    for cgroup in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(cgroup).read_text().strip()
        except OSError:
            continue
        if text.isascii() and text.isdigit() and int(text) < 2**60:  # "max" or a huge number: no limit
            limits.append(int(text))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
        limits.append(soft)
    return min(limits) if limits else None


def device_memory() -> tuple[int | None, int | None]:
    """(bytes in use, peak bytes) of the first device, or (None, None) where the backend
    does not report them (the CPU)."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("bytes_in_use"), stats.get("peak_bytes_in_use")


def buffers_spanning(hlo_text: str, tokens: int, min_keys: int) -> list[str]:
    """Array shapes [..., tokens, K >= min_keys] in a compiled program's text
    (`compiled.as_text()`): the signature of materialised attention logits [H, P, K]
    of a frame's P queries over K history keys."""
    import re

    found = set()
    for match in re.finditer(r"\b(?:f32|bf16|f16|f64)\[([\d,]+)\]", hlo_text):
        dims = [int(d) for d in match.group(1).split(",")]
        if len(dims) >= 2 and dims[-2] == tokens and dims[-1] >= min_keys:
            found.add(match.group(0))
    return sorted(found)


def widened_copies(hlo_text: str, narrow: str, elements: set[int]) -> list[str]:
    """The float32 `convert`s of a compiled program (`compiled.as_text()`) from a
    `narrow` array (HLO's dtype name: "bf16", "s8") of one of the element counts in
    `elements`: the signature of a whole compact cache widened to float32 (XLA:CPU does
    that to run an op it lacks for the narrow type)."""
    import math
    import re

    types = dict(re.findall(r"(%[\w.\-]+) = (\w+\[[\d,]*\])", hlo_text))  # instruction -> its type

    def count(kind: str) -> int:
        return math.prod(int(d) for d in kind[kind.index("[") + 1 : -1].split(",") if d)

    found = []
    for name, kind, operand in re.findall(r"(%[\w.\-]+) = (f32\[[\d,]*\])\S* convert\((%[\w.\-]+)\)", hlo_text):
        source = types.get(operand, "")
        if source.startswith(narrow + "[") and count(source) in elements:
            found.append(f"{name}: {source} -> {kind}")
    return found
