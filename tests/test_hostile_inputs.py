"""Hostile and broken inputs to `rvggt`: each one gets exit 2 and one line on stderr,
no traceback, no file created or changed outside `--out`, and its inputs untouched.

Every case is a function that builds its inputs under a case folder and returns the
argument list and the words the error line must contain. The cases run in-process
(the same `main` as the command; an uncaught exception fails the test), except the
ones marked to go through a real process."""

import hashlib
import json
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from rvggt_jax.cli import main


def _entry(dtype="F32", shape=(1,), offsets=(0, 4)) -> dict:
    """A one-tensor safetensors header whose fields may be of the wrong JSON type."""
    return {
        "x": {
            "dtype": dtype,
            "shape": list(shape) if isinstance(shape, tuple) else shape,
            "data_offsets": list(offsets) if isinstance(offsets, tuple) else offsets,
        }
    }


def _safetensors(path: Path, header: dict, data: bytes = b"") -> Path:
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data)
    return path


def _torch_zip(path: Path, pickle_bytes: bytes) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pickle_bytes)
        z.writestr("archive/version", "3\n")
    return path


def _crc_broken_zip(path: Path, good_pth: Path) -> Path:
    data = bytearray(good_pth.read_bytes())
    with zipfile.ZipFile(good_pth) as z:
        info = max(z.infolist(), key=lambda i: i.compress_size)  # the largest tensor storage
        offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data[offset + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


def _converted(reference: Path, folder: Path) -> Path:
    """The fixtures' tiny checkpoint converted by our converter (config in its metadata)."""
    from rvggt_jax.config import ModelConfig
    from rvggt_jax.porting.convert import convert_file

    dst = folder / "converted.safetensors"
    convert_file(reference / "tiny_checkpoint.pth", dst, ModelConfig.from_json(reference / "tiny_config.json"), False)
    return dst


def _converted_copy(path: Path, reference: Path, metadata_change) -> Path:
    """Our converted file with its metadata changed by `metadata_change(dict)`."""
    src = _converted(reference, path.parent)
    raw = src.read_bytes()
    src.unlink()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    metadata_change(header["__metadata__"])
    return _safetensors(path, header, raw[8 + n :])


def _int_tensor_copy(path: Path, reference: Path) -> Path:
    """Our converted file with one float32 tensor relabelled as int32 (same bytes)."""
    src = _converted(reference, path.parent)
    raw = src.read_bytes()
    src.unlink()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    name = next(k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F32")
    header[name]["dtype"] = "I32"
    return _safetensors(path, header, raw[8 + n :])


CASES = {
    # weights
    "weights missing": lambda d, a, r: (a.weights(d / "nope.safetensors"), "does not exist"),
    "weights of another architecture, no config": lambda d, a, r: (
        a.weights(r / "tiny_checkpoint.pth"),
        "not the full-size StreamVGGT",
    ),
    "weights empty file": lambda d, a, r: (a.weights(_touch(d / "w.pth")), "neither a torch zip"),
    "weights garbage data.pkl": lambda d, a, r: (a.weights(_torch_zip(d / "w.pth", b"garbage")), "w.pth"),
    "weights empty data.pkl": lambda d, a, r: (a.weights(_torch_zip(d / "w.pth", b"")), "w.pth"),
    "weights zip CRC error": lambda d, a, r: (
        a.weights(_crc_broken_zip(d / "w.pth", r / "tiny_checkpoint.pth"), with_config=True),
        "w.pth",
    ),
    "safetensors metadata not a dict": lambda d, a, r: (
        a.weights(_safetensors(d / "w.safetensors", {"__metadata__": [1, 2]})),
        "__metadata__",
    ),
    "safetensors dtype is a list": lambda d, a, r: (
        a.weights(
            _safetensors(
                d / "w.safetensors", {"x": {"dtype": ["F32"], "shape": [1], "data_offsets": [0, 4]}}, b"\0" * 4
            )
        ),
        "corrupt entry",
    ),
    "safetensors offsets of the wrong type": lambda d, a, r: (
        a.weights(
            _safetensors(d / "w.safetensors", {"x": {"dtype": "F32", "shape": [1], "data_offsets": "0,4"}}, b"\0" * 4)
        ),
        "corrupt entry",
    ),
    "safetensors shape of the wrong type": lambda d, a, r: (
        a.weights(
            _safetensors(d / "w.safetensors", {"x": {"dtype": "F32", "shape": "1", "data_offsets": [0, 4]}}, b"\0" * 4)
        ),
        "corrupt entry",
    ),
    "converted file without config": lambda d, a, r: (
        a.weights(_converted_copy(d / "w.safetensors", r, lambda m: m.pop("config"))),
        "without its config",
    ),
    "converted file holding an int32 tensor": lambda d, a, r: (
        a.weights(_int_tensor_copy(d / "w.safetensors", r)),
        "not a float type",
    ),
    # configs
    "config missing": lambda d, a, r: (a.config(d / "nope.json"), "config file"),
    "config not JSON": lambda d, a, r: (a.config(_write(d / "c.json", "{nope")), "not valid JSON"),
    "config of wrong value types": lambda d, a, r: (
        a.config(_write(d / "c.json", json.dumps({**json.loads((r / "tiny_config.json").read_text()), "depth": "4"}))),
        "must be a positive integer",
    ),
    "config a list": lambda d, a, r: (a.config(_write(d / "c.json", "[1, 2]")), "JSON object"),
    # states
    "resume missing": lambda d, a, r: (a.extra("--resume", d / "nope.npz"), "does not exist"),
    "resume zero bytes": lambda d, a, r: (a.extra("--resume", _touch(d / "s.npz")), "not a saved rvggt state"),
    "resume truncated": lambda d, a, r: (
        a.extra("--resume", _write(d / "s.npz", b"PK\x03\x04" + b"\0" * 40)),
        "not a saved rvggt state",
    ),
    "save-state folder missing": lambda d, a, r: (a.extra("--save-state", d / "no" / "s.npz"), "does not exist"),
    "save-state is a folder": lambda d, a, r: (a.extra("--save-state", d), "is a folder"),
    # images and paths
    "input missing": lambda d, a, r: (a.input(d / "nope"), "does not exist"),
    "image too large": lambda d, a, r: (a.input(_huge_png(d / "big")), "pixels"),
    "image not an image": lambda d, a, r: (a.input(_write_dir(d / "bad", "x.png", b"not a png")), "cannot read image"),
    "input an empty folder": lambda d, a, r: (a.input(_mkdir(d / "empty")), "holds no images"),
    "input not a video": lambda d, a, r: (a.input(_write(d / "x.mp4", b"not a video at all")), "cannot open"),
    "out is the input": lambda d, a, r: (a.out(a.images), "outside the input"),
    "out not empty": lambda d, a, r: (a.out(_write_dir(d / "full", "keep.txt", b"x")), "--overwrite"),
    "out inside a file": lambda d, a, r: (a.out(_touch(d / "file") / "o"), "--out"),
    # flags
    "top-k zero": lambda d, a, r: (a.extra("--top-k", "0"), "--top-k"),
    "capacity below the budget": lambda d, a, r: (a.extra("--capacity", "2"), "below the budget"),
    "policy unknown": lambda d, a, r: (a.extra("--policy", "nearest"), "--policy must be one of"),
    "size not HxW": lambda d, a, r: (a.extra("--size", "56x"), "--size must be"),
    "voxel nan": lambda d, a, r: (a.extra("--voxel", "nan"), "--voxel"),
    "voxel negative": lambda d, a, r: (a.extra("--voxel", "-1"), "--voxel"),
    "fps nan": lambda d, a, r: (a.extra("--fps", "nan"), "--fps"),
    "fps on a folder": lambda d, a, r: (a.extra("--fps", "5"), "--fps applies to a video"),
    "capacity beyond memory": lambda d, a, r: (a.extra("--capacity", "100000000"), "stream memory"),
    "unbounded capacity too small": lambda d, a, r: (  # 8 frames, the canonical 6 slots: before any compute
        a.extra("--no-bound"),
        "8 frames do not fit an unbounded stream of 6 slots (--no-bound): use --capacity 8 or more",
    ),
    # known intrinsics
    "intrinsics not four numbers": lambda d, a, r: (a.extra("--intrinsics", "80,80,35"), "--intrinsics must be"),
    "intrinsics and a file": lambda d, a, r: (
        a.extra("--intrinsics", "80,80,35,28", "--intrinsics-file", _write(d / "k.json", _ONE_CAMERA)),
        "not both",
    ),
    "intrinsics file missing": lambda d, a, r: (a.extra("--intrinsics-file", d / "k.json"), "does not exist"),
    "intrinsics file not JSON": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", "{")),
        "not valid JSON",
    ),
    "intrinsics file of another kind": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.yaml", "fx: 1")),
        "expected a COLMAP",
    ),
    "intrinsics file fx zero": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", '{"fx": 0, "fy": 1, "cx": 0, "cy": 0}')),
        "fx and fy > 0",
    ),
    "intrinsics file missing a frame": lambda d, a, r: (
        a.extra(
            "--intrinsics-file",
            _write(d / "k.json", '{"frames": [{"file_path": "img_000.png", "fx": 1, "fy": 1, "cx": 0, "cy": 0}]}'),
        ),
        "no camera for frame img_001.png",
    ),  # fmt: skip
    "intrinsics file of another aspect ratio": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "cameras.txt", "1 PINHOLE 100 100 50 50 50 50\n")),
        "another aspect ratio",
    ),
    "intrinsics file cameras.bin truncated": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "cameras.bin", b"\x01" + b"\0" * 12)),
        "unreadable",
    ),
    "intrinsics file images.txt with a bad camera id": lambda d, a, r: (
        a.extra("--intrinsics-file", _colmap_two_cameras(d, "1 1 0 0 0 0 0 0 x img_000.png\n\n")),
        "unreadable",
    ),
    "intrinsics file naming two cameras for one image name": lambda d, a, r: (
        a.extra(
            "--intrinsics-file",
            _colmap_two_cameras(d, "1 1 0 0 0 0 0 0 1 a/img_000.png\n\n2 1 0 0 0 0 0 0 2 b/img_000.png\n\n"),
        ),
        "two images named img_000.png",
    ),
    "intrinsics file with an infinite width": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "w": 1e400, "h": 1}')),
        "whole pixels",
    ),
    "intrinsics file camera_model a list": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", '{"camera_model": [1], "fx": 1, "fy": 1, "cx": 0, "cy": 0}')),
        "camera_model must be",
    ),
    "intrinsics file frames a number": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "frames": 5}')),
        '"frames" must be a list',
    ),
    "intrinsics file fx a string": lambda d, a, r: (
        a.extra("--intrinsics-file", _write(d / "k.json", '{"fx": "60", "fy": 60, "cx": 35, "cy": 28}')),
        "must be numbers",
    ),
    "intrinsics file scaled to a zero focal length": lambda d, a, r: (
        a.extra(
            "--intrinsics-file",
            _write(
                d / "k.json",
                '{"fx": 60, "fy": 60, "cx": 35, "cy": 28, "w": 1' + "0" * 400 + ', "h": 8' + "0" * 399 + "}",
            ),
        ),
        "fx and fy > 0",
    ),  # fmt: skip
    "intrinsics file a fifo": lambda d, a, r: (a.extra("--intrinsics-file", _fifo(d / "k.json")), "not a regular file"),
    "rerun port out of range": lambda d, a, r: (a.extra("--rerun", "rerun+http://127.0.0.1:99999/proxy"), "outside"),
    "rerun address with no viewer": lambda d, a, r: (
        a.extra("--rerun", "rerun+http://127.0.0.1:9/proxy"),
        "no Rerun viewer listens",
    ),
}


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _colmap_two_cameras(folder: Path, images_txt: str) -> Path:
    """A COLMAP text model of two cameras, its images.txt as given; the cameras.txt path."""
    (folder / "cameras.txt").write_text("1 PINHOLE 70 56 80 80 35 28\n2 PINHOLE 70 56 60 60 35 28\n")
    (folder / "images.txt").write_text(images_txt)
    return folder / "cameras.txt"


_ONE_CAMERA = '{"fx": 80, "fy": 80, "cx": 35, "cy": 28}'


def _touch(path: Path) -> Path:
    path.write_bytes(b"")
    return path


def _write(path: Path, data) -> Path:
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def _mkdir(folder: Path) -> Path:
    folder.mkdir()
    return folder


def _write_dir(folder: Path, name: str, data: bytes) -> Path:
    folder.mkdir()
    (folder / name).write_bytes(data)
    return folder


def _huge_png(folder: Path) -> Path:
    """A valid 1-bit 20000x20000 PNG (a few hundred kB on disk, 400 M pixels)."""
    folder.mkdir()
    Image.new("1", (20000, 20000)).save(folder / "big.png", optimize=False)
    return folder


class Args:
    """The argument list of a good run, with one part replaced per case."""

    def __init__(self, images: Path, weights: list[str], out: Path):
        self.images, self._weights, self._out = images, weights, out

    def _base(self, input=None, weights=None, out=None, extra=()):
        return [
            "reconstruct",
            str(input or self.images),
            *(weights or self._weights),
            "--out",
            str(out or self._out),
        ] + [str(e) for e in extra]

    def weights(self, path: Path, with_config: bool = False):
        w = ["--weights", str(path), "--size", "70"]
        if with_config:
            w += self._weights[2:4]
        return self._base(weights=w)

    def config(self, path: Path):
        return self._base(weights=[*self._weights[:2], "--config", str(path), *self._weights[4:]])

    def extra(self, *flags):
        return self._base(extra=flags)

    def input(self, path: Path):
        return self._base(input=path)

    def out(self, path: Path):
        return self._base(out=path)


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        for p in sorted(root.rglob("*"))
    }


@pytest.mark.parametrize("case", CASES)
def test_hostile_input_gives_one_line_and_exit_2(case, tmp_path, images, weights, reference_dir, capsys):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    out = tmp_path / "out"
    args_of = Args(images, weights, out)
    args, expect = CASES[case](inputs, args_of, reference_dir)
    before, images_before = _snapshot(tmp_path), _snapshot(images)
    code = main(args)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line and not line.startswith("warning:")]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error:") and expect in lines[0], err
    assert "Traceback" not in err
    after = _snapshot(tmp_path)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k) and not k.startswith("out")}
    assert not changed, changed  # nothing outside --out created, changed or removed
    assert _snapshot(images) == images_before


def test_a_case_through_a_real_process_has_no_traceback(tmp_path, weights):
    (tmp_path / "w.pth").write_bytes(b"")
    cmd = [sys.executable, "-m", "rvggt_jax.cli", "reconstruct", str(tmp_path), "--weights", str(tmp_path / "w.pth")]
    r = subprocess.run([*cmd, "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


def test_sixteen_bit_and_grey_images_read_as_they_look(tmp_path):
    from rvggt_jax.app.frames import _read_image

    ramp = (np.arange(64 * 64).reshape(64, 64) * 16).astype(np.uint16)  # 0 .. 65520
    cv2.imwrite(str(tmp_path / "a16.png"), ramp)
    rgb16 = np.stack([ramp, ramp // 2, ramp // 4], -1)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])  # OpenCV writes BGR
    Image.fromarray((ramp >> 8).astype(np.uint8), "L").save(tmp_path / "a8.png")
    grey = _read_image(tmp_path / "a16.png").astype(int)
    np.testing.assert_allclose(grey[..., 0], ramp / 257, atol=1)
    assert grey.mean() < 140  # a 16-bit ramp is not read as ~white
    np.testing.assert_allclose(_read_image(tmp_path / "a8.png")[..., 0], grey[..., 0], atol=1)
    colour = _read_image(tmp_path / "c16.png").astype(int)
    np.testing.assert_allclose(colour, rgb16 / 257, atol=1)


@pytest.mark.slow
def test_paths_with_glob_characters_are_taken_as_they_are(tmp_path, images, weights):
    import shutil

    folder = tmp_path / "frames [v1]"
    shutil.copytree(images, folder)
    assert main(["reconstruct", str(folder), *weights, "--out", str(tmp_path / "o"), "--max-frames", "2"]) == 0


def test_overwrite_refuses_a_folder_no_run_wrote(tmp_path, images, weights):
    """A folder holding a depth/ that no run of ours wrote (a dataset's ground truth) is
    refused under --overwrite, and left alone. (What --overwrite removes in a folder a run
    did write: test_file_contract's `test_overwrite_never_removes_a_file_it_did_not_write`.)"""
    other = tmp_path / "ds"
    (other / "depth").mkdir(parents=True)
    (other / "depth" / "gt.png").write_bytes(b"x")
    assert main(["reconstruct", str(images), *weights, "--out", str(other), "--overwrite"]) == 2
    assert (other / "depth" / "gt.png").read_bytes() == b"x"
