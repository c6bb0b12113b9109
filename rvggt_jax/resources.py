"""Memory readings for progress lines, run records and benchmarks."""

import resource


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
    """What one stream can hold at most: the first device's memory limit where the
    backend reports it (GPU, TPU), else the host's physical memory (the CPU backend)."""
    import os

    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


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
