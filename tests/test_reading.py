"""`rvggt_jax.reading`, the one way the tool reads a file, and the readers routed through
it: the viewer (cameras.json and its frame files, loops.json, points.ply), known
intrinsics (with the images file beside a COLMAP cameras file), the config, the frames
(image files, a video) and the weights.

A FIFO with no writer is the hostile file of choice: a plain open() of it waits forever.
Every call that could wait runs in a thread (`_no_hang`); if it is still waiting after the
timeout the FIFO is opened for writing once (which releases the reader) and the test fails,
so a hang fails the test instead of stalling the suite. Damaged records: one warning naming
the file and the field, or one error line; never a traceback."""

import json
import os
import socket
import threading
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from rvggt_jax import reading
from rvggt_jax.errors import UserError
from rvggt_jax.reading import RecordError


@pytest.fixture(autouse=True)
def _inputs_forgotten():
    """Each test's reads are forgotten after it: a later test's output file that reuses a
    deleted file's inode must not be taken for an input of this process."""
    before = set(reading._read)
    yield
    reading._read.clear()
    reading._read.update(before)


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _no_hang(fn, *fifos: Path, timeout: float = 30.0):
    """fn() in a thread: its result, or its exception raised here; a call still waiting after
    `timeout` seconds fails the test (after the FIFOs are opened once for writing, so the
    thread stuck in open() returns)."""
    box = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["error"] = e

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        for fifo in fifos:
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        thread.join(10)
        pytest.fail(f"hung on {[str(f) for f in fifos]}")
    if "error" in box:
        raise box["error"]
    return box["value"]


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line and not line.startswith("warning:")]


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning:")]


def _one_error(code: int, err: str, *words: str) -> None:
    lines = _error_lines(err)
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert all(w in lines[0] for w in words), err
    assert "Traceback" not in err


# ---- reading.py itself ------------------------------------------------------------------
def test_a_fifo_is_refused_at_once_by_every_reader(tmp_path):
    fifo = _fifo(tmp_path / "f.json")
    for read in (reading.read_bytes, reading.read_text, reading.read_json, reading.check_regular):
        with pytest.raises(UserError, match=r"is a FIFO \(named pipe\), not a regular file"):
            _no_hang(lambda read=read: read(fifo, "the file"), fifo)
    assert not reading.is_input((os.stat(fifo).st_dev, os.stat(fifo).st_ino))


def test_a_device_a_folder_a_socket_and_a_missing_file_are_one_line(tmp_path):
    with pytest.raises(UserError, match="/dev/null is a character device, not a regular file"):
        reading.read_bytes("/dev/null", "x")
    with pytest.raises(UserError, match="is a folder"):
        reading.read_bytes(tmp_path, "x")
    with pytest.raises(UserError, match="does not exist"):
        reading.check_regular(tmp_path / "nope", "x")
    with pytest.raises(UserError, match="not a usable path"):
        reading.read_bytes(str(tmp_path / "a\0b"), "x")
    sock_path = tmp_path / "s"
    if len(str(sock_path)) < 100:  # AF_UNIX paths are short
        with socket.socket(socket.AF_UNIX) as s:
            s.bind(str(sock_path))
            with pytest.raises(UserError, match="is a socket, not a regular file"):
                reading.read_bytes(sock_path, "x")


def test_a_link_to_a_regular_file_is_read_and_recorded_as_an_input(tmp_path):
    target = tmp_path / "real.json"
    target.write_text('{"a": 1}')
    link = tmp_path / "link.json"
    link.symlink_to(target)
    assert reading.read_json(link, "x") == {"a": 1}
    info = os.stat(target)
    assert reading.is_input((info.st_dev, info.st_ino))
    other = tmp_path / "own.json"
    other.write_text("{}")
    reading.read_json(other, "x", as_input=False)  # the tool's own record: not an input
    assert not reading.is_input((os.stat(other).st_dev, os.stat(other).st_ino))


def test_size_bound(tmp_path):
    f = tmp_path / "f"
    f.write_bytes(b"x" * 10)
    assert reading.read_bytes(f, "x", max_bytes=10) == b"x" * 10
    with pytest.raises(UserError, match="larger than 9 bytes"):
        reading.read_bytes(f, "x", max_bytes=9)


def test_depth_bound_and_strict_json(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(UserError, match="nests deeper than 64 levels"):
        reading.read_json(deep, "x")
    assert reading.json_depth(b'{"a": "[[[[", "b": [[1]]}') == 3  # brackets in strings do not count
    assert reading.parse_json(b"[" * 64 + b"]" * 64, "x") is not None
    for constant in ("NaN", "Infinity", "-Infinity"):
        with pytest.raises(UserError, match="not valid JSON"):
            reading.parse_json(f'{{"a": {constant}}}'.encode(), "x")
    with pytest.raises(UserError, match="not valid JSON"):
        reading.parse_json(b"{nope", "x")


def test_the_record_checkers():
    assert reading.integer(2.0, "n") == 2 and reading.integer(np.int64(3), "n") == 3
    assert reading.integer(10**400, "n") == 10**400  # any size of int (no overflow in the check)
    for bad in (2.5, True, float("inf"), "2", None, [2]):
        with pytest.raises(RecordError, match="n is not an integer"):
            reading.integer(bad, "n")
    with pytest.raises(RecordError, match=r"n is out of range \(0\)"):
        reading.integer(0, "n", low=1)
    with pytest.raises(RecordError, match="out of range"):
        reading.integer(10**400, "n", high=10)
    assert reading.number(1, "x") == 1.0
    for bad in (float("nan"), True, "1", 10**400):
        with pytest.raises(RecordError, match="x is not a finite number"):
            reading.number(bad, "x")
    assert reading.string("a", "s") == "a" and reading.strings(["a"], "s") == ["a"]
    with pytest.raises(RecordError, match="s is not a string"):
        reading.string(1, "s")
    with pytest.raises(RecordError, match="s is not a list of strings"):
        reading.strings(["a", 1], "s")
    with pytest.raises(RecordError, match="the record is not an object"):
        reading.field([1], "k")
    with pytest.raises(RecordError, match="frames\\[0\\].k is missing"):
        reading.field({}, "k", "frames[0].")
    m = reading.matrix([[1, 2], [3, 4]], "m", ((2, 2),))
    assert m.dtype == np.float64 and m.tolist() == [[1, 2], [3, 4]]
    assert reading.matrix(np.eye(2, dtype=np.float32), "m", ((2, 2),)).dtype == np.float64
    with pytest.raises(RecordError, match="m is 1x2, not 2x2 or 3x3"):
        reading.matrix([[1, 2]], "m", ((2, 2), (3, 3)))
    for bad in ([[1, "2"], [3, 4]], [[1, True], [3, 4]], [[1, 2], [3]], "K", {"a": 1}, [[10**400, 1], [1, 1]]):
        with pytest.raises(RecordError, match="m is not a numeric array"):
            reading.matrix(bad, "m", ((2, 2),))
    with pytest.raises(RecordError, match="m holds a non-finite value"):
        reading.matrix([[1, None], [3, 4]], "m", ((2, 2),))
    nulls = reading.matrix([[1, None], [3, float("inf")]], "m", ((2, 2),), finite=False)
    assert np.isnan(nulls[0, 1]) and np.isinf(nulls[1, 1])


# ---- the viewer ---------------------------------------------------------------------------
def _output(folder: Path, n: int = 3, h: int = 8, w: int = 10, images: tuple[str, ...] = ("images",)) -> Path:
    """A minimal output folder of `rvggt reconstruct`: cameras.json, depth/ (16-bit PNG and
    confidence per frame), the frames' images, loops.json."""
    from rvggt_jax.app.exports import DEPTH_PNG_SCALE

    (folder / "depth").mkdir(parents=True)
    folder.joinpath(*images).mkdir(parents=True)
    frames = []
    for i in range(n):
        c2w = np.eye(4)[:3]
        c2w[0, 3] = i
        name = f"f_{i:06d}"
        frames.append(
            {
                "frame": i,
                "name": name,
                "image_size_hw": [h, w],
                "c2w": c2w.tolist(),
                "intrinsics": [[10.0, 0.0, w / 2], [0.0, 10.0, h / 2], [0.0, 0.0, 1.0]],
            }
        )
        cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), np.full((h, w), 2 * DEPTH_PNG_SCALE, np.uint16))
        np.save(folder / "depth" / f"{i:06d}_conf.npy", np.ones((h, w), np.float32))
        cv2.imwrite(str(folder.joinpath(*images, f"{name}.png")), np.full((h, w, 3), 99, np.uint8))
    (folder / "cameras.json").write_text(json.dumps({"frames": frames}))
    (folder / "loops.json").write_text(json.dumps({"loops": [{"frame": 2, "matched": 0}]}))
    return folder


def _records(folder: Path) -> list:
    return json.loads((folder / "cameras.json").read_text())["frames"]


def _write_records(folder: Path, frames) -> None:
    """cameras.json of these records (an infinite float written as 1e999, which reads back as inf)."""
    (folder / "cameras.json").write_text(json.dumps({"frames": frames}).replace("Infinity", "1e999"))


def test_a_good_output_folder_reads_whole(tmp_path):
    from rvggt_jax.app.viewer import load_loops, load_output

    out = _output(tmp_path / "out")
    frames = load_output(out, 1000)
    assert [f.number for f in frames] == [0, 1, 2] and all(len(f.points) == 80 for f in frames)
    assert load_loops(out, [f.number for f in frames]) == [(2, 0)]
    cameras = os.stat(out / "cameras.json")
    assert reading.is_input((cameras.st_dev, cameras.st_ino))


@pytest.mark.parametrize(
    "where",
    [("colmap", "images", "f_000001.png"), ("images", "f_000001.png"), ("depth", "000001.png")]
    + [("depth", "000001_conf.npy")],
)
def test_a_frame_file_that_is_a_fifo_costs_its_frame_with_one_warning(tmp_path, capsys, where):
    from rvggt_jax.app.viewer import load_output

    layout = ("colmap", "images") if where[0] == "colmap" else ("images",)  # a folder of the earlier layout too
    out = _output(tmp_path / "out", images=layout)
    fifo = out.joinpath(*where)
    fifo.unlink()
    _fifo(fifo)
    frames = _no_hang(lambda: load_output(out, 1000), fifo)
    assert [f.number for f in frames] == [0, 2]
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and "frame 1 of" in lines[0] and str(fifo) in lines[0] and "FIFO" in lines[0], lines


@pytest.mark.parametrize("layout", [("images",), ("colmap", "images")])
def test_the_viewer_colours_each_frame_from_its_image(tmp_path, layout):
    """images/ (colmap/images/ in a folder of the earlier layout): every frame's points
    take the image's colour (99), none the grey of a frame without its image."""
    from rvggt_jax.app.viewer import load_output

    frames = load_output(_output(tmp_path / "out", images=layout), 1000)
    assert len(frames) == 3 and all(len(f.colors) and (f.colors == 99).all() for f in frames), [
        f.colors[:2] for f in frames
    ]


def test_view_of_a_fifo_cameras_json_is_one_line(tmp_path, capsys):
    from rvggt_jax.cli import main

    out = _output(tmp_path / "out")
    (out / "cameras.json").unlink()
    fifo = _fifo(out / "cameras.json")
    code = _no_hang(lambda: main(["view", str(out), "--port", "0"]), fifo)
    _one_error(code, capsys.readouterr().err, "cameras.json", "FIFO")


@pytest.mark.parametrize(
    "text, words",
    [
        ("[" * 100_000 + "]" * 100_000, ["nests deeper than 64 levels"]),
        ("{nope", ["not valid JSON"]),
        ('{"frames": [{"frame": NaN}]}', ["not valid JSON"]),
        ("[1, 2]", ["not an object with a frames list"]),
        ('{"frames": 5}', ["frames are not a list"]),
        ('{"frames": {"a": 1}}', ["frames are not a list"]),
        ('{"frames": []}', ["lists no frames"]),
        ('{"frames": [7, "x"]}', ["no frame of it can be shown"]),
    ],
)
def test_view_of_a_damaged_cameras_json_is_one_line(tmp_path, capsys, text, words):
    from rvggt_jax.cli import main

    out = _output(tmp_path / "out")
    (out / "cameras.json").write_text(text)
    _one_error(main(["view", str(out), "--port", "0"]), capsys.readouterr().err, "cameras.json", *words)


def test_view_of_a_folder_without_cameras_json_is_one_line(tmp_path, capsys):
    from rvggt_jax.cli import main

    (tmp_path / "empty").mkdir()
    _one_error(main(["view", str(tmp_path / "empty")]), capsys.readouterr().err, "not an rvggt output folder")


_DAMAGED_RECORDS = {
    "frame 1e999": ({"frame": float("inf")}, "frame is not an integer"),
    "frame negative": ({"frame": -1}, "frame is out of range"),
    "frame 1.5": ({"frame": 1.5}, "frame is not an integer"),
    "frame a string": ({"frame": "1"}, "frame is not an integer"),
    "frame missing": ({"frame": None}, "frame is missing"),
    "size zero": ({"image_size_hw": [0, 10]}, "image_size_hw is out of range (0)"),
    "size negative": ({"image_size_hw": [8, -10]}, "image_size_hw is out of range (-10)"),
    "size huge": ({"image_size_hw": [8, 10**400]}, "image_size_hw is out of range"),
    "size of three": ({"image_size_hw": [8, 10, 3]}, "image_size_hw is not two integers"),
    "size a string": ({"image_size_hw": "8x10"}, "image_size_hw is not two integers"),
    "size not ints": ({"image_size_hw": [8.5, 10]}, "image_size_hw is not an integer"),
    "c2w 2x2": ({"c2w": [[1, 0], [0, 1]]}, "c2w is 2x2, not 3x4 or 4x4"),
    "c2w strings": ({"c2w": [["1"] * 4] * 3}, "c2w is not a numeric array"),
    "intrinsics 2x2": ({"intrinsics": [[1, 0], [0, 1]]}, "intrinsics is 2x2, not 3x3"),
    "intrinsics a string": ({"intrinsics": "K"}, "intrinsics is not a numeric array"),
    "intrinsics missing": ({"intrinsics": None}, "intrinsics is missing"),
    "name a number": ({"name": 5}, "name is not a string"),
    "name a list": ({"name": [1]}, "name is not a string"),
    "name a path": ({"name": "../../x"}, "name is not a file name"),
    "not an object": (7, "the record is not an object"),
}


@pytest.mark.parametrize("case", _DAMAGED_RECORDS)
def test_a_damaged_frame_record_is_left_out_with_one_warning(tmp_path, capsys, case):
    from rvggt_jax.app.viewer import load_output

    out = _output(tmp_path / "out")
    change, message = _DAMAGED_RECORDS[case]
    frames = _records(out)
    if isinstance(change, dict):
        frames[1].update(change)
        frames[1] = {k: v for k, v in frames[1].items() if v is not None}
    else:
        frames[1] = change
    _write_records(out, frames)
    shown = load_output(out, 1000)
    assert [f.number for f in shown] == [0, 2]
    err = capsys.readouterr().err
    lines = _warnings(err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"frame 1 of {out / 'cameras.json'} not shown: {message}" in lines[0], lines


def test_a_camera_the_tool_wrote_as_null_or_with_a_focal_length_of_zero_is_a_frame_without_points(tmp_path, capsys):
    from rvggt_jax.app.viewer import load_output

    out = _output(tmp_path / "out")
    frames = _records(out)
    frames[0]["c2w"][0][0] = None  # the tool writes a non-finite value as null
    frames[1]["intrinsics"][0][0] = 0.0
    frames[2]["intrinsics"][1][1] = -5.0
    _write_records(out, frames)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by zero on the way
        shown = load_output(out, 1000)
    assert [f.number for f in shown] == [0, 1, 2] and [len(f.points) for f in shown] == [0, 0, 0]
    assert np.isnan(shown[0].c2w[0, 0]) and shown[2].fov_y == 1.0
    assert not _warnings(capsys.readouterr().err)


def test_frame_from_record_checks_its_record():
    from rvggt_jax.app.viewer import frame_from_record

    good = {"c2w": np.eye(4)[:3].tolist(), "intrinsics": np.eye(3).tolist(), "image_size_hw": [8, 10], "frame": 4}
    depth = np.ones((8, 10), np.float32)
    frame = frame_from_record(good, depth, None, None, 1000, seed=0)  # a live record: no name
    assert frame.number == 4 and len(frame.points) == 80 and frame.aspect == 10 / 8
    nan = {**good, "c2w": np.full((3, 4), np.nan).tolist()}  # the model's non-finite camera, in memory
    assert len(frame_from_record(nan, depth, None, None, 1000, seed=0).points) == 0
    for change, message in [
        ({"c2w": [[1, 0], [0, 1]]}, "c2w is 2x2"),
        ({"image_size_hw": [0, 10]}, "image_size_hw is out of range"),
        ({"frame": 1e999}, "frame is not an integer"),
        ({"intrinsics": [[1.0]]}, "intrinsics is 1x1"),
    ]:
        with pytest.raises(RecordError, match=message):
            frame_from_record({**good, **change}, None, None, None, 1000, seed=0)


def test_many_damaged_records_are_counted_past_the_first_warnings(tmp_path, capsys):
    from rvggt_jax.app.viewer import MAX_WARNINGS, load_output

    out = _output(tmp_path / "out", n=1)
    _write_records(out, _records(out) + [{"frame": "x"}] * (MAX_WARNINGS + 5))
    assert len(load_output(out, 1000)) == 1
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == MAX_WARNINGS + 1 and f"5 more frames of {out} not shown" in lines[-1], lines


@pytest.mark.parametrize(
    "text, words",
    [
        (None, ["revisits file", "FIFO"]),
        ("[" * 100_000 + "]" * 100_000, ["nests deeper"]),
        ("{nope", ["not valid JSON"]),
        ("[1]", ["is damaged", "the record is not an object"]),
        ('{"loops": 5}', ["is damaged", "loops is not a list"]),
        ('{"rule": "x"}', ["is damaged", "loops is missing"]),
    ],
)
def test_a_damaged_loops_json_is_one_warning_and_no_revisits(tmp_path, capsys, text, words):
    from rvggt_jax.app.viewer import load_loops

    out = _output(tmp_path / "out")
    loops = out / "loops.json"
    loops.unlink()
    if text is None:
        _fifo(loops)
    else:
        loops.write_text(text)
    assert _no_hang(lambda: load_loops(out, [0, 1, 2]), loops) == []
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and "no revisits shown" in lines[0] and all(w in lines[0] for w in words), lines
    assert not reading.is_input((os.stat(loops).st_dev, os.stat(loops).st_ino))  # the run's own file


def test_damaged_revisits_are_left_out_with_one_warning(tmp_path, capsys):
    from rvggt_jax.app.viewer import load_loops

    out = _output(tmp_path / "out")
    loops = [{"frame": 2, "matched": 0}, {"frame": 1e999, "matched": 0}, {"frame": 2}, "x", {"frame": 1, "matched": 0}]
    (out / "loops.json").write_text(json.dumps({"loops": loops}).replace("Infinity", "1e999"))
    assert load_loops(out, [0, 1, 2]) == [(2, 0), (1, 0)]
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and "3 revisit(s)" in lines[0] and "loops[1]: frame is not an integer" in lines[0], lines


def test_a_point_cloud_that_is_a_fifo_or_damaged_is_one_warning(tmp_path, capsys):
    import shutil

    from rvggt_jax.app.viewer import load_output

    out = _output(tmp_path / "out")
    shutil.rmtree(out / "depth")  # a --no-depth run: the viewer shows points.ply
    fifo = _fifo(out / "points.ply")
    frames = _no_hang(lambda: load_output(out, 1000), fifo)
    assert len(frames) == 3 and not any(len(f.points) for f in frames)
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and "point cloud" in lines[0] and "FIFO" in lines[0], lines
    fifo.unlink()
    (out / "points.ply").write_bytes(b"ply\nformat nonsense\n")
    assert len(load_output(out, 1000)) == 3
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and "not a readable PLY" in lines[0], lines


# ---- known intrinsics ---------------------------------------------------------------------
def _two_cameras(folder: Path) -> Path:
    (folder / "cameras.txt").write_text("1 PINHOLE 70 56 80 80 35 28\n2 PINHOLE 70 56 60 60 35 28\n")
    return folder / "cameras.txt"


def test_the_images_file_beside_a_cameras_file_is_read_as_an_input(tmp_path):
    from rvggt_jax.app import known_cameras

    cameras = _two_cameras(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 img_000.png\n\n2 1 0 0 0 0 0 0 2 img_001.png\n\n")
    known = known_cameras.read_file(cameras)
    assert known.camera("img_001.png", 1).pinhole[0] == 60
    for f in (cameras, tmp_path / "images.txt"):
        assert reading.is_input((os.stat(f).st_dev, os.stat(f).st_ino)), f


@pytest.mark.parametrize("name", ["images.txt", "images.bin"])
def test_an_images_file_that_is_a_fifo_is_one_line(tmp_path, name):
    from rvggt_jax.app import known_cameras

    cameras = _two_cameras(tmp_path)
    if name.endswith(".bin"):
        cameras = cameras.rename(tmp_path / "cameras.bin")
        cameras.write_bytes(
            b"\x02\0\0\0\0\0\0\0"
            + b"".join(
                np.array([i, 1], "<i4").tobytes() + np.array([70, 56], "<u8").tobytes() + np.array(k, "<f8").tobytes()
                for i, k in ((1, [80, 80, 35, 28]), (2, [60, 60, 35, 28]))
            )
        )
    fifo = _fifo(tmp_path / name)
    with pytest.raises(UserError, match=f"images file {fifo} is a FIFO"):
        _no_hang(lambda: known_cameras.read_file(cameras), fifo)


@pytest.mark.parametrize("name", ["k.json", "cameras.txt", "cameras.bin"])
def test_an_intrinsics_file_that_is_a_fifo_is_one_line(tmp_path, name):
    from rvggt_jax.app import known_cameras

    fifo = _fifo(tmp_path / name)
    with pytest.raises(UserError, match="is a FIFO"):
        _no_hang(lambda: known_cameras.read_file(fifo), fifo)


def test_a_deep_or_oversized_intrinsics_file_is_one_line(tmp_path):
    from rvggt_jax.app import known_cameras

    deep = tmp_path / "k.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(UserError, match="nests deeper than 64 levels"):
        known_cameras.read_file(deep)
    wide = tmp_path / "w.json"  # a width of 401 digits and a height of 1: no float holds the ratio
    wide.write_text('{"fx": 60, "fy": 60, "cx": 35, "cy": 28, "w": 1' + "0" * 400 + ', "h": 1}')
    known = known_cameras.read_file(wide)
    with pytest.raises(UserError, match="is no image size"):
        known.every_frame.at((56, 70), "w.json")


# ---- the config ---------------------------------------------------------------------------
def test_a_config_that_is_a_fifo_or_too_deep_is_one_line(tmp_path):
    from rvggt_jax.config import config_from_file

    fifo = _fifo(tmp_path / "c.json")
    with pytest.raises(ValueError, match="config file .* is a FIFO"):
        _no_hang(lambda: config_from_file(fifo), fifo)
    deep = tmp_path / "d.json"
    deep.write_text("{" * 50_000 + "}" * 50_000)
    with pytest.raises(ValueError, match="config file .* nests deeper"):
        config_from_file(deep)


def test_reconstruct_with_a_fifo_config_is_one_line(tmp_path, images, capsys):
    from rvggt_jax.cli import main

    fifo = _fifo(tmp_path / "c.json")
    args = ["reconstruct", str(images), "--weights", str(tmp_path / "w"), "--config", str(fifo)]
    code = _no_hang(lambda: main([*args, "--size", "70", "--out", str(tmp_path / "out")]), fifo)
    _one_error(code, capsys.readouterr().err, "config file", "FIFO")
    assert not (tmp_path / "out").exists()


# ---- the frames ---------------------------------------------------------------------------
def test_an_input_that_is_a_fifo_or_a_device_is_one_line(tmp_path):
    from rvggt_jax.app.frames import FileSource

    fifo = _fifo(tmp_path / "v.mp4")
    with pytest.raises(UserError, match=r"input .*v.mp4 is a FIFO \(named pipe\), not a regular file"):
        _no_hang(lambda: FileSource(str(fifo)), fifo)
    with pytest.raises(UserError, match="input /dev/null is a character device"):
        FileSource("/dev/null")


def test_a_fifo_among_the_images_is_one_line_before_any_frame(tmp_path, images):
    import shutil

    from rvggt_jax.app.frames import FileSource

    folder = tmp_path / "imgs"
    shutil.copytree(images, folder)
    fifo = _fifo(folder / "img_zzz.png")
    for spec in (folder, folder / "*.png"):
        with pytest.raises(UserError, match=r"image .*img_zzz.png is a FIFO \(named pipe\), not a regular file"):
            _no_hang(lambda spec=spec: list(FileSource(str(spec), target_width=70)), fifo)
    (folder / "sub.png").mkdir()  # a folder named like an image
    fifo.unlink()
    with pytest.raises(UserError, match="sub.png is a folder, not a regular file"):
        FileSource(str(folder))


def test_images_are_read_through_reading_and_recorded_as_inputs(images):
    from rvggt_jax.app.frames import FileSource

    frames = list(FileSource(str(images), target_width=70, max_frames=2))
    assert len(frames) == 2
    for f in sorted(images.iterdir())[:2]:
        assert reading.is_input((os.stat(f).st_dev, os.stat(f).st_ino))


def test_an_image_swapped_for_a_fifo_after_listing_is_one_line(tmp_path, images):
    import shutil

    from rvggt_jax.app.frames import FileSource

    folder = tmp_path / "imgs"
    shutil.copytree(images, folder)
    source = FileSource(str(folder), target_width=70)
    victim = sorted(folder.iterdir())[1]
    victim.unlink()
    _fifo(victim)
    with pytest.raises(UserError, match="is a FIFO"):
        _no_hang(lambda: list(source), victim)


def test_camera_numbers_are_ascii_digits(tmp_path, capsys, monkeypatch):
    from rvggt_jax.app.frames import LiveSource, camera_index, is_live
    from rvggt_jax.cli import main

    assert is_live("0") and is_live("camera:1") and camera_index("12")
    for text in ("²", "٣", "1²", "", "-1", " 1"):
        assert not camera_index(text), text
    monkeypatch.chdir(tmp_path)  # no file named ² here
    assert not is_live("²") and not is_live("٣")
    with pytest.raises(UserError, match="camera:N with N a number"):
        LiveSource("camera:²")
    code = main(["reconstruct", "²", "--weights", "w", "--out", str(tmp_path / "out")])
    _one_error(code, capsys.readouterr().err, "'²' does not exist")


# ---- the weights --------------------------------------------------------------------------
def test_weights_that_are_a_fifo_are_one_line(tmp_path):
    from rvggt_jax.porting.convert import read_checkpoint
    from rvggt_jax.porting.torch_pickle import TorchCheckpoint
    from rvggt_jax.safetensors_io import SafetensorsFile

    fifo = _fifo(tmp_path / "w.safetensors")
    for opener in (read_checkpoint, SafetensorsFile, TorchCheckpoint):
        with pytest.raises(UserError, match=r"weights file .*w.safetensors is a FIFO \(named pipe\)"):
            _no_hang(lambda opener=opener: opener(fifo), fifo)


def test_reconstruct_and_convert_with_fifo_weights_are_one_line(tmp_path, images, capsys):
    from rvggt_jax.cli import main

    fifo = _fifo(tmp_path / "w.safetensors")
    code = _no_hang(lambda: main(["convert", str(fifo), str(tmp_path / "c.safetensors")]), fifo)
    _one_error(code, capsys.readouterr().err, "checkpoint", "FIFO")
    args = ["reconstruct", str(images), "--weights", str(fifo), "--size", "70", "--out", str(tmp_path / "out")]
    code = _no_hang(lambda: main(args), fifo)
    _one_error(code, capsys.readouterr().err, "weights file", str(fifo))


def test_converted_weights_still_load(reference_dir):
    from rvggt_jax.config import config_from_file
    from rvggt_jax.porting.convert import load_official

    cfg, params = load_official(
        reference_dir / "tiny_checkpoint.safetensors", config_from_file(reference_dir / "tiny_config.json")
    )
    assert cfg.depth > 0 and params
    weights = os.stat(reference_dir / "tiny_checkpoint.safetensors")
    assert reading.is_input((weights.st_dev, weights.st_ino))
