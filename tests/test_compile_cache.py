"""`rvggt` keeps its compiled programs on disk (`rvggt_jax.app.compile_cache`): in the
tool's cache folder by default, in the user's JAX_COMPILATION_CACHE_DIR when set, nowhere
with RVGGT_COMPILE_CACHE=off. Each case in a fresh process, as the CLI starts one."""

import json
import os
import subprocess
import sys

import pytest

PROBE = (
    "import json, jax; from rvggt_jax.app import compile_cache; folder = compile_cache.enable(); "
    "c = jax.config; "
    "print(json.dumps([folder, c.jax_compilation_cache_dir, c.jax_persistent_cache_min_compile_time_secs]))"
)


def _probe(tmp_path, **env):
    """(the folder enable() chose, JAX's cache folder, its minimum compile time), stderr."""
    base = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "RVGGT_COMPILE_CACHE")}
    base["RVGGT_CACHE_DIR"] = str(tmp_path / "cache")
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_the_tool_caches_its_programs_in_its_own_folder(tmp_path):
    (folder, configured, min_seconds), _ = _probe(tmp_path)
    assert folder == configured == str(tmp_path / "cache" / "jax")
    assert min_seconds == pytest.approx(0.2)


def test_a_users_jax_cache_folder_wins(tmp_path):
    mine = str(tmp_path / "mine")
    (folder, configured, _), _ = _probe(tmp_path, JAX_COMPILATION_CACHE_DIR=mine)
    assert folder == configured == mine


def test_off_keeps_nothing_on_disk(tmp_path):
    (folder, configured, _), _ = _probe(tmp_path, RVGGT_COMPILE_CACHE="off")
    assert folder is None and not configured
    assert not (tmp_path / "cache" / "jax").exists()


def test_a_folder_others_may_write_is_not_used(tmp_path):
    """A cached program is code the process runs: a cache folder writable by others is
    refused in one warning line, and nothing is cached."""
    (tmp_path / "cache" / "jax").mkdir(parents=True)
    (tmp_path / "cache" / "jax").chmod(0o777)
    (folder, configured, _), stderr = _probe(tmp_path)
    assert folder is None and not configured
    assert "compiled programs are not cached" in stderr and "the compile cache" in stderr
    assert "writable by others; refusing to load compiled programs from it" in stderr


def test_a_file_where_the_folder_should_be_is_one_warning(tmp_path):
    """A file (not a folder) at the cache's path: one warning line, nothing cached, instead of
    JAX's warning at every compile."""
    (tmp_path / "cache").mkdir(mode=0o700)
    (tmp_path / "cache" / "jax").write_text("not a folder")
    (folder, configured, _), stderr = _probe(tmp_path)
    assert folder is None and not configured
    assert "is not a folder; compiled programs are not cached" in stderr
