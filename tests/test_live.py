"""A live network source: `rvggt reconstruct http://127.0.0.1:PORT/stream.mjpg` against an
MJPEG server the test starts and stops on 127.0.0.1. The newest frame is taken, the rest
dropped and counted; the run ends at --max-frames and exports as for a file."""

import json

import numpy as np
import pytest
from conftest import without_flag

from rvggt_jax.cli import main
from rvggt_jax.files import TEMPORARY_SUFFIX
from rvggt_jax.testing import MJPEGServer, texture_jpegs


@pytest.fixture
def live_flags(weights):
    """The canonical run's flags less its chunk length: a live source's own default (1)."""
    return without_flag(weights, "--chunk")


@pytest.fixture
def mjpeg_server():
    with MJPEGServer(texture_jpegs(30, (140, 80)), fps=30) as camera:  # a 30 frames/s camera
        yield camera


def test_frames_that_arrive_while_the_stream_is_busy_are_dropped_and_counted(monkeypatch):
    """A camera that sends 5 frames before the stream asks for one: the stream gets the
    newest, the 4 others are dropped and counted. The camera is a fake capture that ends
    after them, and the test waits for the reader to finish them: no clock in it."""
    import numpy as np

    from rvggt_jax.app import frames

    class FiveFrames:
        def __init__(self, spec):
            self.sent = 0

        def isOpened(self):  # noqa: N802 - OpenCV's API
            return True

        def read(self):
            if self.sent == 5:
                return False, None  # the source ends
            self.sent += 1
            return True, np.full((28, 28, 3), 40 * self.sent, np.uint8)

        def release(self):
            pass

    monkeypatch.setattr(frames.cv2, "VideoCapture", FiveFrames)
    source = frames.LiveSource("rtsp://camera.test/stream", target_width=28)
    source._thread.join(timeout=60)  # the reader has read all five and seen the end
    assert not source._thread.is_alive()
    got = list(source)
    assert len(got) == 1 and source.live_counts() == (5, 4)
    assert np.allclose(got[0].image, 200 / 255, atol=1 / 255)  # the newest frame (the fifth)


@pytest.mark.slow
def test_live_mjpeg_stream_reconstructs_the_newest_frames(mjpeg_server, live_flags, tmp_path, capsys):
    out = tmp_path / "live"
    code = main(["reconstruct", mjpeg_server.url, *live_flags, "--out", str(out), "--max-frames", "6"])
    err = capsys.readouterr().err
    assert code == 0, err
    record = json.loads((out / "run.json").read_text())
    assert record["frames"] == 6 and len(json.loads((out / "cameras.json").read_text())["frames"]) == 6
    assert record["settings"]["chunk"] == 1  # a live source's default: latency, not throughput
    live = record["live"]
    assert live["received"] - live["dropped"] == record["frames"]  # every frame taken was exported
    assert live["median_latency_s"] is not None and live["median_latency_s"] > 0
    assert "latency" in err and "dropped" in err  # the progress line reports both
    assert mjpeg_server.connections == 1  # the stream is opened once


@pytest.mark.slow
def test_a_live_camera_is_tracked_against_a_saved_map(mjpeg_server, live_flags, weights, tmp_path):
    """`rvggt localize MAP http://...`: a live source localised against a map saved from the
    same camera; every frame it took is exported, the map file is left as it was."""
    assert main(["reconstruct", mjpeg_server.url, *live_flags, "--out", str(tmp_path / "map"), "--max-frames", "3",
                 "--save-state", str(tmp_path / "map.npz")]) == 0  # fmt: skip
    before = (tmp_path / "map.npz").read_bytes()
    model = weights[: weights.index("--size") + 2]
    out = tmp_path / "tracked"
    code = main(
        ["localize", str(tmp_path / "map.npz"), mjpeg_server.url, *model, "--out", str(out), "--max-frames", "4"]
    )
    assert code == 0
    record = json.loads((out / "run.json").read_text())
    assert record["frames"] == 4 and record["live"]["received"] - record["live"]["dropped"] == 4
    assert record["map"]["localized_against"] == str(tmp_path / "map.npz") and record["map"]["map_frames"] == 3
    assert all(0 <= f < 3 for r in json.loads((out / "retrieval.json").read_text())["frames"] for f in r["selected"])
    assert (tmp_path / "map.npz").read_bytes() == before


def test_unreachable_live_source_is_one_line(tmp_path, weights, capsys):
    code = main(["reconstruct", "http://127.0.0.1:9/none.mjpg", *weights, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:") and err.count("\n") == 1, err


@pytest.mark.slow
def test_the_viewer_is_fed_while_the_video_streams(images, weights, tmp_path):
    """`--view`: every finished frame reaches the viewer during the run, chunk by chunk,
    and the viewer answers over HTTP."""
    import urllib.request

    from rvggt_jax.app import viewer
    from rvggt_jax.app.frames import FileSource
    from rvggt_jax.app.reconstruct import OutputSettings, Run, reconstruct
    from rvggt_jax.checkpoint import load
    from rvggt_jax.config import ModelConfig, StreamOptions
    from rvggt_jax.retrieval import RetrievalConfig

    cfg, params = load(weights[1], ModelConfig.from_json(weights[3]))
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene = viewer.Scene([], port=port)
    counts = []
    original = scene.add_frame
    scene.add_frame = lambda f, redraw=True: (original(f, redraw), counts.append(len(scene.frames)))
    try:
        options = StreamOptions(retrieval=RetrievalConfig(top_k=2), bounded=True)  # the canonical run's
        source = FileSource(str(images), target_width=70)
        run = Run(
            source, cfg, params, tmp_path / "o", options, 6, OutputSettings(chunk=2), view=scene, log=lambda m: None
        )
        record = reconstruct(run)
        assert record["frames"] == 8 and counts == list(range(1, 9))
        # The status names the frames shown (numbered from 0) and those it cannot draw.
        hidden = sum(not np.isfinite(f.c2w).all() for f in scene.frames)
        assert scene.status.content.startswith("frames 0-7 of 8")
        assert (f"{hidden} without a finite camera, not drawn" in scene.status.content) == bool(hidden)
        # Frames came with their points (random weights leave some cameras non-finite: no points then).
        assert sum(len(f.points) > 0 for f in scene.frames) >= 1
        with urllib.request.urlopen(scene.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(4096).lower()
    finally:
        scene.close()


@pytest.mark.slow
def test_rerun_recording_reads_back_with_every_frame(images, weights, tmp_path):
    pytest.importorskip("rerun", reason="the rerun extra is not installed (pip install '.[rerun]')")
    from rerun.chunk import RrdReader

    rrd = tmp_path / "run.rrd"
    out = tmp_path / "o"
    assert (
        main(["reconstruct", str(images), *weights, "--out", str(out), "--max-frames", "5", "--rerun", str(rrd)]) == 0
    )
    assert not list(tmp_path.glob(f".*{TEMPORARY_SUFFIX}"))
    assert json.loads((out / "run.json").read_text())["rerun_recording"] == str(rrd)
    inside = out / "rec.rrd"  # inside --out: listed with the run's files, so --overwrite knows it as ours
    assert (
        main(
            ["reconstruct", str(images), *weights, "--out", str(out), "--max-frames", "2", "--overwrite"]
            + ["--rerun", str(inside)]
        )
        == 0
    )
    assert "rec.rrd" in json.loads((out / "run.json").read_text())["written"] and inside.is_file()
    rows: dict[str, int] = {}
    timelines = set()
    for chunk in RrdReader(rrd).stream():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
        timelines |= set(chunk.timeline_names) if not chunk.is_static else set()
    for entity in (
        "/world/camera",
        "/world/camera/image",
        "/world/camera/image/rgb",
        "/world/camera/image/depth",
        "/world/camera/confidence",
        "/world/points",
    ):
        assert rows.get(entity) == 5, (entity, rows)
    assert "frame" in timelines


def test_a_new_frame_or_a_slider_step_sends_only_the_frames_it_changes():
    """The viewer draws each frame as its own node: adding a frame to a scene of 30 sends
    that frame's points alone (the cost of showing a live frame does not grow with the run),
    and the slider moving by k frames sends or removes those k."""
    import socket

    from rvggt_jax.app import viewer

    def frame(i):
        rng = np.random.default_rng(i)
        c2w = np.hstack([np.eye(3), [[0.1 * i], [0], [0]]])
        n = 100 + i
        points, colors = rng.normal(size=(n, 3)).astype(np.float32), np.full((n, 3), 200, np.uint8)
        return viewer.ViewFrame(points, colors, rng.random(n).astype(np.float32), c2w, 1.0, 1.25, None)

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene = viewer.Scene([frame(i) for i in range(30)], port=port)
    try:
        sent, removed = [], []
        add, remove = scene.server.scene.add_point_cloud, scene.server.scene.remove_by_name
        scene.server.scene.add_point_cloud = lambda name, **kw: (
            sent.append((name, len(kw["points"]))),
            add(name, **kw),
        )
        scene.server.scene.remove_by_name = lambda name: (removed.append(name), remove(name))
        lines, add_lines = [], scene.server.scene.add_line_segments
        scene.server.scene.add_line_segments = lambda name, **kw: (lines.append(name), add_lines(name, **kw))
        scene.add_frame(frame(30))
        assert lines == ["/trajectory/000030"]  # the trajectory grows by the new segment only
        percentile = scene.conf_slider.value  # each frame's points above its own confidence percentile
        assert [name for name, _ in sent] == ["/points/000030"]
        assert sent[0][1] == np.sum(frame(30).conf >= np.percentile(frame(30).conf, percentile))
        assert scene.status.content.startswith("frames 0-30 of 31")
        sent.clear()
        scene.frame_slider.value = 27  # three frames back: those three go, nothing is sent again
        assert sent == [] and {f"/points/{i:06d}" for i in (28, 29, 30)} <= set(removed)
        scene.frame_slider.value = 29
        assert [name for name, _ in sent] == ["/points/000028", "/points/000029"]
        sent.clear()
        scene.add_frame(frame(31))  # the slider is not at the end: the new frame waits, hidden
        assert sent == [] and scene.status.content.startswith("frames 0-29 of 32")
    finally:
        scene.close()


def test_rerun_streams_live_to_a_rerun_process_on_loopback(images, weights, tmp_path):
    """--rerun rerun+http://127.0.0.1:PORT/proxy: every frame reaches a real Rerun process
    (`rerun --port PORT --save F`: it listens as a viewer does and writes what it receives);
    nothing is written in --out for it and run.json names the address."""
    import shutil
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    pytest.importorskip("rerun", reason="the rerun extra is not installed (pip install '.[rerun]')")
    from rerun.chunk import RrdReader

    rerun_cli = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if rerun_cli is None:
        pytest.fail("the rerun SDK's command is missing (it comes with rerun-sdk)")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    received = tmp_path / "received.rrd"
    with open(tmp_path / "rerun.log", "w") as log:  # a file, not a pipe: a full pipe would stall it
        # Its own process group: `rerun` is a launcher whose child is the server, and killing
        # the launcher alone left the server running after the test.
        viewer = subprocess.Popen(
            [rerun_cli, "--port", str(port), "--save", str(received)], stdout=log, stderr=log, start_new_session=True
        )
    try:
        deadline = time.time() + 60
        while True:  # until it listens
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.time() < deadline and viewer.poll() is None, "rerun never listened"
            time.sleep(0.2)
        out = tmp_path / "o"
        address = f"rerun+http://127.0.0.1:{port}/proxy"
        args = ["reconstruct", str(images), *weights, "--out", str(out), "--max-frames", "4", "--rerun", address]
        assert main(args) == 0
        record = json.loads((out / "run.json").read_text())
        assert record["rerun_recording"] == address and not [n for n in record["written"] if n.endswith(".rrd")]
        deadline, rows = time.time() + 60, {}
        while time.time() < deadline:  # what it received, as it writes it to disk
            rows = _rrd_rows(received, RrdReader)
            if rows.get("/world/camera/image/depth") == 4 and rows.get("/world/points") == 4:
                break
            time.sleep(0.5)
        assert rows.get("/world/camera/image/depth") == 4 and rows.get("/world/points") == 4, rows
    finally:
        import os
        import signal

        os.killpg(viewer.pid, signal.SIGKILL)  # the launcher and the server it started
        viewer.wait(timeout=30)


def _rrd_rows(path, reader) -> dict[str, int]:
    """Rows per entity of an .rrd being written ({} while it cannot be read whole yet)."""
    rows: dict[str, int] = {}
    try:
        for chunk in reader(path).stream():
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    except Exception:  # noqa: BLE001 - a message half-written at the end of the file: read again later
        return {}
    return rows


def test_a_long_live_run_keeps_the_viewer_within_its_point_budget():
    """Frames keep arriving past the budget: what is drawn never exceeds max_points (each
    frame's share is set anew when the total has grown by half), and never drops to nothing."""
    import socket

    from rvggt_jax.app import viewer

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene = viewer.Scene([], port=port, max_points=2000)
    try:
        scene.conf_slider.value = 0  # every point of a frame counts
        rng = np.random.default_rng(0)
        for i in range(200):
            points = rng.normal(size=(100, 3)).astype(np.float32)
            c2w = np.hstack([np.eye(3), [[0.01 * i], [0], [0]]])
            frame = viewer.ViewFrame(
                points, np.zeros((100, 3), np.uint8), np.ones(100, np.float32), c2w, 1.0, 1.0, None
            )
            scene.add_frame(frame)
            drawn = sum(scene._shown.values())
            assert drawn <= 2000 and drawn == scene._drawn_points
            assert drawn >= min(100 * (i + 1), 2000) // 2  # thinned, not emptied
        assert "points shown (budget 2,000)" in scene.status.content
    finally:
        scene.close()


@pytest.mark.slow
def test_a_peer_that_takes_the_rerun_connection_but_never_reads_cannot_hold_the_run(images, weights, tmp_path):
    """Something that accepts TCP on the address but is no Rerun viewer: the `rvggt`
    process finishes the run, waits a bounded time for the recording, says the viewer did
    not take it, and exits 0 (the SDK alone would wait for that peer at exit without end)."""
    import socket
    import subprocess
    import sys
    import threading

    pytest.importorskip("rerun", reason="the rerun extra is not installed (pip install '.[rerun]')")
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    held = []
    threading.Thread(target=lambda: held.append(server.accept()), daemon=True).start()
    address = f"rerun+http://127.0.0.1:{server.getsockname()[1]}/proxy"
    args = ["reconstruct", str(images), *weights, "--out", str(tmp_path / "o"), "--max-frames", "2", "--rerun", address]
    # `rvggt` itself (cli.run, the console script), its wait for the viewer cut to 1 s
    script = "import sys; from rvggt_jax import cli; from rvggt_jax.app import rerun_log; "
    script += "rerun_log.CLOSE_SECONDS = 1.0; sys.argv[1:] = sys.argv[2:]; cli.run()"
    try:
        done = subprocess.run([sys.executable, "-c", script, "-", *args], capture_output=True, text=True, timeout=600)
    finally:
        server.close()
    assert done.returncode == 0, done.stderr[-2000:]
    assert "warning: --rerun: the viewer did not take the whole recording" in done.stderr
    assert json.loads((tmp_path / "o" / "run.json").read_text())["status"] == "done"


@pytest.mark.slow
def test_a_live_stream_that_stalls_ends_the_run_and_says_so(live_flags, tmp_path, capsys, monkeypatch):
    from rvggt_jax.app import frames

    monkeypatch.setattr(frames, "STALL_SECONDS", 0.5)
    with MJPEGServer(texture_jpegs(4, (140, 80)), fps=30, limit=2) as camera:  # two frames, then silence
        out = tmp_path / "live"
        assert main(["reconstruct", camera.url, *live_flags, "--out", str(out), "--max-frames", "5"]) == 0
    err = capsys.readouterr().err
    record = json.loads((out / "run.json").read_text())
    assert 1 <= record["frames"] <= 2 and record["status"] == "done"
    assert f"sent no frame in 0 s: ending after {record['frames']} frame(s) of the 5 asked for" in err
