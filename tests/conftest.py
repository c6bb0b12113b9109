"""Shared fixtures. Reference files are read from ../shared/fixtures/reference; where
that folder is missing the tests that need it skip, except under CI=true, where they
fail (CI always has it)."""

import gc
import os
from pathlib import Path

# The suite's fast-compiling XLA flags, set before JAX starts (tests/suite_flags.py), and
# its hook that runs `xla_defaults` tests in a child pytest at XLA's defaults.
from suite_flags import apply_test_flags, host_devices_env, pytest_pyfunc_call  # noqa: F401

apply_test_flags()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_platforms", "cpu")
# Compiled programs are cached on disk (in this checkout, so a fresh clone starts cold),
# so the subprocesses that tests start (the CLI, the eval scripts, the demo) reuse what
# an earlier process compiled.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# The cpu-flash builds and attention "auto"'s measurements go to this checkout too, not
# to the user's ~/.cache (subprocesses inherit it).
os.environ.setdefault("RVGGT_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "rvggt"))
os.environ.setdefault(
    "RVGGT_CHECK_SHAPES", "1"
)  # the stream's shape-typed fields checked at trace time (rvggt_jax.shapes)


def _mapping_counts() -> tuple[int, int] | None:
    """(this process's memory mappings, the kernel's vm.max_map_count) on Linux, else None."""
    try:
        with open("/proc/self/maps", "rb") as maps:
            held = sum(1 for _ in maps)
        return held, int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drops every compiled program at the end of a test module once the process holds a
    third of the kernel's vm.max_map_count in memory mappings. Each loaded XLA:CPU
    executable holds hundreds of them; kept for the whole suite they passed 65530 at about
    the 150th test (some 20 modules: a few thousand a module) and the next compile or cache
    write aborted the run (`Fatal Python error: Aborted`). Below the mark the programs
    stay, so the next module calls what it shares with this one without tracing and loading
    it again (where the counts are unknown, every module's end drops them)."""
    yield
    counts = _mapping_counts()
    if counts is None or counts[0] > counts[1] // 3:
        jax.clear_caches()
        gc.collect()


# Seconds each module took in a cold run on 2 cores at the suite's fast-compiling flags
# (tests/*.py; a module not listed counts one second a test; BENCHMARKS.md, "The test
# suite's time"). Only the workers' schedule reads them: the longest modules start first,
# so the workers finish together (xdist's own order is by test count, which started the
# one-test full-architecture and two-test multi-process modules last, one worker idle
# while the other ran them for a minute).
MODULE_SECONDS = {
    "test_gradients.py": 149,
    "test_training.py": 111,
    "test_cpu_flash_builds.py": 71,
    "test_attention.py": 64,
    "test_maps.py": 58,
    "test_synthetic_model.py": 53,
    "test_full_architecture.py": 52,
    "test_processes.py": 45,
    "test_retrieval.py": 40,
    "test_interrupts.py": 40,
    "test_regressions.py": 33,
    "test_viewer.py": 29,
    "test_live.py": 29,
    "test_metrics.py": 28,
    "test_output_contract.py": 26,
    "test_cache_dtype.py": 22,
    "test_file_contract.py": 21,
    "test_parity_stream.py": 20,
    "test_batch.py": 19,
    "test_accelerator_export.py": 15,
    "test_eval_harness.py": 14,
    "test_hostile_inputs.py": 12,
    "test_multi_device.py": 11,
    "test_cli.py": 11,
    "test_scene_tracks.py": 11,
    "test_invariants.py": 9,
}


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` (the default here) handing out the longest module first."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class LongestFirst(LoadFileScheduling):
        def _assign_work_unit(self, node):
            def seconds(scope):
                return MODULE_SECONDS.get(Path(scope).name, len(self.workqueue[scope]))

            self.workqueue.move_to_end(max(self.workqueue, key=seconds), last=False)
            super()._assign_work_unit(node)

    return LongestFirst(config, log)


REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(os.environ.get("RVGGT_REFERENCE", REPO.parent / "shared" / "fixtures" / "reference"))


@pytest.fixture
def signals_at_their_defaults():
    """Every signal the tool ends a run on at its default disposition for the test, then
    given back. A test runner started as a background job of a non-interactive shell
    (`pytest &`, some CI wrappers) inherits SIGINT and SIGQUIT ignored, and the tool rightly
    keeps an ignored signal ignored (`nohup`): the in-process signal tests are about a
    caller that takes them, as the subprocess ones set up in the child (test_interrupts'
    LAUNCH)."""
    import signal

    from rvggt_jax.app.interrupts import StopOnInterrupt
    from rvggt_jax.training.run import STOP_SIGNALS

    taken = sorted(set(StopOnInterrupt.SIGNALS) | set(STOP_SIGNALS))
    inherited = {s: signal.getsignal(s) for s in taken}
    for s in taken:
        signal.signal(s, signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL)
    yield
    for s, handler in inherited.items():
        signal.signal(s, handler)


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not (REFERENCE / "tiny_config.json").is_file():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"reference fixtures missing at {REFERENCE} (required under CI=true)")
        pytest.skip(f"reference fixtures not found at {REFERENCE}")
    return REFERENCE


@pytest.fixture(scope="session")
def tiny_cfg(reference_dir):
    from rvggt_jax.config import ModelConfig

    return ModelConfig.from_json(reference_dir / "tiny_config.json")


@pytest.fixture(scope="session")
def tiny_params(reference_dir, tiny_cfg):
    import rvggt_jax

    cfg, params = rvggt_jax.load(reference_dir / "tiny_checkpoint.safetensors", tiny_cfg)
    return params


@pytest.fixture(scope="session")
def small_model():
    """A random tiny model that needs no fixture: (cfg, params)."""
    from rvggt_jax.testing import small_model

    return small_model()


@pytest.fixture(scope="session")
def images(tmp_path_factory):
    """A folder of 8 overlapping 70x56 PNG crops of one random texture."""
    from rvggt_jax.testing import write_images

    return write_images(tmp_path_factory.mktemp("imgs"), 8)


# The tool's canonical small run in the tests: a budget of 3 (anchor 1 + top-k 2) in 6
# slots, 2 frames a chunk (so a few frames make several chunks: resumes, signals between
# chunks). Runs that use it share one compiled program (in-process and, through the
# persistent cache, in the CLI processes tests start) and attention "auto"'s measured
# shape class; a test that needs other values names them after these (the last wins).
CANONICAL_RUN = ["--top-k", "2", "--capacity", "6", "--chunk", "2"]


def without_flag(flags: list[str], name: str) -> list[str]:
    """`flags` less the flag `name` and its value (a test that needs that value left to the tool)."""
    at = flags.index(name)
    return flags[:at] + flags[at + 2 :]


@pytest.fixture(scope="session")
def weights(reference_dir):
    """`rvggt reconstruct` flags of the fixtures' tiny model at 70-pixel-wide frames,
    then the canonical run's stream flags."""
    return [
        "--weights",
        str(reference_dir / "tiny_checkpoint.safetensors"),
        "--config",
        str(reference_dir / "tiny_config.json"),
        "--size",
        "70",
        *CANONICAL_RUN,
    ]


@pytest.fixture
def world(tmp_path, reference_dir):
    """A private copy of everything a run reads (the shared fixtures are never a target):
    tmp_path/inputs with the tiny weights (.safetensors, .pth), their config and 4 frames
    in imgs/ (the output-contract tests' world)."""
    import shutil

    from rvggt_jax.testing import write_images

    inputs = tmp_path / "inputs"
    inputs.mkdir()
    for name in ("tiny_checkpoint.safetensors", "tiny_config.json", "tiny_checkpoint.pth"):
        shutil.copy(reference_dir / name, inputs / name)
    write_images(inputs / "imgs", 4)
    return tmp_path


@pytest.fixture(autouse=True)
def _no_inputs_read():
    """Each test starts with no files read as inputs (`rvggt_jax.reading` remembers them for
    a process; a later test's new file may take an inode an earlier test's input had)."""
    from rvggt_jax import reading

    reading.forget_inputs()
    yield
