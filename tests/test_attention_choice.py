"""Attention "auto" by measurement, resolved once before any trace: the fastest CPU
backend on the stream's shapes (timings injected here: no wall-clock assertion), cached
per machine and shape class, recorded in run.json; never a compiler inside a trace."""

import json

import jax
import jax.numpy as jnp
import pytest

import rvggt_jax
from rvggt_jax import attention_choice
from rvggt_jax.attention_choice import AttentionShape, choose
from rvggt_jax.kernels import cpu_flash
from rvggt_jax.stream import attention_shape, resolve_options, stream_padded
from rvggt_jax.testing import random_frames

SHAPE = AttentionShape(heads=2, head_dim=16, tokens=10, history=3, dtype="float32")


@pytest.fixture
def private_cache(tmp_path, monkeypatch):
    """A fresh cache folder and no choice known to the process yet."""
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(attention_choice, "_known", {})
    return tmp_path / "cache"


def timings(**ms):
    return lambda backend, shape: ms[backend.replace("-", "_")]


@pytest.mark.parametrize(
    "ms, expected",
    [
        (dict(cpu_flash=5.0, blocked=9.0, xla=20.0), "cpu-flash"),
        (dict(cpu_flash=30.0, blocked=9.0, xla=20.0), "blocked"),  # a slow kernel is never given
        (dict(cpu_flash=30.0, blocked=9.0, xla=2.0), "xla"),  # tiny shapes: the reference can win
    ],
)
def test_auto_takes_the_fastest_measured_cpu_backend(ms, expected, private_cache, monkeypatch):
    monkeypatch.setattr(cpu_flash, "available", lambda march=None: None)  # a candidate, compiler or not
    choice = choose("auto", SHAPE, "cpu", timer=timings(**ms))
    assert choice.backend == expected and choice.how == "measured"
    assert choice.timings_ms == {"cpu-flash": ms["cpu_flash"], "blocked": ms["blocked"], "xla": ms["xla"]}
    assert choice.machine["threads"] >= 1 and choice.machine["cpu"]
    assert json.loads(json.dumps(choice.record()))["shape"]["tokens"] == 10


def test_auto_never_times_a_backend_that_cannot_run(private_cache, monkeypatch):
    """No kernel: cpu-flash is skipped with its reason (and a warning); "xla" is not timed
    where its logits would be too large to hold."""
    monkeypatch.setattr(cpu_flash, "available", lambda march=None: "attention 'cpu-flash' needs a C++ compiler")
    big = AttentionShape(heads=16, head_dim=64, tokens=1041, history=48, dtype="bfloat16")
    asked = []
    with pytest.warns(UserWarning, match="needs a C.. compiler"):
        choice = choose("auto", big, "cpu", timer=lambda b, s: asked.append(b) or 1.0)
    assert asked == ["blocked"] and choice.backend == "blocked"
    assert set(choice.skipped) == {"cpu-flash", "xla"} and "GiB" in choice.skipped["xla"]


def test_a_measured_choice_is_cached_for_the_machine(private_cache, monkeypatch):
    """Timed for real once (tiny shapes: milliseconds), then read back from the cache file
    by a new process (here: an empty in-process table) without timing anything."""
    first = choose("auto", SHAPE, "cpu")
    assert first.how == "measured" and set(first.timings_ms) <= set(attention_choice.CPU_CANDIDATES)
    assert (private_cache / attention_choice.CHOICE_FILE).is_file()
    monkeypatch.setattr(attention_choice, "_known", {})
    monkeypatch.setattr(attention_choice, "time_backend", lambda *a, **k: pytest.fail("timed again"))
    again = choose("auto", SHAPE, "cpu")
    assert again.how == "cached" and again.backend == first.backend
    # Another machine (here: another thread count) measures for itself.
    real = attention_choice.machine_fingerprint
    monkeypatch.setattr(attention_choice, "machine_fingerprint", lambda: {**real(), "threads": 999})
    monkeypatch.setattr(attention_choice, "_known", {})
    monkeypatch.setattr(attention_choice, "time_backend", lambda backend, shape, **kw: {"xla": 1.0}.get(backend, 5.0))
    other = choose("auto", SHAPE, "cpu")
    assert other.how == "measured" and other.backend == "xla"


def test_a_process_measuring_makes_the_others_wait_and_read_its_choice(private_cache, monkeypatch):
    """While one process holds the machine's measuring lock, another one's "auto" waits
    (it measures nothing), then reads back the choice the first wrote."""
    import fcntl
    import os
    import threading

    monkeypatch.setattr(attention_choice, "time_backend", lambda *a, **k: pytest.fail("measured while locked"))
    read, real_read = threading.Event(), attention_choice._read_cache
    monkeypatch.setattr(attention_choice, "_read_cache", lambda machine: (read.set(), real_read(machine))[1])
    attention_choice._write_cache({}, SHAPE, {})  # makes the private folder
    lock = os.open(private_cache / (attention_choice.CHOICE_FILE + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
    got = []
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)  # "another process" is measuring
        waiting = threading.Thread(target=lambda: got.append(choose("auto", SHAPE, "cpu")), daemon=True)
        waiting.start()
        assert read.wait(timeout=30)  # it found no choice and went for the lock...
        waiting.join(timeout=1.0)
        assert waiting.is_alive() and not got  # ...and waits there, measuring nothing
        machine = attention_choice.machine_fingerprint()
        attention_choice._write_cache(
            machine, SHAPE, {"backend": "blocked", "timings_ms": {"blocked": 1.0, "xla": 2.0}}
        )
    finally:
        os.close(lock)  # the other process is done (also when an assertion failed: no hung thread)
    waiting.join(timeout=30)
    assert got and got[0].backend == "blocked" and got[0].how == "cached"


def test_an_unwritable_cache_folder_measures_without_a_lock(tmp_path, monkeypatch):
    """No lock can be made (the cache folder cannot be created): "auto" still measures."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("RVGGT_CACHE_DIR", str(blocker / "cache"))  # under a file: never a folder
    monkeypatch.setattr(attention_choice, "_known", {})
    monkeypatch.setattr(attention_choice, "time_backend", lambda backend, shape, **kw: {"xla": 1.0}.get(backend, 5.0))
    choice = choose("auto", SHAPE, "cpu")
    assert choice.backend == "xla" and choice.how == "measured"


def test_a_damaged_cache_file_is_measured_over(private_cache, monkeypatch):
    monkeypatch.setattr(
        attention_choice, "time_backend", lambda backend, shape, **kw: {"blocked": 1.0}.get(backend, 5.0)
    )
    key = attention_choice._fingerprint_key(attention_choice.machine_fingerprint())
    for damaged in (
        "[1, 2]",
        json.dumps({key: []}),
        json.dumps({key: {SHAPE.key(): {"backend": "xla", "timings_ms": "x"}}}),
    ):
        private_cache.mkdir(mode=0o700, exist_ok=True)
        (private_cache / attention_choice.CHOICE_FILE).write_text(damaged)
        monkeypatch.setattr(attention_choice, "_known", {})
        choice = choose("auto", SHAPE, "cpu")
        assert choice.how == "measured" and choice.backend == "blocked", damaged
    assert (private_cache / attention_choice.CHOICE_FILE).stat().st_mode & 0o777 == 0o600


def test_a_cache_file_others_may_write_is_ignored(private_cache, monkeypatch):
    choose("auto", SHAPE, "cpu")
    path = private_cache / attention_choice.CHOICE_FILE
    path.chmod(0o666)
    monkeypatch.setattr(attention_choice, "_known", {})
    assert choose("auto", SHAPE, "cpu").how == "measured"


def test_accelerators_get_xla_until_measured_there_and_explicit_names_are_kept():
    assert choose("auto", SHAPE, "gpu").backend == "xla"
    assert choose("auto", SHAPE, "gpu").how == "platform"
    explicit = choose("blocked", SHAPE, "cpu")
    assert explicit.backend == "blocked" and explicit.how == "explicit"
    with pytest.raises(ValueError, match="NVIDIA GPU"):
        choose("cudnn", SHAPE, "cpu")


def test_the_shape_class_is_the_budget_or_every_slot_for_full(small_model):
    cfg, _ = small_model
    segment = rvggt_jax.StreamOptions()  # budget 48
    assert attention_shape(cfg, segment, (28, 28), 128).history == 48
    assert attention_shape(cfg, segment, (28, 28), 20).history == 20
    full = rvggt_jax.StreamOptions(retrieval=rvggt_jax.config.RetrievalConfig(policy="full"))
    assert attention_shape(cfg, full, (28, 28), 20).history == 20


def test_the_step_is_traced_with_a_resolved_backend_and_no_compiler(small_model, private_cache, monkeypatch):
    """`step` refuses "auto" (it would have to measure or build inside the trace); with
    resolved options the trace runs no compiler, even for the C++ kernel."""
    cfg, params = small_model
    state = rvggt_jax.init_state(cfg, (28, 28), 4)
    image = jnp.asarray(random_frames(1, 28, 28)[0])
    with pytest.raises(ValueError, match="resolved before tracing"):
        jax.eval_shape(lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg), params, state, image)
    # Nor can a stream entry point measure inside a trace of its own caller.
    with pytest.raises(ValueError, match="resolved before tracing"):
        jax.eval_shape(
            lambda p, s, x: stream_padded(
                p, x[None], 1, cfg=cfg, options=rvggt_jax.StreamOptions(attention="auto"), state=s
            ),
            params,
            state,
            image,
        )
    options = resolve_options(rvggt_jax.StreamOptions(attention="cpu-flash"), cfg, (28, 28), 4)
    assert options.attention == "cpu-flash"
    monkeypatch.setattr(cpu_flash, "_run", lambda *a: pytest.fail("a compiler ran inside the trace"))
    text = jax.jit(lambda p, s, x: rvggt_jax.step(p, s, x, cfg=cfg, options=options)).lower(params, state, image)
    assert cpu_flash.prepared().target in text.as_text()
