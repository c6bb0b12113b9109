"""The tool's compile cache: XLA programs kept on disk between runs.

Without it every `rvggt` process compiles its programs again (about 9 s of a 196x266 run
on 2 cores, most of its start-up: BENCHMARKS.md, "Speed against the official code, whole
processes"). The cache is JAX's persistent compilation cache in
`$RVGGT_CACHE_DIR/jax` (default `~/.cache/rvggt_jax/jax`, beside the kernel builds), keyed
by JAX on the program, the jaxlib version, the device and the compile options, so a
changed program or machine never reads a stale entry. A cached program is code the process
runs, so the folder is held to the kernel builds' rule (`cpu_flash.check_trusted`: this
user's, 0700 when made, writable by no one else); where it is not, one warning line and
nothing is cached. A `JAX_COMPILATION_CACHE_DIR` the user set wins; `RVGGT_COMPILE_CACHE=off`
keeps nothing on disk.
"""

import os
import warnings

from rvggt_jax.kernels.cpu_flash import BuildError, cache_root, check_trusted, private_folder

OFF_ENV = "RVGGT_COMPILE_CACHE"
MIN_COMPILE_SECONDS = 0.2  # programs that compile faster are not worth a file each
WHO = ("the compile cache", "compiled programs")  # the trust checks' words for this cache


def enable() -> str | None:
    """Points JAX's persistent compilation cache at the tool's folder (before anything is
    compiled); returns the folder in use, or None when off."""
    import jax

    if os.environ.get(OFF_ENV, "").lower() in ("0", "off", "false", "no"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # the user's (or a test session's) own
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    root = cache_root().absolute()
    try:
        private_folder(root / "jax", WHO)
        check_trusted(root / "jax", root, WHO)
    except BuildError as e:
        warnings.warn(f"{e}; compiled programs are not cached", stacklevel=2)
        return None
    folder = str(root / "jax")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return folder
