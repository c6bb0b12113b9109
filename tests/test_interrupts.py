"""Signals sent to a real `rvggt reconstruct` process mid-stream and during the export
(and, in this process, as the first chunk compiles), and SIGKILL mid-stream: the saved state and the exports cover the
same frames, run.json says where it stopped, exit 130, no partial or hidden file, and a
resume plus the rest of the video equals one uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from rvggt_jax.cli import main
from rvggt_jax.files import TEMPORARY_SUFFIX
from rvggt_jax.testing import write_images

pytestmark = pytest.mark.slow

FRAMES = 60


@pytest.fixture(scope="module")
def long_images(tmp_path_factory):
    return write_images(tmp_path_factory.mktemp("long"), FRAMES)


# `rvggt reconstruct ARGS` with the signals it handles at their defaults, whatever this
# process inherited (a runner started under nohup ignores SIGHUP, and the tool keeps an
# ignored signal ignored), but those named before "--" ignored. Set in the child, not by
# Popen's preexec_fn (a fork of this multithreaded process).
LAUNCH = """
import runpy, signal, sys
split = sys.argv.index("--")
for name in ("SIGINT", "SIGTERM", "SIGHUP"):
    default = signal.default_int_handler if name == "SIGINT" else signal.SIG_DFL
    signal.signal(getattr(signal, name), signal.SIG_IGN if name in sys.argv[1:split] else default)
sys.argv = ["rvggt", "reconstruct", *sys.argv[split + 1 :]]
runpy.run_module("rvggt_jax.cli", run_name="__main__")
"""


def _start(args, ignored=(), **env_vars):
    env = dict(os.environ, PYTHONUNBUFFERED="1", **env_vars)
    cmd = [sys.executable, "-c", LAUNCH, *(signal.Signals(s).name for s in ignored), "--", *map(str, args)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def _run_until(proc, marker: str, then, timeout: float = 240.0, *more) -> tuple[int, str]:
    """Reads the process's output; the first line containing `marker` triggers `then(proc)`,
    and after it each (marker, then) of `more` in turn: every action waits for the line
    that says the process is where the test needs it, never for a time."""
    lines, steps = [], [(marker, then), *more]
    fired = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if steps and steps[0][0] in line:
                _, action = steps.pop(0)
                action(proc)
                if not steps:
                    fired.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        code = proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=10)
    assert fired.is_set(), "".join(lines)[-3000:]
    return code, "".join(lines)


def _leftovers(out: Path) -> list[str]:
    return [p.name for p in out.rglob("*") if p.name.startswith(".") or p.name.endswith(TEMPORARY_SUFFIX)]


def _frames(out: Path) -> list[int]:
    return [f["frame"] for f in json.loads((out / "cameras.json").read_text())["frames"]]


def _common(images, weights, out):
    return [images, *weights, "--out", out]  # the canonical run (conftest): 2 frames a chunk


@pytest.fixture(scope="module")
def whole_run(long_images, weights, tmp_path_factory):
    """One uninterrupted run of the whole video (in this process: only the runs that
    receive a signal need a process of their own)."""
    whole = tmp_path_factory.mktemp("whole") / "out"
    assert main(["reconstruct", *map(str, _common(long_images, weights, whole))]) == 0
    return whole


def test_a_signal_mid_stream_saves_what_it_exports_and_resumes_exactly(long_images, weights, whole_run, tmp_path):
    """Ctrl-C sent to a running process: the chunk in flight finishes, everything finished
    is exported, exit 128 + the signal, and a resume gives the rest exactly. Every other
    ending signal takes the same handler; each is checked in process
    (test_file_contract's `test_every_ending_signal_ends_the_run_the_same_clean_way`)."""
    signum = signal.SIGINT
    out, state = tmp_path / "a", tmp_path / "s.npz"
    proc = _start([*_common(long_images, weights, out), "--save-state", state])
    code, log = _run_until(proc, "frames/s", lambda p: p.send_signal(signum))
    assert code == 128 + signum and "Traceback" not in log, log[-3000:]
    record = json.loads((out / "run.json").read_text())
    frames = _frames(out)
    assert record["status"] == "interrupted" and record["signal"] == signal.Signals(signum).name
    assert record["interrupted"] and record["interrupted_after_frame"] == frames[-1]
    assert 0 < len(frames) < FRAMES and frames == list(range(len(frames)))
    assert len(list((out / "depth").glob("*.png"))) == len(frames)
    meta = json.loads(str(np.load(state)["__meta__"]))
    assert meta["frames"] == len(frames)  # the state holds exactly the exported frames
    assert not _leftovers(out)
    # The rest of the video from the state equals one uninterrupted run.
    rest = tmp_path / "b"
    assert main(["reconstruct", *map(str, _common(long_images, weights, rest)), "--resume", str(state)]) == 0
    assert _frames(rest) == list(range(len(frames), FRAMES))
    pose = lambda o: [c["pose_enc"] for c in json.loads((o / "cameras.json").read_text())["frames"]]  # noqa: E731
    np.testing.assert_array_equal(pose(out) + pose(rest), pose(whole_run))


def test_sigint_before_the_first_chunk_stops_cleanly(long_images, weights, tmp_path):
    """Ctrl-C as the stream starts (the memory line is printed right before the first
    chunk is read and compiled): no frame runs, run.json says so, exit 130, no crash."""
    out = tmp_path / "a"
    proc = _start(_common(long_images, weights, out))
    code, log = _run_until(proc, "stream memory", lambda p: p.send_signal(signal.SIGINT))
    assert code == 130 and "Traceback" not in log, log[-3000:]
    record = json.loads((out / "run.json").read_text())
    assert record["interrupted"] and not _leftovers(out)
    if record["frames"]:  # the signal raced the first chunk's dispatch: that chunk, and only it, ran
        assert _frames(out) == [0, 1] and record["interrupted_after_frame"] == 1
    else:
        assert not (out / "cameras.json").exists()


@pytest.mark.usefixtures("signals_at_their_defaults")
def test_sigint_during_the_first_compile_finishes_the_first_chunk(long_images, weights, tmp_path, monkeypatch):
    """A signal sent as the first chunk's call starts (the call compiles it, seconds in
    XLA's C++, where Python handles a signal only once it returns): that chunk is
    finished and exported, and the stream stops there. Sent from a thread at that call,
    not after a guessed sleep: wherever it lands in the call, the outcome is the same."""
    from rvggt_jax import driver

    real, calls = driver.stream_padded, []

    def first_call_interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            threading.Thread(target=os.kill, args=(os.getpid(), signal.SIGINT)).start()
        return real(*args, **kwargs)

    monkeypatch.setattr(driver, "stream_padded", first_call_interrupted)
    out = tmp_path / "a"
    code = main(["reconstruct", *map(str, _common(long_images, weights, out)), "--chunk", "20"])
    assert code == 130
    assert _frames(out) == list(range(20)) and len(calls) == 1  # the first chunk, whole, and no other
    assert json.loads((out / "run.json").read_text())["interrupted_after_frame"] == 19
    assert not _leftovers(out)


def test_sigint_during_the_export_lets_it_finish(long_images, weights, tmp_path):
    out = tmp_path / "a"
    proc = _start([*_common(long_images, weights, out), "--max-frames", "6"])
    code, log = _run_until(proc, "exporting", lambda p: p.send_signal(signal.SIGINT))
    assert code == 0, log[-3000:]
    assert "finishing the export" in log and _frames(out) == list(range(6))
    assert not json.loads((out / "run.json").read_text())["interrupted"]
    assert not _leftovers(out)


@pytest.mark.usefixtures("signals_at_their_defaults")
def test_two_sigints_abort_at_once_leaving_no_partial_file(long_images, weights, tmp_path, monkeypatch, capsys):
    """The first SIGINT as the second chunk is dispatched, the second while that chunk's
    frames go to the sinks: the stream aborts there and exports its whole chunks only
    (the first), no state is saved, and run.json lists exactly what the folder holds.
    Both are sent at those points in this process: timed from outside, the second could
    land after the run had finished (the first alone stops it within a chunk)."""
    from rvggt_jax import driver
    from rvggt_jax.app import sinks

    real_call, real_add, calls = driver.stream_padded, sinks.DepthSink.add, []

    def call(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return real_call(*args, **kwargs)

    def add(self, frame):
        if frame.number == 2:  # the first frame of the chunk in flight when the first signal came
            os.kill(os.getpid(), signal.SIGINT)
        real_add(self, frame)

    monkeypatch.setattr(driver, "stream_padded", call)
    monkeypatch.setattr(sinks.DepthSink, "add", add)
    out = tmp_path / "a"
    code = main(["reconstruct", *map(str, _common(long_images, weights, out)), "--save-state", str(tmp_path / "s.npz")])
    printed = capsys.readouterr()
    assert code == 130 and "Traceback" not in printed.err, printed.err[-3000:]
    assert "aborted: exporting the frames finished so far" in printed.out
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "interrupted" and record["signal"] == "SIGINT", record
    assert _frames(out) == [0, 1] and record["interrupted_after_frame"] == 1 and len(calls) == 2
    assert record["state_saved_to"] is None and not (tmp_path / "s.npz").exists()
    held = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert set(record["written"]) == held and not _leftovers(out), (record, held)


def test_a_signal_the_caller_ignores_stays_ignored(long_images, weights, tmp_path):
    """`nohup` (SIGHUP ignored) and a script's background job (SIGINT ignored): the run goes on."""
    out = tmp_path / "a"
    proc = _start([*_common(long_images, weights, out), "--max-frames", "20"], ignored=(signal.SIGHUP, signal.SIGINT))
    running = []

    def signals(p):
        running.append(p.poll() is None)  # the signals reach a run that is still streaming
        p.send_signal(signal.SIGHUP)
        p.send_signal(signal.SIGINT)

    code, log = _run_until(proc, "frames/s", signals)
    assert running == [True] and code == 0, log[-3000:]
    assert "SIGHUP" not in log and "SIGINT" not in log  # not even "finishing the chunk in flight"
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "done" and not record["interrupted"] and _frames(out) == list(range(20))


def test_sigkill_leaves_no_hidden_file_and_a_rerun_goes_through(long_images, weights, tmp_path):
    out = tmp_path / "a"
    proc = _start(_common(long_images, weights, out))
    code, log = _run_until(proc, "frames/s", lambda p: p.send_signal(signal.SIGKILL))
    assert code == -signal.SIGKILL
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "running" and _leftovers(out) == [record["journal"]]  # no spool, no temporary
    # The journal the running run.json names lists every file the killed run left (and at
    # most one more: a file recorded just before its rename, which the kill cut short).
    journal = {json.loads(line) for line in (out / record["journal"]).read_text().splitlines()}
    held = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {"run.json", record["journal"]}
    assert held and held <= journal and len(journal - held) <= 1, (held, journal)
    (out / "depth" / "000000_gt.png").write_bytes(b"mine")  # a file of the user's: never the run's to remove
    assert main(["reconstruct", *map(str, _common(long_images, weights, out)), "--overwrite", "--max-frames", "4"]) == 0
    assert _frames(out) == [0, 1, 2, 3] and not _leftovers(out)
    assert (out / "depth" / "000000_gt.png").read_bytes() == b"mine"
    assert "depth/000000_gt.png" not in json.loads((out / "run.json").read_text())["written"]


@pytest.mark.usefixtures("signals_at_their_defaults")
def test_a_second_signal_mid_stream_exports_the_whole_chunks_and_says_so(long_images, weights, tmp_path, monkeypatch):
    """Two signals delivered while frame 5's outputs are written (in this process, so they
    land there: a process of its own gets them wherever Python next runs): the stream
    stops at once, chunks 0-1 and 2-3 are exported (frame 4-5's chunk is cut, its points
    too: the cloud is a 4-frame run's, byte for byte), and run.json says interrupted with
    those 4 frames, no state saved, exit 130."""
    from rvggt_jax.app import sinks

    real = sinks.DepthSink.add

    def add(self, frame):
        real(self, frame)
        if frame.number == 5:
            signal.raise_signal(signal.SIGINT)  # finish the chunk in flight ...
            signal.raise_signal(signal.SIGINT)  # ... no: at once

    monkeypatch.setattr(sinks.DepthSink, "add", add)
    out, state = tmp_path / "a", tmp_path / "s.npz"
    code = main(["reconstruct", *map(str, _common(long_images, weights, out)), "--save-state", str(state)])
    assert code == 130
    monkeypatch.undo()
    four = tmp_path / "four"  # frames 0-3 alone: the cloud must be theirs, frame 4's points left out
    assert main(["reconstruct", *map(str, _common(long_images, weights, four)), "--max-frames", "4"]) == 0
    assert (out / "points.ply").read_bytes() == (four / "points.ply").read_bytes()
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "interrupted" and record["signal"] == "SIGINT", record
    assert record["frames"] == 4 and _frames(out) == [0, 1, 2, 3] and record["interrupted_after_frame"] == 3
    assert record["state_saved_to"] is None and not state.exists()
    held = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert set(record["written"]) == held and not _leftovers(out)
