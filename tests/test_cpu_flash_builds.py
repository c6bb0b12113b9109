"""The cpu-flash kernel as a library ships: built for every vector ISA this machine can
run (and NEON under qemu-user where installed), checked alone against a double-precision
reference over every head dim, frame size, cache dtype, valid count and thread count of
the suite (tests/cpu_flash_check.cc), under AddressSanitizer + UndefinedBehaviorSanitizer,
with g++ and clang++ where both are installed; its cache keyed by everything that makes
a build and loaded only from folders no one else can write."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rvggt_jax.kernels import cpu_flash

CHECK = Path(__file__).with_name("cpu_flash_check.cc")
FLAGS = ["-std=c++17", "-pthread", "-I", str(cpu_flash.HERE)]


HASWELL = {"avx2", "fma", "bmi2", "f16c", "movbe"}  # what -march=haswell code needs


def native_isa() -> str:
    flags = cpu_flash.cpu_features()
    if os.uname().machine == "aarch64":
        return "neon"
    return "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "generic"


def targets() -> list[tuple[str, str]]:
    """(name, -march) of each vector ISA this machine runs, each built once: the native
    build, the AVX2 build where native is wider (on an AVX2 CPU the native build is the
    AVX2 one), and x86-64's SSE2."""
    if os.uname().machine != "x86_64":
        return [("native", "-march=native")]
    avx2 = [("avx2", "-march=haswell")] if native_isa() == "avx512" and HASWELL <= cpu_flash.cpu_features() else []
    return [("native", "-march=native"), *avx2, ("sse2", "-march=x86-64")]


needs_gxx = pytest.mark.skipif(not shutil.which("g++"), reason="g++ is not installed")


QUICK = ("sse2", "sanitized", "clang")  # the builds that run `cpu_flash_check quick` (neon: `emulated`)
# ...and of those, the ones built with kernel code for the quick head dims alone (every
# head dim's 4-lane code is compiled by test_every_head_dims_4_lane_code_compiles).
QUICK_ONLY = ("sse2", "sanitized", "clang", "neon")


def _builds() -> dict[str, tuple[str, list[str]]]:
    """Every build of the check this machine can make: name -> (compiler, flags). The
    QUICK_ONLY builds have kernel code for the quick case list's head dims alone
    (-DRVGGT_QUICK_ONLY: 3 instantiations instead of up to 32, a quarter of the compile)."""
    builds = {}
    if shutil.which("g++"):
        for isa, march in targets():
            builds[isa] = ("g++", ["-O3", march])
        march = "-march=haswell" if HASWELL <= cpu_flash.cpu_features() else "-march=native"
        sanitize = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
        builds["sanitized"] = ("g++", ["-O1", "-g", march, "-DRVGGT_VALUE_ACC=3", *sanitize])
    if shutil.which("clang++"):
        builds["clang"] = ("clang++", ["-O3", "-march=native"])
    if shutil.which("aarch64-linux-gnu-g++") and shutil.which("qemu-aarch64"):
        builds["neon"] = ("aarch64-linux-gnu-g++", ["-O3", "-march=armv8-a", "-static"])
    quick_only = ["-DRVGGT_QUICK_ONLY"]
    return {name: (cc, [*flags, *quick_only] if name in QUICK_ONLY else flags) for name, (cc, flags) in builds.items()}


@pytest.fixture(scope="module")
def check_binaries(tmp_path_factory):
    """Every build of tests/cpu_flash_check.cc, compiled at once on every core (each
    compile is one thread): name -> (binary, the compiler's stderr or None if it built)."""
    import concurrent.futures

    folder = tmp_path_factory.mktemp("cpu-flash-check")

    def build(name, compiler, flags):
        binary = folder / f"check-{name}"
        built = subprocess.run(
            [compiler, *flags, *FLAGS, str(CHECK), "-o", str(binary)], capture_output=True, text=True
        )
        return name, binary, None if built.returncode == 0 else built.stderr[-2000:]

    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        done = pool.map(lambda item: build(item[0], *item[1]), _builds().items())
        return {name: (binary, error) for name, binary, error in done}


def run_check(check_binaries, name: str, mode: str = "", runner: list[str] = ()) -> str:
    binary, error = check_binaries[name]
    assert error is None, error
    done = subprocess.run([*runner, str(binary), *([mode] if mode else [])], capture_output=True, text=True)
    assert done.returncode == 0 and " 0 failed" in done.stdout, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout.strip().splitlines()[-1]


@pytest.mark.slow
@needs_gxx
@pytest.mark.parametrize("isa, march", targets())
def test_kernel_for_each_isa_this_machine_runs(isa, march, check_binaries):
    last = run_check(check_binaries, isa, mode="quick" if isa in QUICK else "")
    lanes = {"avx512": 16, "avx2": 8, "neon": 4, "generic": 4}
    expected = native_isa() if isa == "native" else {"avx2": "avx2", "sse2": "generic"}[isa]
    assert last.startswith(f"isa {expected} lanes {lanes[expected]}"), last


@needs_gxx
@pytest.mark.skipif(os.uname().machine != "x86_64", reason="x86-64's 4-lane build stands for NEON's here")
def test_every_head_dims_4_lane_code_compiles():
    """The 4 lanes of x86-64 and NEON, every head dim (up to 32 vector counts): the
    builds that run have code for the quick head dims alone, and -fsyntax-only instantiates
    every head dim's templates (each one's errors are reported) in a twentieth of the
    time a full -O3 build takes."""
    done = subprocess.run(["g++", "-march=x86-64", "-fsyntax-only", *FLAGS, str(CHECK)], capture_output=True, text=True)
    assert done.returncode == 0 and not done.stderr, done.stderr[-3000:]


@pytest.mark.slow
@needs_gxx
def test_kernel_under_address_and_undefined_behaviour_sanitizers(check_binaries):
    """Built with three value accumulators, so on AVX2 (6-row units) the quick head dims'
    value blocks differ from the defaults (6 x 2 from Dh 16 up): 3 rows x 1 vector at Dh 8
    and 64 (at 64 the column loop runs 8 times), 1 x 3 at Dh 24."""
    run_check(check_binaries, "sanitized", mode="quick")


@pytest.mark.slow
@pytest.mark.skipif(not shutil.which("clang++"), reason="clang++ is not installed")
def test_kernel_with_clang(check_binaries):
    run_check(check_binaries, "clang", mode="quick")


@pytest.mark.slow
@pytest.mark.skipif(
    not (shutil.which("aarch64-linux-gnu-g++") and shutil.which("qemu-aarch64")),
    reason="needs Debian's g++-aarch64-linux-gnu and qemu-user",
)
def test_neon_kernel_under_qemu(check_binaries):
    """Correctness only: emulated time says nothing about a real ARM core. The quick
    cases on several threads (the split over threads is checked by the native builds)."""
    last = run_check(check_binaries, "neon", mode="emulated", runner=["qemu-aarch64"])
    assert last.startswith("isa neon lanes 4"), last


@pytest.fixture(scope="module")
def built_cache():
    """The suite's kernel cache (conftest's RVGGT_CACHE_DIR) with its g++ build of the XLA
    library (the default build: made once for every test that runs cpu-flash)."""
    if not shutil.which("g++"):
        pytest.skip("g++ is not installed")
    root = cpu_flash.cache_root().absolute()
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv(cpu_flash.MARCH_ENV, raising=False)
        build = cpu_flash.build(compiler="g++")
    return root, build.path.relative_to(root)


def cache_copy(built_cache, tmp_path, monkeypatch) -> Path:
    """A private cache folder holding a copy of the built library, in use; its path."""
    root, library = built_cache
    copy = tmp_path / "cache"
    copy.mkdir(mode=0o700)
    for folder in reversed(library.parents[:-1]):  # kernels, then kernels/<key>
        (copy / folder).mkdir(mode=0o700)
    shutil.copy2(root / library, copy / library)
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(copy))
    monkeypatch.delenv(cpu_flash.MARCH_ENV, raising=False)
    monkeypatch.setattr(cpu_flash, "_prepared", {})
    return copy / library


@pytest.mark.slow
@pytest.mark.parametrize("compiler", ["g++", "clang++"])
def test_the_xla_library_builds_with_each_compiler(compiler, built_cache, tmp_path, monkeypatch):
    if not shutil.which(compiler):
        pytest.skip(f"{compiler} is not installed")
    if compiler == "g++":
        root, library = built_cache
        path = root / library
    else:
        monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path))
        path, root = cpu_flash.build(compiler=compiler).path, tmp_path
    assert path.is_file() and path.stat().st_mode & 0o777 == 0o700
    assert (root / "kernels").stat().st_mode & 0o777 == 0o700


def test_the_cache_key_covers_what_makes_a_build(tmp_path, monkeypatch):
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path))
    base = cpu_flash.plan("native")
    assert cpu_flash.plan("haswell").path != base.path
    monkeypatch.setattr(cpu_flash, "FLAGS", (*cpu_flash.FLAGS, "-DRVGGT_LANES=8"))
    assert cpu_flash.plan("native").path != base.path
    monkeypatch.undo()
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path))
    real = cpu_flash._compiler_version
    monkeypatch.setattr(cpu_flash, "_compiler_version", lambda c: real(c) + "patched")
    assert cpu_flash.plan("native").path != base.path
    monkeypatch.setattr(cpu_flash, "_compiler_version", real)
    monkeypatch.setattr(cpu_flash.jaxlib, "__version__", "0.0.0")
    assert cpu_flash.plan("native").path != base.path


@pytest.mark.parametrize("problem", ["writable-folder", "writable-library", "symlinked-library", "foreign-owner"])
def test_a_library_others_could_have_written_is_never_loaded(problem, built_cache, tmp_path, monkeypatch):
    library = cache_copy(built_cache, tmp_path, monkeypatch)
    cpu_flash.check_trusted(library, tmp_path / "cache")  # the copy as it is would load
    if problem == "writable-folder":
        (tmp_path / "cache" / "kernels").chmod(0o777)
        expected = "writable by others"
    elif problem == "writable-library":
        library.chmod(0o766)
        expected = "writable by others"
    elif problem == "symlinked-library":
        real = library.with_name("elsewhere.so")
        library.rename(real)
        library.symlink_to(real)
        expected = "symbolic link"
    else:
        if os.getuid() != 0:
            pytest.skip("changing a file's owner needs root")
        os.chown(library, 65534, 65534)
        expected = "another user"
    with pytest.raises(cpu_flash.BuildError, match=expected) as refused:
        cpu_flash.prepare()
    assert "\n" not in str(refused.value)


def test_a_target_this_cpu_cannot_run_is_refused_before_building(tmp_path, monkeypatch):
    """A build for an ISA the CPU lacks would die of an illegal instruction at its first
    call: refused in one line instead (here the CPU is made to lack everything)."""
    if os.uname().machine != "x86_64":
        pytest.skip("the feature check is for x86 targets")
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(cpu_flash, "cpu_features", lambda: set())
    with pytest.raises(cpu_flash.BuildError, match=r"-march=haswell needs .*avx2.*which this CPU lacks"):
        cpu_flash.build("haswell")
    assert not list(tmp_path.rglob("*.so"))


def test_a_library_outside_the_cache_folder_is_refused(built_cache, tmp_path):
    root, library = built_cache
    with pytest.raises(cpu_flash.BuildError, match="outside the cache folder"):
        cpu_flash.check_trusted(root / library, tmp_path)


# A compiler double for the race: `--version` answers, a build logs itself, takes a
# second (so the racers overlap) and writes the suite's real build to its -o.
FAKE_CXX = """#!/bin/sh
[ "$1" = --version ] && { echo "fake-c++ 1.0"; exit 0; }
echo compiling >> "$FAKE_CXX_LOG"
sleep 1
while [ $# -gt 0 ]; do [ "$1" = -o ] && out="$2"; shift; done
cp "$FAKE_CXX_BUILT" "$out"
"""


@pytest.mark.slow
def test_processes_building_at_once_leave_one_library_and_no_partial_file(built_cache, tmp_path):
    """Several processes' first use at once: one compiles (to a temporary name, renamed
    into place) while the others wait at the build folder's lock and then load that
    build, so the cache ends with exactly one complete library, compiled once."""
    root, library = built_cache
    fake = tmp_path / "fake-c++"
    fake.write_text(FAKE_CXX)
    fake.chmod(0o700)
    cache, log = tmp_path / "cache", tmp_path / "compiles.log"
    env = dict(os.environ, RVGGT_CACHE_DIR=str(cache), CXX=str(fake), FAKE_CXX_LOG=str(log))
    env["FAKE_CXX_BUILT"] = str(root / library)
    env.pop(cpu_flash.MARCH_ENV, None)
    code = "from rvggt_jax.kernels import cpu_flash; print(cpu_flash.prepare().isa)"
    runs = [
        subprocess.Popen(
            [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(3)  # three racing first uses
    ]
    outputs = [r.communicate(timeout=600) for r in runs]
    assert all(r.returncode == 0 for r in runs), [err[-500:] for _, err in outputs]
    assert log.read_text().splitlines() == ["compiling"]
    assert len({out.split()[-1] for out, _ in outputs}) == 1  # each loaded the library and read its ISA
    files = [f for f in cache.rglob("*") if f.is_file()]
    assert [f.name for f in files] == ["cpu_flash.so"], files


@pytest.mark.slow
def test_build_kernels_readies_the_library_and_measures_auto(built_cache, tmp_path, monkeypatch):
    """On a cache that holds the library (built by `built_cache`, copied: how a cold
    cache compiles it is the tests above) and no measurement yet."""
    cache = cache_copy(built_cache, tmp_path, monkeypatch).parents[2]
    env = dict(os.environ, RVGGT_CACHE_DIR=str(cache))
    command = [sys.executable, "-m", "rvggt_jax.cli", "build-kernels", "--measure", "small", "--top-k", "3"]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.strip().splitlines()
    assert first.startswith("cpu-flash -march=native: ") and first.endswith("cpu_flash.so")
    assert Path(first.rsplit(" at ", 1)[1]).is_file()
    assert second.startswith("auto at 28x28, 4 history frames: ") and "(measured: " in second
    again = subprocess.run(command, env=env, capture_output=True, text=True)
    assert "(cached: " in again.stdout
    bad = subprocess.run([*command[:-2], "--top-k", "0"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --top-k") and "Traceback" not in bad.stderr
